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
}
