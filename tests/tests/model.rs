//! reach-core's model against reach-sim's independent geometry (the servo's
//! line formula and profile fit against the emulator's projected and
//! rendered stripe), and bit-for-bit determinism of the closed loop.

use ipc_types::{SimTruth, StripeSample};
use nalgebra::{UnitQuaternion, Vector3};
use reach_core::camera::Intrinsics;
use reach_core::control::ControllerKind;
use reach_core::geometry::wrap_angle;
use reach_core::profile::{ProfileConfig, ProfileProcessor};
use reach_core::servo::SheetConfig;
use reach_core::sheet::LightSheet;
use reach_sim::Simulator;
use reach_sim::rng::Rng;
use reach_sim::scenario::Scenario;
use reach_tests::{run_in_process, scenario, servo_config};

/// The emulator's scenario sheets as reach-core builds them from the same keys.
fn core_sheets(s: &Scenario) -> Vec<LightSheet> {
    s.sheets
        .iter()
        .map(|x| {
            SheetConfig {
                normal: x.normal,
                z0_m: x.z0_m,
                alpha_rad: x.alpha_rad,
                beta_rad: x.beta_rad,
                baseline_m: x.baseline_m,
            }
            .build("sheet")
            .unwrap()
        })
        .collect()
}

#[test]
fn the_servo_line_model_matches_the_emulators_projected_stripe() {
    // reach-core's ℓ = r n_s − z0 n (method.md §2) against reach-sim's image
    // of the sheet ∩ face line, written independently: a sign or convention
    // error in either shows here.
    let s = scenario("workcell");
    let world = s.world().unwrap();
    let sheets = core_sheets(&s);
    let camera = Intrinsics::from_array(s.camera.intrinsics);
    let mut rng = Rng::new(11);
    for _ in 0..500 {
        let q = UnitQuaternion::from_scaled_axis(Vector3::new(
            rng.range(-0.4, 0.4),
            rng.range(-0.4, 0.4),
            rng.range(-0.4, 0.4),
        ));
        let c = Vector3::new(
            rng.range(-0.05, 0.05),
            rng.range(-0.05, 0.05),
            rng.range(-0.3, 0.1),
        );
        let truth = s.model_features(&world, &q, &c);
        let n_c = q.inverse() * world.face_normal;
        let r = world.face_offset - world.face_normal.dot(&c);
        for (sheet, t) in sheets.iter().zip(&truth) {
            let model = sheet
                .stripe_line(&n_c, r)
                .and_then(|l| camera.line_to_pixel(&l))
                .unwrap();
            assert!(
                wrap_angle(model.theta - t[0]).abs() < 1e-9 && (model.rho - t[1]).abs() < 1e-6,
                "core ({}, {}) vs emulator {t:?}",
                model.theta,
                model.rho
            );
        }
    }
}

#[test]
fn the_servo_profile_fit_of_the_rendered_stripe_is_the_truth_line() {
    let mut base = scenario("workcell");
    base.object.kind = "plane".into();
    base.noise = reach_sim::scene::NoiseConfig::default();
    let mut rng = Rng::new(99);
    let mut checked = 0;
    for trial in 0..40 {
        let mut s = base.clone();
        if trial % 2 == 1 {
            s.sheets.truncate(1);
        }
        s.start.angle_rad = rng.range(0.0, 0.4);
        s.start.axis = [
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
        ];
        s.start.tau = rng.range(1.0, 3.0);
        let Ok(mut sim) = Simulator::new(s) else {
            continue;
        };
        let mut sample = Box::new(StripeSample::default());
        sim.sample(0, &mut sample);
        let mut truth = SimTruth::default();
        sim.truth(0, &mut truth);
        for sheet in 0..sample.sheet_count as usize {
            let profile = &sample.sheets[sheet];
            let mut processor = ProfileProcessor::new(ProfileConfig::default());
            let fit = processor.process(profile.points().unwrap()).unwrap();
            let (theta, rho) = (truth.features[2 * sheet], truth.features[2 * sheet + 1]);
            assert!(
                wrap_angle(fit.line.theta - theta).abs() < 1e-6,
                "θ {} vs {theta}",
                fit.line.theta
            );
            // 1e-6 of the image scale: ρ is in pixels.
            assert!(
                (fit.line.rho - rho).abs() < 1e-6 * 640.0,
                "ρ {} vs {rho}",
                fit.line.rho
            );
        }
        checked += 1;
    }
    assert!(checked >= 30, "only {checked} poses showed the stripe");
}

#[test]
fn same_inputs_same_bits() {
    let s = scenario("workcell");
    let cfg = servo_config(&s, ControllerKind::Quaternion);
    let a = run_in_process(&s, &cfg, 1.0);
    let b = run_in_process(&s, &cfg, 1.0);
    assert_eq!(a.ticks.len(), b.ticks.len());
    for (x, y) in a.ticks.iter().zip(&b.ticks) {
        assert_eq!(x.position.map(f64::to_bits), y.position.map(f64::to_bits));
        assert_eq!(x.tau_estimate.to_bits(), y.tau_estimate.to_bits());
    }
}

#[test]
fn daemon_defaults_are_the_workcell_goal() {
    let s = scenario("workcell");
    let expected = s.goal_features(&s.world().unwrap());
    let defaults = reach_rt::config::DaemonConfig::defaults();
    assert_eq!(defaults.servo.goal.features.len(), expected.len());
    for (a, b) in defaults.servo.goal.features.iter().zip(&expected) {
        assert!(
            (a[0] - b[0]).abs() < 1e-12 && (a[1] - b[1]).abs() < 1e-9,
            "{a:?} vs {b:?}"
        );
    }
    // And the shipped config file is the same as the defaults.
    let shipped =
        reach_rt::config::DaemonConfig::from_toml(include_str!("../../config/reachd.toml"))
            .unwrap();
    assert_eq!(shipped.servo.goal, defaults.servo.goal);
}
