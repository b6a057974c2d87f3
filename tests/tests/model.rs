//! The model against ground truth: det H = τ (method.md §3) on random poses,
//! and bit-for-bit determinism of the closed loop.

use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use reach_core::control::ControllerKind;
use reach_sim::rng::Rng;
use reach_tests::{run_in_process, scenario, servo_config};

#[test]
fn homography_determinant_equals_tau_on_random_poses() {
    // Goal frame G: face n*ᵀX = r*. Current frame C with X_C = R X_G + t.
    // Then r = r* + (R n*)ᵀ t, and det(R + t n*ᵀ / r*) must equal τ = r / r*.
    let mut rng = Rng::new(11);
    for _ in 0..1000 {
        let n_goal = Vector3::new(rng.range(-0.5, 0.5), rng.range(-0.5, 0.5), 1.0).normalize();
        let r_goal = rng.range(0.1, 3.0);
        let rotation = UnitQuaternion::from_scaled_axis(Vector3::new(
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
        ));
        let t = Vector3::new(
            rng.range(-0.5, 0.5),
            rng.range(-0.5, 0.5),
            rng.range(-0.5, 0.5),
        );
        // τ from the face transformed into C, point by point.
        let foot = n_goal * r_goal;
        let foot_c = rotation * foot + t;
        let n_c = rotation * n_goal;
        let tau = n_c.dot(&foot_c) / r_goal;
        let r: Matrix3<f64> = rotation.to_rotation_matrix().into_inner();
        let h = r + t * n_goal.transpose() / r_goal;
        assert!(
            (h.determinant() - tau).abs() < 1e-9 * tau.abs().max(1.0),
            "det H {} vs τ {tau}",
            h.determinant()
        );
    }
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
