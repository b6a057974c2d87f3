//! In-process closed loop (method.md §5 and §7): the simulator's renderer and
//! exact SE(3) robot around the servo core's `Servo::step`.

use ipc_types::ServoState;
use reach_core::control::{ControllerKind, IbvsVariant};
use reach_tests::{Run, run_in_process, scenario, servo_config};

/// After Acquiring, τ must follow τ* + (τ0 − τ*) e^{−λ t} within 1 % of τ0 − τ*.
fn assert_exponential_tau(run: &Run, lambda: f64, label: &str) {
    let k0 = run.servo_start();
    let (t0, tau0) = (run.ticks[k0].time_s, run.ticks[k0].tau);
    let span = (tau0 - 1.0).abs();
    let mut worst: f64 = 0.0;
    for t in &run.ticks[k0..] {
        let expected = 1.0 + (tau0 - 1.0) * (-lambda * (t.time_s - t0)).exp();
        worst = worst.max((t.tau - expected).abs() / span);
    }
    println!(
        "{label}: servo from t = {t0:.3} s at τ0 = {tau0:.4}; worst deviation from the exponential {:.4} %",
        worst * 100.0
    );
    assert!(
        worst <= 0.01,
        "{label}: τ left the exponential by {:.3} % of τ0 − τ*",
        worst * 100.0
    );
}

fn summary(run: &Run, label: &str) {
    let last = run.last();
    println!(
        "{label}: converged at {:?} s, final τ {:.5}, θ err {:.3e} rad, ρ err {:.3e} px, max path deviation {:.3} mm, mean {:.3} mm, rejected {}",
        run.converged_at(),
        last.tau,
        last.feature_error[0],
        last.feature_error[1],
        run.max_path_deviation() * 1e3,
        run.mean_path_deviation() * 1e3,
        run.rejected,
    );
}

#[test]
fn paper_quaternion_law_follows_the_exponential() {
    let s = scenario("paper");
    let run = run_in_process(&s, &servo_config(&s, ControllerKind::Quaternion), 80.0);
    summary(&run, "paper/quaternion");
    assert!(
        run.ticks[0].state == ServoState::Acquiring,
        "one sheet starts by acquiring the normal"
    );
    assert_exponential_tau(&run, s.control.gains.translation_per_s, "paper/quaternion");
    // 80 s at λ_t = 0.1/s: e^-8 of the τ error is left by the law; 1 %
    // (the exponential's own tolerance) is what the test allows.
    assert!(
        run.tau_error_left() <= 0.01,
        "τ error left: {:.2e} of the start's",
        run.tau_error_left()
    );
    // Noise-free: the path is straight up to integration error (straightness,
    // deviation over path length, method.md §8).
    let straightness = run.max_path_deviation() / (run.goal - run.start).norm();
    assert!(
        straightness < 1e-4,
        "paper path bent: straightness {straightness:.2e}"
    );
}

#[test]
fn workcell_quaternion_law_is_straight_and_exponential() {
    let s = scenario("workcell");
    let run = run_in_process(&s, &servo_config(&s, ControllerKind::Quaternion), 10.0);
    summary(&run, "workcell/quaternion");
    assert_exponential_tau(
        &run,
        s.control.gains.translation_per_s,
        "workcell/quaternion",
    );
    let deviation = run.max_path_deviation();
    assert!(
        deviation <= 1e-3,
        "camera centre left the straight line by {:.3} mm",
        deviation * 1e3
    );
    assert!(
        run.converged_at().is_some(),
        "workcell must converge within 10 s"
    );
}

/// The share of the truth's τ error a baseline may leave at the end of its
/// run; a controller that does nothing leaves exactly 1. Bounds from the
/// measured (deterministic, lockstep) runs: on the workcell the kf and
/// current-Jacobian baselines converge (4.7e-3 and 5.7e-3 left), IBVS with L*
/// fixed at the goal loses the stripe after removing 16 % (0.838 left); on
/// the paper rig it loses it after 2 % (0.977 left, README).
fn baseline_tau_error_left(
    scenario: &str,
    controller: ControllerKind,
    variant: IbvsVariant,
) -> f64 {
    match (scenario, controller, variant) {
        ("workcell", ControllerKind::Ibvs, IbvsVariant::Desired) => 0.9,
        ("workcell", _, _) => 0.05,
        _ => 0.99,
    }
}

#[test]
fn baselines_never_drive_away_and_current_jacobian_ibvs_is_straight_on_workcell() {
    for name in ["workcell", "paper"] {
        let s = scenario(name);
        let duration = if name == "paper" { 80.0 } else { 10.0 };
        for (label, controller, variant) in [
            ("ibvs", ControllerKind::Ibvs, IbvsVariant::Desired),
            ("ibvs-current", ControllerKind::Ibvs, IbvsVariant::Current),
            ("ibvs-kf", ControllerKind::IbvsKf, IbvsVariant::Desired),
        ] {
            let mut cfg = servo_config(&s, controller);
            cfg.ibvs_variant = variant;
            let run = run_in_process(&s, &cfg, duration);
            let label = format!("{name}/{label}");
            summary(&run, &label);
            // Graded by the truth: commands stayed finite, every sample was
            // stepped, and no baseline drove the camera away from the face.
            assert_eq!(run.ticks.len(), (duration * 1000.0) as usize);
            assert!(run.ticks.iter().all(|t| t.speed.is_finite()));
            let tau0 = run.ticks[0].tau;
            assert!(
                run.ticks.iter().all(|t| t.tau <= tau0 * 1.01),
                "{label}: moved away from the face"
            );
            // What a controller that does nothing would not do: the truth's
            // τ error shrinks by the stated factor.
            let (tau_left, features_left) = (run.tau_error_left(), run.feature_error_left());
            println!(
                "{label}: τ error left {tau_left:.3e}, worst feature error left {features_left:.3e}"
            );
            let allowed = baseline_tau_error_left(name, controller, variant);
            assert!(
                tau_left <= allowed,
                "{label}: {tau_left:.3e} of the τ error left, more than {allowed:.1e}"
            );
            // IBVS with the current interaction matrix is straight as well: the
            // features depend on (n, r) only, so its pseudo-inverse gives v ∥ n.
            if name == "workcell" && variant == IbvsVariant::Current {
                assert!(run.converged_at().is_some(), "{label} converges");
                assert!(
                    run.max_path_deviation() < 1e-3,
                    "{label}: {:.3} mm off the line",
                    run.max_path_deviation() * 1e3
                );
            }
        }
    }
}

/// The workcell from a start at `tau` and `angle_rad`, with its grasping
/// face's normal in the world (away from the camera): the moving-face
/// tests' scene.
fn workcell_from(
    tau: f64,
    angle_rad: f64,
) -> (reach_sim::scenario::Scenario, nalgebra::Vector3<f64>) {
    let mut s = scenario("workcell");
    s.start.tau = tau;
    s.start.angle_rad = angle_rad;
    let n = reach_sim::Simulator::new(s.clone())
        .unwrap()
        .world()
        .face_normal;
    (s, n)
}

/// Sets the object moving rigidly at `velocity` (world frame) from `start_s`.
fn set_moving(
    s: &mut reach_sim::scenario::Scenario,
    velocity: nalgebra::Vector3<f64>,
    start_s: f64,
) {
    s.object.motion = Some(reach_sim::scenario::MotionConfig {
        velocity_m_s: velocity.into(),
        start_s,
        ..reach_sim::scenario::MotionConfig::default()
    });
}

/// Issue 26's starting point, measured on the lockstep loop `reach demo`
/// runs: a face that comes towards the camera along its normal at V leaves
/// the plain distance law (no feedforward) lagging by V/λ_t in steady state
/// (its translation along n is λ_t (r − r*), which must equal the face's
/// speed: the camera holds r = r* − V/λ_t, closer than the goal, and backs
/// away at V). Graded by the emulator's truth: the distance to the moving
/// face, and the camera's speed.
#[test]
fn a_face_coming_at_the_camera_leaves_the_plain_law_lagging_by_v_over_lambda() {
    // The workcell's own start.
    let (mut s, n) = workcell_from(3.0, std::f64::consts::FRAC_PI_6);
    s.noise = reach_sim::scene::NoiseConfig::default();
    let speed = 0.02;
    // Against the grasping face's normal (which points away from the
    // camera): towards the camera.
    set_moving(&mut s, -n * speed, 2.0);
    let run = run_in_process(&s, &servo_config(&s, ControllerKind::Quaternion), 20.0);
    let lambda = s.control.gains.translation_per_s;
    let expected = -speed / lambda;
    // The last 2 s: 18 time constants after the motion began.
    let tail: Vec<_> = run
        .truth
        .iter()
        .filter(|t| t.header.sim_time_ns as f64 * 1e-9 > 18.0)
        .collect();
    assert!(!tail.is_empty());
    for t in &tail {
        let lag = t.distance_m - s.goal.distance_m;
        assert!(
            (lag - expected).abs() < 0.02 * expected.abs(),
            "at {:.2} s the camera is {:.2} mm from the goal distance; V/λ_t predicts {:.2} mm",
            t.header.sim_time_ns as f64 * 1e-9,
            lag * 1e3,
            expected * 1e3
        );
    }
    let (first, last) = (tail[0], tail[tail.len() - 1]);
    let dt = (last.header.sim_time_ns - first.header.sim_time_ns) as f64 * 1e-9;
    let moved = (nalgebra::Vector3::from(last.camera_in_world.position_m)
        - nalgebra::Vector3::from(first.camera_in_world.position_m))
    .dot(&(-n));
    assert!(
        (moved / dt - speed).abs() < 0.02 * speed,
        "the camera backs away at {:.4} m/s, the face comes at {speed}",
        moved / dt
    );
    eprintln!(
        "plain law on a face coming at {speed} m/s: lag {:.2} mm (V/λ_t {:.2} mm)",
        (last.distance_m - s.goal.distance_m) * 1e3,
        expected * 1e3
    );
}

/// Issue 26's laws: the same face coming at the camera, now at 0.05 m/s
/// (a plain-law lag of 100 mm), with the face's motion estimated from the
/// stripe and fed forward (`servo.motion.feedforward`). Every law tracks
/// it: in the last 2 s the camera holds the goal distance to the moving
/// face within 1 mm and its normal within 0.2°, by the emulator's truth,
/// with the stripe noise on. The start is one every law reaches (IBVS
/// loses the stripe from the workcell's own), and the face starts moving
/// once they have.
#[test]
fn with_the_face_motion_fed_forward_every_law_holds_the_goal_on_a_moving_face() {
    let (mut s, n) = workcell_from(1.3, 0.1);
    let speed = 0.05;
    set_moving(&mut s, -n * speed, 8.0);
    let goal_normal = nalgebra::Vector3::from(s.goal.normal_in_goal).normalize();
    for controller in ControllerKind::ALL {
        let mut config = servo_config(&s, controller);
        config.motion.feedforward = true;
        let run = run_in_process(&s, &config, 22.0);
        let tail: Vec<_> = run
            .truth
            .iter()
            .filter(|t| t.header.sim_time_ns as f64 * 1e-9 > 20.0)
            .collect();
        assert!(!tail.is_empty());
        let (mut worst_d, mut worst_n) = (0.0f64, 0.0f64);
        for t in &tail {
            worst_d = worst_d.max((t.distance_m - s.goal.distance_m).abs());
            worst_n = worst_n.max(nalgebra::Vector3::from(t.normal_in_camera).angle(&goal_normal));
        }
        eprintln!(
            "{}: face coming at {speed} m/s with feed-forward: worst distance error {:.3} mm, normal {:.4}° in the last 2 s (plain-law lag {:.1} mm)",
            controller.name(),
            worst_d * 1e3,
            worst_n.to_degrees(),
            speed / s.control.gains.translation_per_s * 1e3
        );
        assert!(
            worst_d < 1e-3,
            "{}: {:.3} mm",
            controller.name(),
            worst_d * 1e3
        );
        assert!(
            worst_n < 0.2f64.to_radians(),
            "{}: {:.4}°",
            controller.name(),
            worst_n.to_degrees()
        );
        let last = run.last();
        assert_eq!(last.state, ServoState::Converged, "{}", controller.name());
    }
}

/// `servo.goal.centre_on_face` (issue 26): a face small enough that the
/// stripe's ends lie on its edges slides within its own plane at 0.05 m/s.
/// Its sliding is estimated from the stripe's end points and fed forward,
/// and the centring term holds the lines' crossing on the face's centre:
/// by the emulator's truth the stripe never leaves the face, and in the
/// last 2 s the crossing is within 2 mm of the face's centre and the
/// distance within 1 mm of the goal's. Without centring the same face
/// carries the stripe off its edge.
#[test]
fn a_face_sliding_sideways_stays_centred_under_the_stripe() {
    let (mut s, n) = workcell_from(1.5, 0.15);
    s.object.face_size_m = 0.15;
    let across = (nalgebra::Vector3::x() - n * n.x).normalize();
    let speed = 0.05;
    set_moving(&mut s, across * speed, 6.0);
    let moving_from = 6.0;
    for centre in [true, false] {
        let mut config = servo_config(&s, ControllerKind::Quaternion);
        config.motion.feedforward = true;
        config.goal.centre_on_face = centre;
        let run = run_in_process(&s, &config, 16.0);
        let lost = run
            .ticks
            .iter()
            .find(|t| t.time_s > moving_from && t.state == ServoState::Halted)
            .map(|t| t.time_s);
        if !centre {
            eprintln!("without centring the stripe is lost at {lost:?} s");
            assert!(lost.is_some(), "the sliding face must carry the stripe off");
            continue;
        }
        assert_eq!(lost, None, "the stripe left the face");
        let tail: Vec<_> = run
            .truth
            .iter()
            .filter(|t| t.header.sim_time_ns as f64 * 1e-9 > 14.0)
            .collect();
        let (mut worst_c, mut worst_d) = (0.0f64, 0.0f64);
        for t in &tail {
            worst_c = worst_c.max(nalgebra::Vector3::from(t.centre_offset_m).norm());
            worst_d = worst_d.max((t.distance_m - s.goal.distance_m).abs());
        }
        let first = nalgebra::Vector3::from(run.truth[0].centre_offset_m).norm();
        eprintln!(
            "face sliding at {speed} m/s, centred: offset from the face centre {:.3} mm at the start, worst {:.3} mm in the last 2 s; distance error {:.3} mm",
            first * 1e3,
            worst_c * 1e3,
            worst_d * 1e3
        );
        assert!(worst_c < 2e-3, "{:.3} mm", worst_c * 1e3);
        assert!(worst_d < 1e-3, "{:.3} mm", worst_d * 1e3);
    }
}

/// Bad input for issue 26: a face that comes at the camera faster than the
/// daemon may move (0.3 m/s against a 0.25 m/s limit). Once the estimate
/// says so the servo halts as `Unreachable` rather than chase it at
/// saturation: zero twist with halt on those steps, counted in the status,
/// and no commanded twist ever beyond the limits.
#[test]
fn a_face_faster_than_the_limits_is_reported_unreachable_not_chased() {
    let (mut s, n) = workcell_from(1.3, 0.1);
    set_moving(&mut s, -n * 0.3, 6.0);
    let mut config = servo_config(&s, ControllerKind::Quaternion);
    config.motion.feedforward = true;
    let (v_max, w_max) = (config.v_max_m_s, config.w_max_rad_s);
    let limits = reach_launcher::lockstep::Limits {
        time_limit_s: 7.0,
        ..reach_launcher::lockstep::Limits::for_scenario(&s)
    };
    let (mut unreachable, mut worst_v, mut worst_w, mut counted) = (0u64, 0.0f64, 0.0f64, 0u64);
    let mut before_motion = true;
    reach_launcher::lockstep::run_observed(&s, &config, &limits, false, false, |step| {
        let out = step.output;
        worst_v = worst_v.max(out.twist.v.norm());
        worst_w = worst_w.max(out.twist.w.norm());
        if out.state == ServoState::Unreachable {
            unreachable += 1;
            assert!(out.halt && out.twist.v.norm() == 0.0 && out.twist.w.norm() == 0.0);
            assert!(!before_motion, "unreachable before the face moved");
        }
        before_motion = step.truth.header.sim_time_ns < 6_000_000_000;
        counted = out.report.motion.unreachable_steps;
    })
    .unwrap();
    eprintln!(
        "a face at 0.3 m/s: {unreachable} steps Unreachable (counted {counted}); largest |v| {worst_v:.4} m/s, |w| {worst_w:.4} rad/s"
    );
    assert!(unreachable > 100, "{unreachable}");
    assert_eq!(counted, unreachable);
    assert!(worst_v <= v_max * (1.0 + 1e-9) && worst_w <= w_max * (1.0 + 1e-9));
}

/// `servo.goal.centring = "camera"` (the default, docs/moving.md
/// "Centring"): centring drives the camera centre straight to where it is
/// once the lines cross on the face's centre. On three `random-moving`
/// cases with the part held still (their crossing starts about 50 mm off the
/// face's centre), by the emulator's truth: the camera centre's path in the
/// object's frame stays within 1 % of its length of the straight segment to
/// where the run ended, and the crossing ends within 2 mm of the face's
/// centre. Centring the crossing instead (`"crossing"`) bends the same
/// reach; its figure is printed beside.
#[test]
fn centring_the_camera_centre_reaches_the_face_centre_on_a_straight_line() {
    use reach_core::servo::Centring;
    for seed in [3u64, 10, 20] {
        let mut s = reach_sim::scenario::Scenario::random_moving(seed);
        s.object.motion = None;
        let mut straightness = [0.0; 2];
        for (k, centring) in [Centring::Camera, Centring::Crossing]
            .into_iter()
            .enumerate()
        {
            let mut config = servo_config(&s, ControllerKind::Quaternion);
            config.goal.centring = centring;
            assert!(config.goal.centre_on_face && config.motion.feedforward);
            let run = run_in_process(&s, &config, 15.0);
            let start = run
                .ticks
                .iter()
                .position(|t| matches!(t.state, ServoState::Servoing | ServoState::Converged))
                .expect("the servo ran");
            let servo = &run.truth[start..];
            let last = servo.last().unwrap();
            straightness[k] = reach_sim::metrics::straightness_towards(
                servo,
                &reach_sim::metrics::position_in_object(last),
            );
            let offset = nalgebra::Vector3::from(last.centre_offset_m).norm();
            let first = nalgebra::Vector3::from(servo[0].centre_offset_m).norm();
            eprintln!(
                "seed {seed} {centring:?}: straightness {:.2} %, crossing {:.1} mm off the centre at the start, {:.2} mm at the end",
                straightness[k] * 100.0,
                first * 1e3,
                offset * 1e3
            );
            assert_eq!(
                last_state(&run),
                ServoState::Converged,
                "seed {seed} {centring:?}"
            );
            assert!(
                offset < 2e-3,
                "seed {seed} {centring:?}: {:.2} mm",
                offset * 1e3
            );
        }
        assert!(
            straightness[0] < 0.01,
            "seed {seed}: {:.2} %",
            straightness[0] * 100.0
        );
    }
}

fn last_state(run: &Run) -> ServoState {
    run.ticks.last().map_or(ServoState::Halted, |t| t.state)
}

/// The face's turn about its own normal (docs/moving.md, "The turn about
/// the normal"): `random-moving` seed 12 turns at about 0.026 rad/s about
/// it, which the plane cannot show. With the shipped settings the camera
/// dithers about the normal, the turn is estimated from the chords and fed
/// forward: by the emulator's truth, the estimate over the last 5 s is
/// within 8 mrad/s of the true turn on average (the wrong sign would be
/// 50 mrad/s off), and the reach stays within 2 % of
/// straight in the object's frame. Without the dither the turn is never
/// reported and the camera centre orbits the crossing: that reach is
/// printed beside, and is less straight.
#[test]
fn the_faces_turn_about_its_normal_is_estimated_under_the_dither_and_fed_forward() {
    use nalgebra::{Quaternion, UnitQuaternion, Vector3};
    use reach_launcher::lockstep::{self, Limits};
    let s = reach_sim::scenario::Scenario::random_moving(12);
    let mut straightness = [0.0; 2];
    for (k, dither) in [true, false].into_iter().enumerate() {
        let mut config = reach_launcher::daemon_config::servo_config(
            &s,
            ControllerKind::Quaternion,
            reach_core::servo::IntrinsicsMode::Known,
        )
        .unwrap();
        assert!(
            config.motion.spin_dither_rad_s > 0.0,
            "shipped with the dither"
        );
        if !dither {
            config.motion.spin_dither_rad_s = 0.0;
        }
        let mut truth = Vec::new();
        let mut start = None;
        // Over the last 5 s: (steps, steps reporting the turn, |error| summed).
        let (mut steps, mut reported, mut error) = (0u32, 0u32, 0.0f64);
        let eval = lockstep::run_observed(
            &s,
            &config,
            &Limits::for_scenario(&s),
            false,
            false,
            |step| {
                let t = step.truth;
                truth.push(*t);
                if start.is_none()
                    && matches!(
                        step.output.state,
                        ServoState::Servoing | ServoState::Converged
                    )
                {
                    start = Some(truth.len() - 1);
                }
                if t.header.sim_time_ns as f64 * 1e-9 < s.duration_s - 5.0 {
                    return;
                }
                let q = t.camera_in_world.orientation_wxyz;
                let r = UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]));
                let n_w = r * Vector3::from(t.normal_in_camera).normalize();
                let spin = n_w.dot(&Vector3::from(t.object_velocity.angular_rad_s));
                let m = &step.output.report.motion;
                steps += 1;
                if m.spin_std_rad_s > 0.0 {
                    reported += 1;
                    error += (m.spin_rad_s - spin).abs();
                }
            },
        )
        .unwrap();
        assert!(eval.success, "dither {dither}: {:?}", eval.failure);
        let servo = &truth[start.expect("the servo ran")..];
        straightness[k] = reach_sim::metrics::straightness_towards(
            servo,
            &reach_sim::metrics::position_in_object(servo.last().unwrap()),
        );
        let mean = error / f64::from(reported.max(1));
        eprintln!(
            "seed 12, dither {dither}: straightness {:.2} %, the turn reported on {reported} of the last {steps} steps, mean error {:.4} rad/s",
            straightness[k] * 100.0,
            mean
        );
        if dither {
            assert!(reported * 2 > steps, "reported on {reported} of {steps}");
            assert!(mean < 0.008, "mean error {mean} rad/s");
        } else {
            assert_eq!(reported, 0, "without the dither the turn is not observable");
        }
    }
    assert!(straightness[0] < 0.02, "{:.2} %", straightness[0] * 100.0);
    assert!(straightness[1] > straightness[0], "{straightness:?}");
}
