//! Issue 27 end to end, on the shipped binaries: `reach calibrate` flies
//! its motion through reachd's MoveTo on an emulated rig whose sheets,
//! hand–eye and intrinsics are off the nominal config, writes
//! `calibration.toml`, and is graded here against the emulator's true rig
//! (computed from the scenario, not read from the procedure's report);
//! then `reach demo` reaches on the calibrated rig by the emulator's truth,
//! and its recording, with a hand–eye that is not the identity, replays
//! bit for bit. Also: reachd's `--calibration` and `[rig]` keys, the
//! emulator's flange against reach-core's mount, and MoveTo's refusals.

use ipc_types::{ControlKind, MoveTarget, RobotState, SimTruth, Twist, refusal};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use reach_core::rig::HandEye;
use reach_rt::config::Calibration;
use reach_sim::Simulator;
use reach_sim::scenario::Scenario;
use reach_tests::{binary, temp_path};
use std::process::Command;

fn quat(q: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
}

fn sheet_a(spec: &reach_config::SheetSpec) -> Vector3<f64> {
    let s = reach_core::sheet::LightSheet::from_spec(spec, "sheet").expect("sheet");
    s.normal / s.z0
}

fn json(path: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).expect("read")).expect("json")
}

#[test]
fn reach_calibrate_finds_a_random_rig_and_the_demo_reaches_on_it() {
    let seed = 3;
    let scenario = Scenario::load("random", Some(seed)).expect("random");
    let truth = scenario
        .rig
        .truth
        .clone()
        .expect("a random rig has [rig.truth]");
    // The rig really is off: sheets by degrees, the mount by millimetres.
    let he = scenario.true_hand_eye();
    let off_deg = quat(he.rotation_wxyz).angle().to_degrees();
    assert!(off_deg > 0.5, "{off_deg}");
    assert!(truth.sheet_z0_fraction.iter().any(|f| f.abs() > 0.01));

    let dir = temp_path("calibrate", "d");
    let out = Command::new(binary("reach"))
        .args([
            "calibrate",
            "--scenario",
            "random",
            "--seed",
            &seed.to_string(),
            "--out",
        ])
        .arg(&dir)
        .output()
        .expect("reach calibrate");
    let text = String::from_utf8_lossy(&out.stdout);
    println!("{text}");
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let cal = Calibration::from_toml(
        &std::fs::read_to_string(dir.join("calibration.toml")).expect("calibration.toml"),
    )
    .expect("reachd reads it");
    let report = json(&dir.join("report.json"));
    assert_eq!(report["undetermined"], serde_json::json!([]));
    // The motion went through reachd's loop, which allocated nothing.
    let daemon = &report["procedure"]["reachd"];
    assert!(daemon["ticks"].as_u64().unwrap() > 10_000, "{daemon}");
    assert_eq!(daemon["loop_heap_allocations"], 0, "{daemon}");
    let bound = |name: &str| -> f64 {
        report["parameters"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["name"] == name)
            .unwrap_or_else(|| panic!("{name}"))["bound"]
            .as_f64()
            .expect("bounded")
    };
    // Against the truth: the absolute targets, and each error
    // within 4 of its own bound.
    let mut worst: f64 = 0.0;
    for (j, (est, t)) in cal
        .servo
        .sheets
        .iter()
        .zip(scenario.true_sheets())
        .enumerate()
    {
        let (a, at) = (sheet_a(est), sheet_a(&t));
        let normal = a.angle(&at).to_degrees();
        let z0 = ((1.0 / a.norm()) / (1.0 / at.norm()) - 1.0).abs() * 100.0;
        assert!(normal < 0.05, "sheet {j}: {normal}°");
        assert!(z0 < 0.1, "sheet {j}: {z0} %");
        for (c, axis) in ["a_x", "a_y", "a_z"].iter().enumerate() {
            worst = worst.max((a[c] - at[c]).abs() / bound(&format!("sheets[{j}].{axis}")));
        }
    }
    let d = (quat(cal.rig.hand_eye.rotation_wxyz).inverse() * quat(he.rotation_wxyz)).scaled_axis();
    let dp = Vector3::from(cal.rig.hand_eye.translation_m) - Vector3::from(he.translation_m);
    assert!(d.norm().to_degrees() < 0.05, "{}°", d.norm().to_degrees());
    assert!(dp.norm() < 0.2e-3, "{} m", dp.norm());
    for (c, axis) in ["x", "y", "z"].iter().enumerate() {
        worst = worst.max(d[c].abs() / bound(&format!("hand_eye.rotation_{axis}")));
        worst = worst.max(dp[c].abs() / bound(&format!("hand_eye.translation_{axis}")));
    }
    for (c, name) in ["alpha_u", "alpha_v", "u0", "v0"].iter().enumerate() {
        let e = cal.servo.intrinsics[c] - scenario.camera.intrinsics[c];
        assert!(
            (e / scenario.camera.intrinsics[c]).abs() < 0.002,
            "{name}: {e}"
        );
        worst = worst.max(e.abs() / bound(&format!("intrinsics.{name}")));
    }
    println!("worst error: {worst:.2} bounds");
    assert!(worst < 4.0, "{worst}");

    // The reach on the calibrated rig, by the emulator's truth, beside the
    // reach on the true geometry.
    let demo = |calibration: &str, out: &std::path::Path| {
        let o = Command::new(binary("reach"))
            .args(["demo", "--scenario", "random", "--seed", &seed.to_string()])
            .args(["--calibration", calibration, "--out"])
            .arg(out)
            .output()
            .expect("reach demo");
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        json(&out.join("summary.json"))
    };
    let calibrated = demo(
        dir.join("calibration.toml").to_str().unwrap(),
        &dir.join("demo-calibrated"),
    );
    let reference = demo("true", &dir.join("demo-true"));
    for s in [&calibrated, &reference] {
        assert_eq!(s["success"], true, "{s}");
    }
    let err = |s: &serde_json::Value| s["final"]["position_err_m"].as_f64().unwrap();
    println!(
        "final position error: calibrated {:.4} mm, true {:.4} mm",
        err(&calibrated) * 1e3,
        err(&reference) * 1e3
    );
    assert!(err(&calibrated) <= 1.5 * err(&reference).max(1e-5));
    // reachd ran with the file's hand–eye (not the identity), and the
    // recording replays through the same mapping bit for bit.
    let config = std::fs::read_to_string(dir.join("demo-calibrated/reachd.toml")).unwrap();
    assert!(config.contains("[rig.hand_eye]"), "{config}");
    let replay = Command::new(binary("reach"))
        .arg("replay")
        .arg(dir.join("demo-calibrated/run.mcap"))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&replay.stdout);
    assert!(replay.status.success(), "{text}");
    assert!(text.contains(": 0 commands differ"), "{text}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn reachd_takes_a_calibration_and_refuses_a_bad_one_naming_the_key() {
    let good = "[servo]\nintrinsics = [610.0, 605.0, 322.0, 238.0]\n\n\
                [[servo.sheets]]\nnormal = [-6.1, 0.05, 1.0]\nz0_m = 0.31\n\n\
                [[servo.sheets]]\nnormal = [0.02, -5.9, 1.0]\nz0_m = 0.29\n\n\
                [rig.hand_eye]\nrotation_wxyz = [0.9998476951563913, 0.0, 0.01745240643728351, 0.0]\n\
                translation_m = [0.01, 0.0, 0.12]\n";
    let path = temp_path("calibration", "toml");
    std::fs::write(&path, good).unwrap();
    let out = Command::new(binary("reachd"))
        .args(["--print-config", "--calibration"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let printed = reach_tests::printed_config(&out);
    assert_eq!(
        printed["rig"]["hand_eye"]["translation_m"][2].as_float(),
        Some(0.12)
    );
    assert_eq!(printed["servo"]["intrinsics"][0].as_float(), Some(610.0));
    assert_eq!(printed["servo"]["sheets"][1]["z0_m"].as_float(), Some(0.29));
    for (bad, key) in [
        (
            good.replace("0.9998476951563913", "0.9"),
            "rig.hand_eye.rotation_wxyz",
        ),
        (
            good.replace("z0_m = 0.29", "z0_m = -0.29"),
            "servo.sheets[1].z0_m",
        ),
        (good.replace("translation_m", "translation"), "rig.hand_eye"),
    ] {
        std::fs::write(&path, bad).unwrap();
        let out = Command::new(binary("reachd"))
            .args(["--print-config", "--calibration"])
            .arg(&path)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{err}");
        assert!(err.contains(key), "{key}: {err}");
    }
    let out = Command::new(binary("reachd"))
        .args([
            "--print-config",
            "--calibration",
            "/nonexistent/calibration.toml",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let _ = std::fs::remove_file(&path);
}

/// The emulator's robot reports its flange through the rig's true mount
/// (its own code); reach-core's mount maps that report back onto the
/// emulator's true camera, and a camera twist sent as reach-core's flange
/// twist moves the emulated camera by that twist.
#[test]
fn the_emulated_flange_and_reach_cores_mount_agree() {
    let scenario = Scenario::load("random", Some(7)).expect("random");
    let mount = HandEye::from_spec(&scenario.true_hand_eye());
    let mut sim = Simulator::new(scenario).expect("emulator");
    let (mut state, mut truth) = (RobotState::default(), SimTruth::default());
    sim.robot_state(1, &mut state);
    sim.truth(1, &mut truth);
    let camera = mount.camera_state(&state);
    let p = Vector3::from(camera.camera_in_world.position_m);
    assert!((p - Vector3::from(truth.camera_in_world.position_m)).norm() < 1e-12);
    let q = quat(camera.camera_in_world.orientation_wxyz);
    assert!(q.angle_to(&quat(truth.camera_in_world.orientation_wxyz)) < 1e-12);
    // The flange differs from the camera by the mount.
    let flange = Vector3::from(state.camera_in_world.position_m);
    assert!((flange - p).norm() > 1e-4);

    let wanted = Twist {
        linear_m_s: [0.02, -0.01, 0.03],
        angular_rad_s: [0.05, 0.1, -0.08],
    };
    let sent = mount.flange_twist(&wanted);
    sim.command(sent.linear_m_s, sent.angular_rad_s, false, 1);
    for _ in 0..50 {
        sim.advance();
    }
    sim.robot_state(2, &mut state);
    let executing = mount.camera_state(&state).twist_in_camera;
    for k in 0..3 {
        assert!(
            (executing.linear_m_s[k] - wanted.linear_m_s[k]).abs() < 1e-9,
            "{executing:?}"
        );
        assert!(
            (executing.angular_rad_s[k] - wanted.angular_rad_s[k]).abs() < 1e-9,
            "{executing:?}"
        );
    }
}

#[test]
fn move_to_is_refused_armed_without_a_sensor_or_with_a_bad_target() {
    use reach_rt::control_loop::apply_request;
    let s = reach_tests::scenario("workcell");
    let cfg = reach_tests::servo_config(&s, reach_core::control::ControllerKind::Quaternion);
    let mut servo = reach_core::servo::Servo::new(&reach_core::servo::ServoConfig {
        start_armed: false,
        ..cfg
    })
    .unwrap();
    let target = MoveTarget {
        position_m: [0.0, 0.0, -0.05],
        rotation_vector_rad: [0.0, 0.1, 0.0],
    };
    assert_eq!(MoveTarget::of(&target.request()), Some(target));
    assert_eq!(
        apply_request(&mut servo, &target.request(), true),
        refusal::NO_SENSOR
    );
    // A sample and the robot state: the servo has seen the sensor.
    let mut sim = Simulator::new(s).unwrap();
    let (mut sample, mut robot) = (Box::default(), RobotState::default());
    sim.sample(1, &mut sample);
    sim.robot_state(1, &mut robot);
    let _ = servo.step(&reach_core::servo::Inputs {
        sample: &sample,
        robot: &robot,
    });
    let mut bad = target.request();
    bad.goal.features[1] = f64::NAN;
    assert_eq!(apply_request(&mut servo, &bad, true), refusal::BAD_REQUEST);
    assert_eq!(
        apply_request(&mut servo, &target.request(), false),
        refusal::NO_SENSOR
    );
    // Armed toward a goal: a MoveTo must wait for a disarm.
    let arm = reach_launcher::control::ControlClient::arm(None);
    assert_eq!(apply_request(&mut servo, &arm, true), refusal::NONE);
    assert_eq!(
        apply_request(&mut servo, &target.request(), true),
        refusal::ALREADY_ARMED
    );
    let disarm = reach_launcher::control::ControlClient::simple(ControlKind::Disarm);
    assert_eq!(apply_request(&mut servo, &disarm, true), refusal::NONE);
    assert_eq!(
        apply_request(&mut servo, &target.request(), true),
        refusal::NONE
    );
    // It moves by the robot's pose toward the target: a short step along
    // its twist (camera frame) brings the centre and the orientation closer.
    let out = servo.step(&reach_core::servo::Inputs {
        sample: &sample,
        robot: &robot,
    });
    assert!(!out.halt);
    let r = quat(robot.camera_in_world.orientation_wxyz);
    let c = Vector3::from(robot.camera_in_world.position_m);
    let (r_goal, c_goal) = (
        UnitQuaternion::from_scaled_axis(Vector3::from(target.rotation_vector_rad)),
        Vector3::from(target.position_m),
    );
    let dt = 1e-3;
    let c2 = c + r * out.twist.v * dt;
    let r2 = r * UnitQuaternion::from_scaled_axis(out.twist.w * dt);
    assert!((c_goal - c2).norm() < (c_goal - c).norm());
    assert!(r2.angle_to(&r_goal) < r.angle_to(&r_goal));
}

/// `reach calibrate --live` against a cell started here as a user starts
/// theirs: reachd on the rig's nominal config and reach-sim as the robot
/// and head, both on their own; the procedure drives the running reachd.
#[test]
fn reach_calibrate_live_drives_a_running_reachd() {
    let seed = 2;
    let ns = reach_tests::unique_namespace("callive");
    let mut scenario = Scenario::load("random", Some(seed)).expect("random");
    scenario.duration_s = 3600.0;
    let config = reach_launcher::daemon_config::calibration_config(&scenario, &ns).unwrap();
    let config_path = temp_path("callive-reachd", "toml");
    std::fs::write(&config_path, reach_rt::config::to_toml(&config)).unwrap();
    let scenario_path = temp_path("callive-scenario", "toml");
    std::fs::write(&scenario_path, toml::to_string(&scenario).unwrap()).unwrap();
    let mut daemon = reach_tests::Child::start_ready(
        "reachd",
        &["--config", config_path.to_str().unwrap()],
        &[],
    );
    let mut sim = reach_tests::Child::start_ready(
        "reach-sim",
        &[
            "--scenario",
            scenario_path.to_str().unwrap(),
            "--namespace",
            &ns,
        ],
        &[],
    );
    let dir = temp_path("callive", "d");
    let out = Command::new(binary("reach"))
        .args(["calibrate", "--live", "--namespace", &ns, "--config"])
        .arg(&config_path)
        .arg("--out")
        .arg(&dir)
        .output()
        .expect("reach calibrate --live");
    let text = String::from_utf8_lossy(&out.stdout);
    println!("{text}");
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let cal =
        Calibration::from_toml(&std::fs::read_to_string(dir.join("calibration.toml")).unwrap())
            .unwrap();
    let he = scenario.true_hand_eye();
    let d = quat(cal.rig.hand_eye.rotation_wxyz).angle_to(&quat(he.rotation_wxyz));
    let dp =
        (Vector3::from(cal.rig.hand_eye.translation_m) - Vector3::from(he.translation_m)).norm();
    println!(
        "hand–eye off by {:.4}° and {:.4} mm",
        d.to_degrees(),
        dp * 1e3
    );
    assert!(d.to_degrees() < 0.1 && dp < 0.5e-3);
    let report = json(&dir.join("report.json"));
    assert_eq!(report["procedure"]["reachd"]["loop_heap_allocations"], 0);
    // The running cell is left running, disarmed.
    assert!(sim.terminate_cleanly());
    assert!(daemon.terminate_cleanly());
    let _ = std::fs::remove_dir_all(&dir);
}
