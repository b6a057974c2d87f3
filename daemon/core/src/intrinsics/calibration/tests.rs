//! Tests of the self-calibration on synthetic lines with known truth.
use super::*;
use crate::profile::LineFit;

#[allow(clippy::unnecessary_wraps)]
fn fit(line: ImageLine, cov: Matrix2<f64>) -> Option<LineFit> {
    Some(LineFit {
        line,
        covariance: cov,
        inliers: 100,
        rms_px: 0.1,
        first: 0,
        last: 0,
    })
}

/// The true intrinsics and a two-sheet (cross-hair) head.
fn cross_hair_rig() -> (Intrinsics, [LightSheet; 2]) {
    (
        Intrinsics {
            alpha_u: 600.0,
            alpha_v: 590.0,
            u0: 322.0,
            v0: 238.0,
        },
        [
            LightSheet::crossing_axis(0.05, 0.3, false),
            LightSheet::crossing_axis(0.05, 0.3, true),
        ],
    )
}

/// Noise-free lines from a tilting, rolling camera: every start of the
/// grid region converges to the truth and the verdict comes by the bound.
#[test]
fn the_multi_start_solver_recovers_thirty_percent_wrong_intrinsics() {
    let (truth, sheets) = cross_hair_rig();
    let nominal = Intrinsics {
        alpha_u: 420.0,
        alpha_v: 770.0,
        u0: 225.0,
        v0: 310.0,
    };
    let face = Face {
        normal: Vector3::new(0.2, -0.1, 1.0).normalize(),
        offset: 0.25,
    };
    let seed = Face {
        normal: Vector3::new(0.1, 0.0, 1.0).normalize(),
        offset: 0.3,
    };
    let mut cal = SelfCalibration::new(EkfConfig::default(), &nominal, seed);
    let cov = Matrix2::new(1e-8, 0.0, 0.0, 1e-3);
    let mut identified_at = None;
    for k in 0..6000 {
        let t = f64::from(k) * 1e-3;
        let pose = Pose {
            orientation: UnitQuaternion::from_scaled_axis(Vector3::new(
                0.1 * (1.3 * t).sin(),
                -0.1 * (0.7 * t).sin(),
                0.2 * t.sin(),
            )),
            centre: Vector3::zeros(),
        };
        let fits: [Option<LineFit>; 2] = core::array::from_fn(|s| {
            let l = predict(&truth, &face, &sheets[s], &pose).unwrap();
            fit(l, cov)
        });
        cal.add_sample(&pose, &sheets, &fits);
        cal.iterate();
        if cal.judge(t) == Verdict::Identified {
            identified_at = Some(t);
            break;
        }
    }
    let est = cal.intrinsics().to_array();
    println!(
        "σ̂ {est:?} at {identified_at:?} s, bound {:?}, χ²/dof {:.3e}, live {}, eig {:?}",
        cal.bound(),
        cal.chi2_per_dof(),
        cal.live_hypotheses(),
        cal.eigenvalues()
    );
    assert!(identified_at.is_some(), "identified by the bound");
    for (e, t) in est.iter().zip(truth.to_array()) {
        assert!((e - t).abs() / t < 1e-3, "σ̂ {est:?} vs {truth:?}");
    }
    assert!(cal.face().normal.angle(&face.normal) < 1e-3);
}

/// Box–Muller on a small LCG: a deterministic normal deviate for tests.
fn gauss(state: &mut u64) -> f64 {
    let mut uniform = || {
        *state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    };
    let (a, b) = (uniform(), uniform());
    (-2.0 * a.ln()).sqrt() * (2.0 * core::f64::consts::PI * b).cos()
}

#[test]
fn with_noise_the_error_is_within_a_few_bounds() {
    let (truth, sheets) = cross_hair_rig();
    let nominal = Intrinsics {
        alpha_u: 780.0,
        alpha_v: 420.0,
        u0: 225.0,
        v0: 310.0,
    };
    let face = Face {
        normal: Vector3::new(0.2, -0.1, 1.0).normalize(),
        offset: 0.45,
    };
    let seed_face = Face {
        normal: Vector3::new(0.1, 0.0, 1.0).normalize(),
        offset: 0.5,
    };
    let (st, sr) = (1e-4_f64, 0.05_f64);
    let cov = Matrix2::new(st * st, 0.0, 0.0, sr * sr);
    let mut worst_ratio: f64 = 0.0;
    for run in 0..4u64 {
        let mut rng = 0x1234_5678 ^ run;
        let mut cal = SelfCalibration::new(EkfConfig::default(), &nominal, seed_face);
        let mut verdict = None;
        for k in 0..8000 {
            let t = f64::from(k) * 1e-3;
            let p = 2.0 * core::f64::consts::PI * 0.25 * t;
            let pose = Pose {
                orientation: UnitQuaternion::from_scaled_axis(Vector3::new(
                    0.14 * (1.3 * p).sin(),
                    0.14 * (0.7 * p).sin(),
                    0.35 * p.sin(),
                )),
                centre: Vector3::zeros(),
            };
            let fits: [Option<LineFit>; 2] = core::array::from_fn(|s| {
                let mut l = predict(&truth, &face, &sheets[s], &pose).unwrap();
                l.theta += st * gauss(&mut rng);
                l.rho += sr * gauss(&mut rng);
                fit(l, cov)
            });
            cal.add_sample(&pose, &sheets, &fits);
            cal.iterate();
            if cal.judge(t) != Verdict::Collecting {
                verdict = Some((cal.verdict(), t));
                break;
            }
        }
        let est = cal.intrinsics().to_array();
        let bound = cal.bound();
        let ratio = (0..4)
            .map(|i| ((est[i] - truth.to_array()[i]) / truth.to_array()[i]).abs() / bound[i])
            .fold(0.0, f64::max);
        println!("run {run}: {verdict:?} σ̂ {est:?} bound {bound:?} error/bound {ratio:.2}");
        assert_eq!(verdict.map(|v| v.0), Some(Verdict::Identified));
        worst_ratio = worst_ratio.max(ratio);
    }
    assert!(worst_ratio < 4.0, "error {worst_ratio:.1} bounds");
}

#[test]
fn a_pure_roll_is_declared_not_identifiable() {
    let truth = Intrinsics {
        alpha_u: 600.0,
        alpha_v: 600.0,
        u0: 320.0,
        v0: 240.0,
    };
    let sheets = [LightSheet::crossing_axis(0.05, 0.3, false)];
    let face = Face {
        normal: Vector3::new(0.2, -0.1, 1.0).normalize(),
        offset: 0.25,
    };
    let nominal = Intrinsics {
        alpha_u: 500.0,
        alpha_v: 500.0,
        ..truth
    };
    let config = EkfConfig {
        max_acquire_s: 2.0,
        ..EkfConfig::default()
    };
    let mut cal = SelfCalibration::new(config, &nominal, face);
    let cov = Matrix2::new(1e-8, 0.0, 0.0, 1e-3);
    let mut verdict = Verdict::Collecting;
    for k in 0..2500 {
        let t = f64::from(k) * 1e-3;
        let pose = Pose {
            orientation: UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 0.3 * t.sin())),
            centre: Vector3::zeros(),
        };
        let l = predict(&truth, &face, &sheets[0], &pose).unwrap();
        cal.add_sample(&pose, &sheets, &[fit(l, cov)]);
        cal.iterate();
        verdict = cal.judge(t);
        if verdict != Verdict::Collecting {
            break;
        }
    }
    println!("bound {:?}", cal.bound());
    assert_eq!(verdict, Verdict::NotIdentifiable);
    assert!(cal.bound().iter().any(|b| *b > 0.01));
}

#[test]
fn the_buffer_spans_the_whole_acquisition_and_counts_every_sample() {
    let nominal = Intrinsics {
        alpha_u: 600.0,
        alpha_v: 600.0,
        u0: 320.0,
        v0: 240.0,
    };
    let face = Face {
        normal: Vector3::z(),
        offset: 0.3,
    };
    let mut cal = SelfCalibration::new(EkfConfig::default(), &nominal, face);
    let sheets = [LightSheet::crossing_axis(0.05, 0.3, false)];
    let line = ImageLine {
        theta: 0.1,
        rho: 300.0,
    };
    let pose = Pose {
        orientation: UnitQuaternion::identity(),
        centre: Vector3::zeros(),
    };
    for _ in 0..5000 {
        cal.add_sample(
            &pose,
            &sheets,
            &[fit(line, Matrix2::new(1e-6, 0.0, 0.0, 1e-2))],
        );
    }
    let (samples, held) = cal.samples();
    assert_eq!(samples, 5000);
    assert!(held <= CAPACITY && held > CAPACITY / 4);
    assert!((cal.total_count - 5000.0).abs() <= cal.stride as f64);
    assert!(cal.lines[held - 1].tick > 4900);
}
