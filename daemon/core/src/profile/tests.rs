//! Unit tests of the profile processing (method.md §2, "Profiles").
use super::*;

/// A deterministic generator for test noise (xorshift; no dependency).
struct Noise(u64);
impl Noise {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn gauss(&mut self) -> f64 {
        let (a, b) = (self.uniform().max(1e-300), self.uniform());
        (-2.0 * a.ln()).sqrt() * (2.0 * core::f64::consts::PI * b).cos()
    }
}

fn peak(u: f64, v: f64) -> StripePoint {
    StripePoint {
        u: u as f32,
        v: v as f32,
        intensity: 1.0,
        flags: 0,
    }
}

/// One peak per row on the line x cos θ + y sin θ = ρ.
fn profile_on(
    line: ImageLine,
    rows: core::ops::Range<i32>,
    noise: &mut Noise,
    sigma: f64,
) -> Vec<StripePoint> {
    rows.map(|v| {
        let v = f64::from(v);
        let u = (line.rho - v * line.theta.sin()) / line.theta.cos();
        peak(u + sigma * noise.gauss(), v)
    })
    .collect()
}

#[test]
fn tls_recovers_a_known_line_despite_ten_percent_outliers() {
    let truth = ImageLine {
        theta: 0.35,
        rho: 300.0,
    };
    let mut noise = Noise(0x9e37_79b9_7f4a_7c15);
    let mut profile = profile_on(truth, 0..480, &mut noise, 0.1);
    for (i, p) in profile.iter_mut().enumerate() {
        if i % 10 == 3 {
            p.u += (15.0 + 60.0 * noise.uniform()) as f32;
        }
    }
    let mut proc = ProfileProcessor::new(ProfileConfig::default());
    let fit = proc.process(&profile).unwrap();
    assert!(
        (fit.line.theta - truth.theta).abs() < 2e-4,
        "θ {}",
        fit.line.theta
    );
    assert!((fit.line.rho - truth.rho).abs() < 0.1, "ρ {}", fit.line.rho);
    assert!(fit.inliers >= 420, "inliers {}", fit.inliers);
    // The covariance is consistent with 0.1 px noise over 480 rows: by
    // hand, σθ = σ / √(N L²/12) with L = 480 / cos θ the segment's length,
    // 3.4e-5 rad for the N ≈ 430 inliers.
    let sd_theta = fit.covariance[(0, 0)].sqrt();
    let length = 480.0 / truth.theta.cos();
    let expected = 0.1 / (fit.inliers as f64 * length * length / 12.0).sqrt();
    assert!(
        (sd_theta / expected - 1.0).abs() < 0.3,
        "σθ {sd_theta} vs {expected}"
    );
}

#[test]
fn a_three_face_polyline_splits_into_three_segments() {
    // Corners of the polyline (u, v): three faces meeting at rows 160 and 320.
    let corners = [(300.0, 0.0), (360.0, 160.0), (330.0, 320.0), (250.0, 480.0)];
    let line_through = |a: (f64, f64), b: (f64, f64)| {
        let (du, dv) = (b.0 - a.0, b.1 - a.1);
        let len = du.hypot(dv);
        let (nx, ny) = (-dv / len, du / len);
        let rho = nx * a.0 + ny * a.1;
        if rho < 0.0 {
            ImageLine {
                theta: wrap_angle((ny).atan2(nx) + core::f64::consts::PI),
                rho: -rho,
            }
        } else {
            ImageLine {
                theta: ny.atan2(nx),
                rho,
            }
        }
    };
    let faces = [
        line_through(corners[0], corners[1]),
        line_through(corners[1], corners[2]),
        line_through(corners[2], corners[3]),
    ];
    let mut noise = Noise(7);
    let mut profile = Vec::new();
    for v in 0..480 {
        let v = f64::from(v);
        let face = usize::from(v >= 160.0) + usize::from(v >= 320.0);
        let (a, b) = (corners[face], corners[face + 1]);
        let u = a.0 + (b.0 - a.0) * (v - a.1) / (b.1 - a.1);
        profile.push(peak(u + 0.1 * noise.gauss(), v));
    }
    let mut proc = ProfileProcessor::new(ProfileConfig::default());
    proc.process(&profile).unwrap();
    let segs = proc.segments();
    assert_eq!(segs.len(), 3, "{segs:?}");
    for (seg, truth) in segs.iter().zip(faces) {
        assert!(
            wrap_angle(seg.line.theta - truth.theta).abs() < 2e-3,
            "{seg:?} vs {truth:?}"
        );
        assert!(
            (seg.line.rho - truth.rho).abs() < 0.5,
            "{seg:?} vs {truth:?}"
        );
    }
}

#[test]
fn tracking_follows_the_nearest_segment_and_reports_loss() {
    let mut proc = ProfileProcessor::new(ProfileConfig::default());
    let mut noise = Noise(3);
    let a = ImageLine {
        theta: 0.2,
        rho: 200.0,
    };
    proc.seed_tracking(ImageLine {
        theta: 0.21,
        rho: 205.0,
    });
    let fit = proc
        .process(&profile_on(a, 0..200, &mut noise, 0.0))
        .unwrap();
    assert!((fit.line.theta - 0.2).abs() < 1e-9);
    // A line far outside the gate is not silently accepted.
    let far = ImageLine {
        theta: 1.2,
        rho: 50.0,
    };
    assert_eq!(
        proc.process(&profile_on(far, 0..200, &mut noise, 0.0)),
        Err(ProfileError::TrackLost)
    );
}

#[test]
fn bad_profiles_give_typed_errors() {
    let mut proc = ProfileProcessor::new(ProfileConfig::default());
    assert_eq!(proc.process(&[]), Err(ProfileError::TooFewPoints));
    let mut p: Vec<_> = (0..50).map(|v| peak(10.0, f64::from(v))).collect();
    p[7].u = f32::NAN;
    assert_eq!(proc.process(&p), Err(ProfileError::NonFinite));
    let same: Vec<_> = (0..50).map(|_| peak(10.0, 10.0)).collect();
    assert_eq!(proc.process(&same), Err(ProfileError::Degenerate));
}
