//! A sheet's stripe as the calibration measures it: the line through its
//! peaks and the segment the peaks span (docs/calibration.md, "What is
//! measured").

use nalgebra::{Matrix2, Vector2};

/// What a stripe's peaks reduce to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    /// The ends: the outermost kept peaks projected on the line, pixels.
    pub ends_px: [[f64; 2]; 2],
    /// The kept peaks' RMS distance from the line, pixels (a stripe that
    /// bends over an edge shows here).
    pub rms_px: f64,
    /// Peaks kept, and peaks given.
    pub kept: usize,
    /// Peaks given.
    pub given: usize,
}

/// Fewest peaks a segment is measured from.
pub const MIN_PEAKS: usize = 20;

fn fit(points: &[[f64; 2]]) -> Option<(Vector2<f64>, Vector2<f64>)> {
    if points.len() < MIN_PEAKS {
        return None;
    }
    let n = points.len() as f64;
    let c = points
        .iter()
        .fold(Vector2::zeros(), |s, p| s + Vector2::new(p[0], p[1]))
        / n;
    let mut m = Matrix2::zeros();
    for p in points {
        let d = Vector2::new(p[0], p[1]) - c;
        m += d * d.transpose();
    }
    let e = m.symmetric_eigen();
    let k = usize::from(e.eigenvalues[1] > e.eigenvalues[0]);
    Some((c, e.eigenvectors.column(k).into()))
}

/// The total-least-squares line through `points`, refitted without those
/// beyond 3 robust deviations (1.4826 × the median absolute distance), and
/// its segment. `None` with fewer than [`MIN_PEAKS`] peaks, before or after
/// the outliers go.
#[must_use]
pub fn segment(points: &[[f64; 2]]) -> Option<Segment> {
    let (c, d) = fit(points)?;
    let normal = Vector2::new(-d.y, d.x);
    let dist: Vec<f64> = points
        .iter()
        .map(|p| (Vector2::new(p[0], p[1]) - c).dot(&normal))
        .collect();
    let mut abs: Vec<f64> = dist.iter().map(|x| x.abs()).collect();
    abs.sort_by(f64::total_cmp);
    let mad = abs[abs.len() / 2].max(1e-3);
    let kept: Vec<[f64; 2]> = points
        .iter()
        .zip(&dist)
        .filter(|(_, e)| e.abs() < 3.0 * 1.4826 * mad)
        .map(|(p, _)| *p)
        .collect();
    let (c, d) = fit(&kept)?;
    let normal = Vector2::new(-d.y, d.x);
    let (mut lo, mut hi, mut ss) = (f64::INFINITY, f64::NEG_INFINITY, 0.0);
    for p in &kept {
        let q = Vector2::new(p[0], p[1]) - c;
        let t = q.dot(&d);
        lo = lo.min(t);
        hi = hi.max(t);
        ss += q.dot(&normal).powi(2);
    }
    let (a, b) = (c + d * lo, c + d * hi);
    Some(Segment {
        ends_px: [[a.x, a.y], [b.x, b.y]],
        rms_px: (ss / kept.len() as f64).sqrt(),
        kept: kept.len(),
        given: points.len(),
    })
}

/// The part of a stripe that lies on the surface a calibration looks at,
/// where the stripe runs over an edge onto another face: the peaks split
/// where two lines fit them best (each piece at least [`MIN_PEAKS`]), and
/// the piece kept whose ends both lie near the line `expected` (homogeneous,
/// pixels: where the rig as known so far puts the stripe on the surface):
/// its farther end at most half as far from it as the other piece's. A stripe
/// on one plane (RMS within `max_rms_px`) is returned whole; `None` when
/// neither piece is straight, or the pieces cannot be told apart.
#[must_use]
pub fn on_surface(
    points: &[[f64; 2]],
    expected: &nalgebra::Vector3<f64>,
    max_rms_px: f64,
) -> Option<Segment> {
    let whole = segment(points)?;
    if whole.rms_px <= max_rms_px {
        return Some(whole);
    }
    let h = expected.x.hypot(expected.y);
    if !(h > 0.0 && h.is_finite()) {
        return None;
    }
    let off = |p: &[f64; 2]| (expected.x * p[0] + expected.y * p[1] + expected.z).abs() / h;
    // Ordered along the stripe.
    let (a, b) = (whole.ends_px[0], whole.ends_px[1]);
    let d = Vector2::new(b[0] - a[0], b[1] - a[1]);
    let mut sorted: Vec<[f64; 2]> = points.to_vec();
    sorted.sort_by(|p, q| {
        let tp = d.x * p[0] + d.y * p[1];
        let tq = d.x * q[0] + d.y * q[1];
        tp.total_cmp(&tq)
    });
    let n = sorted.len();
    if n < 2 * MIN_PEAKS {
        return None;
    }
    // The split that two lines fit best: moments from both ends.
    let moments = |pts: &mut dyn Iterator<Item = &[f64; 2]>| -> Vec<[f64; 6]> {
        let mut acc = [0.0; 6];
        let mut out = vec![acc];
        for p in pts {
            acc[0] += 1.0;
            acc[1] += p[0];
            acc[2] += p[1];
            acc[3] += p[0] * p[0];
            acc[4] += p[0] * p[1];
            acc[5] += p[1] * p[1];
            out.push(acc);
        }
        out
    };
    let sse = |m: &[f64; 6]| -> f64 {
        let k = m[0];
        let (mx, my) = (m[1] / k, m[2] / k);
        let sxx = m[3] - k * mx * mx;
        let sxy = m[4] - k * mx * my;
        let syy = m[5] - k * my * my;
        // The smaller eigenvalue of the scatter: the squared distances.
        let tr = sxx + syy;
        let det = sxx * syy - sxy * sxy;
        (tr / 2.0 - ((tr / 2.0).powi(2) - det).max(0.0).sqrt()).max(0.0)
    };
    let fwd = moments(&mut sorted.iter());
    let bwd = moments(&mut sorted.iter().rev());
    let best = (MIN_PEAKS..=n - MIN_PEAKS)
        .map(|k| (k, sse(&fwd[k]) + sse(&bwd[n - k])))
        .min_by(|x, y| x.1.total_cmp(&y.1))?
        .0;
    let pieces = [segment(&sorted[..best]), segment(&sorted[best..])];
    let worst_end = |s: &Segment| off(&s.ends_px[0]).max(off(&s.ends_px[1]));
    match pieces {
        [Some(p), Some(q)] => {
            let (keep, other) = if worst_end(&p) <= worst_end(&q) {
                (p, q)
            } else {
                (q, p)
            };
            (keep.rms_px <= max_rms_px && worst_end(&keep) < 0.5 * worst_end(&other)).then_some(
                Segment {
                    given: points.len(),
                    ..keep
                },
            )
        }
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_line_with_outliers_gives_its_ends_and_a_bent_one_a_large_rms() {
        let mut pts: Vec<[f64; 2]> = (0..100)
            .map(|i| {
                let t = f64::from(i);
                [
                    10.0 + t,
                    20.0 + 0.5 * t + if i % 2 == 0 { 0.05 } else { -0.05 },
                ]
            })
            .collect();
        pts.push([50.0, 200.0]);
        let s = segment(&pts).expect("segment");
        assert_eq!(s.kept, 100);
        assert!((s.ends_px[0][0] - 10.0).abs() < 0.1 && (s.ends_px[1][0] - 109.0).abs() < 0.1);
        assert!(s.rms_px < 0.06, "{}", s.rms_px);
        // A stripe bent over an edge: half of it at another slope.
        let bent: Vec<[f64; 2]> = (0..100)
            .map(|i| {
                let t = f64::from(i);
                [t, if i < 50 { 0.0 } else { 0.4 * (t - 50.0) }]
            })
            .collect();
        assert!(segment(&bent).expect("segment").rms_px > 1.0);
        assert!(segment(&pts[..10]).is_none());
    }

    #[test]
    fn the_piece_on_the_surface_is_kept_where_a_stripe_runs_over_an_edge() {
        // On the surface the stripe is v = 100 (expected v = 101: the rig
        // as known is a pixel off); past u = 300 it runs up another face.
        let bent: Vec<[f64; 2]> = (0..400)
            .map(|i| {
                let u = f64::from(i);
                let wobble = if i % 2 == 0 { 0.05 } else { -0.05 };
                [
                    u,
                    100.0 + wobble + if u > 300.0 { 0.8 * (u - 300.0) } else { 0.0 },
                ]
            })
            .collect();
        let expected = nalgebra::Vector3::new(0.0, 1.0, -101.0);
        assert!(segment(&bent).expect("whole").rms_px > 1.0);
        let s = on_surface(&bent, &expected, 1.0).expect("the piece on the surface");
        assert!(s.rms_px < 0.1, "{}", s.rms_px);
        let (lo, hi) = (
            s.ends_px[0][0].min(s.ends_px[1][0]),
            s.ends_px[0][0].max(s.ends_px[1][0]),
        );
        assert!(lo < 0.5 && (hi - 300.0).abs() < 3.0, "{lo} {hi}");
        assert!(s.ends_px.iter().all(|e| (e[1] - 100.0).abs() < 0.2));
        // Expected on the other face instead: that piece is kept.
        let up = nalgebra::Vector3::new(0.8, -1.0, 100.0 - 240.0);
        let t = on_surface(&bent, &up, 1.0).expect("the other piece");
        assert!(t.ends_px.iter().all(|e| e[0] > 295.0), "{:?}", t.ends_px);
        // A stripe on one plane is returned whole.
        let flat = &bent[..300];
        assert_eq!(on_surface(flat, &expected, 1.0), segment(flat));
        // A stripe bent at its middle with the expected line between the
        // pieces, as far from the one as from the other: not told apart.
        let vee: Vec<[f64; 2]> = (0..400)
            .map(|i| {
                let u = f64::from(i);
                [u, 100.0 + if u > 200.0 { 0.8 * (u - 200.0) } else { 0.0 }]
            })
            .collect();
        let between = nalgebra::Vector3::new(0.4, -1.0, 100.0 - 80.0);
        assert!(on_surface(&vee, &between, 1.0).is_none());
        assert!(on_surface(&vee, &expected, 1.0).is_some());
    }
}
