//! reach-sim publishes to a subscriber in another process in order
//! (realtime), and `reach demo` runs the workcell end to end.

use iceoryx2::port::update_connections::UpdateConnections;
use ipc_types::{StripeSample, service as leaf};
use reach_rt::ipc::service;
use reach_tests::{binary, start_workcell_sim, temp_path, unique_namespace};
use std::time::{Duration, Instant};

#[test]
fn reach_sim_publishes_in_order_in_realtime() {
    realtime_samples(1.0);
}

#[test]
fn time_scale_runs_sim_time_faster_than_the_wall() {
    // README: `--realtime [--rate HZ] [--time-scale S]`.
    realtime_samples(2.0);
}

/// reach-sim in realtime at 200 Hz for 3 s of sim time with `--time-scale
/// scale`, its samples checked in their own headers.
fn realtime_samples(scale: f64) {
    let ns = unique_namespace(&format!("rate{}", scale as u32));
    let node = reach_rt::ipc::node("rate-probe").unwrap();
    let sub = service::<StripeSample>(&node, &ns, leaf::STRIPE)
        .unwrap()
        .subscriber_builder()
        .buffer_size(128)
        .create()
        .unwrap();
    let mut sim = start_workcell_sim(
        &ns,
        "3",
        &["--rate", "200", "--time-scale", &scale.to_string()],
    );
    // Until reach-sim exits; 60 s only ends a test that would otherwise hang.
    let mut headers = Vec::new();
    let hang_guard = Instant::now();
    loop {
        let _ = sub.update_connections();
        while let Ok(Some(s)) = sub.receive() {
            headers.push(s.header);
        }
        if sim.0.try_wait().unwrap().is_some() {
            break;
        }
        assert!(
            hang_guard.elapsed() < Duration::from_secs(60),
            "hang guard: reach-sim did not finish"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    while let Ok(Some(s)) = sub.receive() {
        headers.push(s.header);
    }
    assert!(headers.len() > 100, "received {} samples", headers.len());
    let span_s = (headers[headers.len() - 1].stamp_ns - headers[0].stamp_ns) as f64 * 1e-9;
    println!(
        "reach-sim realtime: {} samples at {:.1} Hz of wall time (configured 200 Hz; printed, not asserted)",
        headers.len(),
        (headers.len() - 1) as f64 / span_s
    );
    // No wall-clock rate is asserted (bench/ measures timing). In the
    // samples' own headers: every sample, in order, each newer than the
    // last, 5 ms × scale of sim time apart (200 Hz of wall time on the
    // 1 kHz robot's clock), and the last within a period of the 3 s asked.
    let step_ns = (5_000_000.0 * scale) as u64;
    // seq is the frame's robot tick + 1 (the robot's clock is 1 kHz of sim
    // time): consecutive samples are step_ns / 1 ms ticks apart, so a
    // missing or reordered one shows as another gap.
    let ticks_per_sample = step_ns / 1_000_000;
    assert!(
        headers
            .windows(2)
            .all(|w| w[1].seq == w[0].seq + ticks_per_sample),
        "samples missing or out of order: seq steps {:?}",
        headers
            .windows(2)
            .map(|w| w[1].seq as i64 - w[0].seq as i64)
            .take(8)
            .collect::<Vec<_>>()
    );
    assert!(
        headers.windows(2).all(|w| w[1].stamp_ns > w[0].stamp_ns),
        "stamps advance"
    );
    assert!(
        headers
            .windows(2)
            .all(|w| w[1].sim_time_ns - w[0].sim_time_ns == step_ns),
        "a 200 Hz sensor at time scale {scale} samples every {step_ns} ns of sim time"
    );
    let last_s = headers[headers.len() - 1].sim_time_ns as f64 * 1e-9;
    assert!(
        (3.0 - step_ns as f64 * 1e-9 - 1e-9..3.0).contains(&last_s),
        "the last sample at {last_s} s of a 3 s run"
    );
}

#[test]
fn demo_runs_the_workcell_and_writes_its_summary() {
    let out = std::env::temp_dir().join(format!("reach-demo-{}", std::process::id()));
    let (stdout, summary) = run_demo(&[], &out);
    assert!(stdout.contains("reach demo summary"));
    assert_eq!(summary["scenario"], "workcell");
    assert_eq!(summary["converged"], true, "{summary}");
    assert!(summary["convergence_time_s"].as_f64().unwrap() <= 10.0);
    assert!(summary["tracking_error_m"].as_f64().unwrap() < 1e-3);
    assert!((summary["final"]["tau"].as_f64().unwrap() - 1.0).abs() < 0.04 + 0.01);
    // The summary agrees with the ground truth recorded in run.mcap.
    let mcap = std::path::PathBuf::from(summary["mcap"].as_str().unwrap());
    let bytes = std::fs::read(&mcap).unwrap();
    let options = enumset::enum_set!(mcap::read::Options::IgnoreEndMagic);
    let (seqs, truth): (Vec<u32>, Vec<serde_json::Value>) =
        mcap::read::MessageStream::new_with_options(&bytes, options)
            .unwrap()
            .filter_map(Result::ok)
            .filter(|m| m.channel.topic == "/sim/truth")
            .map(|m| (m.sequence, serde_json::from_slice(&m.data).unwrap()))
            .unzip();
    let last = truth.last().expect("truth recorded");
    // Both copies are whole: the recorder was listening before the first
    // sample (the launcher starts it on READY=1) and lost none since.
    assert_eq!(summary["truth_gaps"], 0, "the launcher lost ground truth");
    assert_eq!(seqs[0], 1, "the recording misses the first samples");
    assert_eq!(
        seqs.last().copied().map(u64::from),
        Some(truth.len() as u64),
        "the recording lost ground truth"
    );
    // The final error is the settled one (5/λ_t after convergence), and it
    // is the recording's at that time.
    let final_at = summary["final"]["at_s"].as_f64().unwrap();
    let conv = summary["convergence_time_s"].as_f64().unwrap();
    let end = summary["sim_time_s"].as_f64().unwrap();
    // workcell: λ_t = 0.5/s, so 10 s of settling or the end of the run.
    assert!(
        final_at >= (conv + 10.0).min(end) - 0.01,
        "final at {final_at}, converged {conv}, end {end}"
    );
    let at_final = truth
        .iter()
        .find(|t| (t["t"].as_f64().unwrap() - final_at).abs() < 1e-7)
        .expect("the final sample is recorded");
    assert!(
        (at_final["tau"].as_f64().unwrap() - summary["final"]["tau"].as_f64().unwrap()).abs()
            < 1e-12,
        "final τ differs from the recording"
    );
    assert_eq!(summary["success"], true, "{summary}");
    assert!(summary["failure"].is_null());
    assert!((last["t"].as_f64().unwrap() - summary["sim_time_s"].as_f64().unwrap()).abs() < 1e-9);
    // Over the servo phase the summary reports, from the recorded positions.
    let servo_start = summary["servo_phase_start_s"].as_f64().unwrap();
    let servo_truth: Vec<ipc_types::SimTruth> = truth
        .iter()
        .filter(|t| t["t"].as_f64().unwrap() >= servo_start - 1e-12)
        .map(|t| {
            let mut x = ipc_types::SimTruth::default();
            for (dst, v) in x
                .camera_in_world
                .position_m
                .iter_mut()
                .zip(t["position"].as_array().unwrap())
            {
                *dst = v.as_f64().unwrap();
            }
            x
        })
        .collect();
    let mean_dev = reach_sim::metrics::path(&servo_truth).mean_deviation_m;
    let reported = summary["tracking_error_m"].as_f64().unwrap();
    assert!(
        (mean_dev - reported).abs() <= 1e-9 + 1e-6 * reported,
        "tracking error {reported} vs recording {mean_dev}"
    );
    // The comparison bench's in-process lockstep loop (reach-bench compare)
    // flies the very same trajectory as the processes did.
    let scenario = reach_sim::scenario::Scenario::load("workcell", None).unwrap();
    let cfg = reach_launcher::daemon_config::servo_config(
        &scenario,
        reach_core::control::ControllerKind::Quaternion,
        reach_core::servo::IntrinsicsMode::Known,
    )
    .unwrap();
    // The demo armed reachd through `{ns}/control` once it had samples; the
    // lockstep loop arms at the same sample.
    let armed_at = summary["armed_at_s"].as_f64().expect("armed");
    let limits = reach_launcher::lockstep::Limits {
        arm_at_ns: Some((armed_at * 1e9).round() as u64),
        ..reach_launcher::lockstep::Limits::for_scenario(&scenario)
    };
    let lockstep = reach_launcher::lockstep::run(&scenario, &cfg, &limits, false).unwrap();
    let e = lockstep.evaluation;
    assert_eq!(e.convergence_time_s, summary["convergence_time_s"].as_f64());
    assert_eq!(e.servo_start_s, summary["servo_phase_start_s"].as_f64());
    assert!((e.path.mean_deviation_m - reported).abs() <= 1e-12 + 1e-9 * reported);
    assert!(
        (e.final_error.position_m - summary["final"]["position_err_m"].as_f64().unwrap()).abs()
            < 1e-12
    );
    // The recording replays bit for bit, the operator's Arm included.
    let replay = std::process::Command::new(binary("reach"))
        .args(["replay", mcap.to_str().unwrap()])
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&replay.stdout);
    assert_eq!(replay.status.code(), Some(0), "{said}");
    assert!(said.contains(" 0 commands differ"), "{said}");
    // Plots for people without Foxglove.
    for png in ["tau.png", "theta.png", "rho.png", "speed.png", "path.png"] {
        let data = std::fs::read(out.join(png)).unwrap_or_else(|_| panic!("{png} missing"));
        assert_eq!(&data[..8], b"\x89PNG\r\n\x1a\n", "{png} is not a PNG");
        assert!(data.len() > 5_000, "{png} is nearly empty");
    }
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn demo_bad_arguments_exit_2_naming_them() {
    let run = |args: &[&str]| {
        std::process::Command::new(binary("reach"))
            .args(args)
            .output()
            .unwrap()
    };
    let out = run(&["demo", "--controller", "pid"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("pid"));
    let out = run(&["demo", "--scenario", "/nonexistent/scene.toml"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/scene.toml"));
}

#[test]
fn demo_baselines_run_to_the_end_and_report() {
    for controller in ["ibvs", "ibvs-kf"] {
        let out =
            std::env::temp_dir().join(format!("reach-demo-{}-{controller}", std::process::id()));
        let (_, summary) = run_demo(&["--controller", controller], &out);
        println!(
            "demo {controller}: converged {} at {}, final τ {}",
            summary["converged"], summary["convergence_time_s"], summary["final"]["tau"]
        );
        assert_eq!(summary["controller"], controller);
        assert!(summary["converged"].is_boolean());
        // The Kalman-filter baseline, with its fairly tuned defaults
        // (reach-bench compare --tune), reaches the workcell face.
        if controller == "ibvs-kf" {
            assert_eq!(summary["success"], true, "{summary}");
            assert!(summary["final"]["tau"].as_f64().unwrap() - 1.0 < 0.03);
        } else {
            assert_eq!(summary["success"], summary["failure"].is_null());
        }
        let _ = std::fs::remove_dir_all(&out);
    }
}

/// Runs `reach demo --scenario workcell ARGS --out OUT`; asserts success and
/// returns its stdout and summary.json.
fn run_demo(args: &[&str], out: &std::path::Path) -> (String, serde_json::Value) {
    let status = std::process::Command::new(binary("reach"))
        .args(["demo", "--scenario", "workcell"])
        .args(args)
        .args(["--out", out.to_str().unwrap()])
        .output()
        .expect("run reach demo");
    let stdout = String::from_utf8_lossy(&status.stdout).into_owned();
    assert!(
        status.status.success(),
        "{args:?}: {stdout}\n{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let summary =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    (stdout, summary)
}

#[test]
fn demo_reports_a_rig_that_cannot_identify_its_intrinsics_and_reachd_logs_the_bound() {
    // The workcell with every intrinsic 30 % off and a rig that may only
    // roll (no tilts): the focal scale stays unidentified (issue 15).
    let dir = std::env::temp_dir().join(format!("reach-demo-unid-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/scenarios/workcell.toml"),
    )
    .unwrap()
    .replace(
        "nominal_intrinsics = [600.0, 600.0, 320.0, 240.0]",
        "nominal_intrinsics = [780.0, 420.0, 416.0, 168.0]",
    )
    .replace(
        "[control]\n",
        "[control]\nexcitation_max_tilt_rad = 0.0\nacquire_max_s = 2.0\n",
    );
    let scenario = dir.join("roll-only.toml");
    std::fs::write(&scenario, text).unwrap();
    let out = dir.join("run");
    let run = std::process::Command::new(binary("reach"))
        .args(["demo", "--scenario", scenario.to_str().unwrap()])
        .args(["--intrinsics", "ekf", "--out", out.to_str().unwrap()])
        .output()
        .expect("run reach demo");
    let stderr = String::from_utf8_lossy(&run.stderr).into_owned();
    println!("{}\n{stderr}", String::from_utf8_lossy(&run.stdout));
    assert!(run.status.success(), "{stderr}");
    assert!(
        stderr.contains("not identifiable"),
        "the demo says so: {stderr}"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let k = &summary["intrinsics_final"];
    assert_eq!(k["identified"], serde_json::Value::Bool(false), "{k}");
    // The bound reached on α_u: wide, or none at all (null: the information
    // is singular, as a pure roll's is).
    assert!(
        k["bound_relative"][0].as_f64().is_none_or(|b| b > 1e-3),
        "the bound reached: {k}"
    );
    // Graded by the truth: the camera never approached the face.
    assert_ne!(summary["success"], serde_json::Value::Bool(true));
    let log = std::fs::read_to_string(out.join("reachd.log")).unwrap();
    let line = log
        .lines()
        .find(|l| l.contains("intrinsics not identifiable"))
        .unwrap_or_else(|| panic!("reachd logs it:\n{log}"));
    assert!(line.contains("Cramér–Rao bound reached"), "{line}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Issue 26's demo, as a user runs it: the bundled `moving` scenario (a part
/// on a conveyor at 0.1 m/s, sideways and towards the camera) through
/// reach-sim, reachd and reach-rec. Judged by the ground truth the launcher
/// received: the face reached and held, in the last 2 s within 1 mm of the
/// goal distance, 0.2° of the goal normal and 2 mm of the face's centre;
/// beside it the plain law (no feed-forward, no centring) on the same
/// scenario loses the stripe. The recorded truth carries the moving goal.
#[test]
fn demo_on_a_moving_part_holds_it_where_the_plain_law_loses_it() {
    let out = std::env::temp_dir().join(format!("reach-demo-moving-{}", std::process::id()));
    let status = std::process::Command::new(binary("reach"))
        .args([
            "demo",
            "--scenario",
            "moving",
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .expect("run reach demo");
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["success"], true, "{summary}");
    let tracked = &summary["moving"]["tracked"];
    let number = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
    assert!(number(&tracked["samples"]) > 1000.0, "{tracked}");
    assert!(number(&tracked["distance_max_m"]) < 1e-3, "{tracked}");
    assert!(
        number(&tracked["normal_max_rad"]) < 0.2f64.to_radians(),
        "{tracked}"
    );
    assert!(number(&tracked["centre_offset_max_m"]) < 2e-3, "{tracked}");
    assert_eq!(
        summary["moving"]["plain_law_run"]["failure"]["cause"], "stripe-lost",
        "{summary}"
    );
    assert!(out.join("tracking.png").exists());
    // The recording's truth: the goal moved with the part, 0.1 m/s for 17 s.
    let bytes = std::fs::read(out.join("run.mcap")).unwrap();
    let options = enumset::enum_set!(mcap::read::Options::IgnoreEndMagic);
    let last: serde_json::Value = mcap::read::MessageStream::new_with_options(&bytes, options)
        .unwrap()
        .filter_map(Result::ok)
        .filter(|m| m.channel.topic == "/sim/truth")
        .last()
        .map(|m| serde_json::from_slice(&m.data).unwrap())
        .expect("truth recorded");
    let goal: Vec<f64> = last["goal_position"]
        .as_array()
        .unwrap()
        .iter()
        .map(number)
        .collect();
    let moved = goal.iter().map(|g| g * g).sum::<f64>().sqrt();
    assert!((moved - 1.7).abs() < 0.05, "the goal moved {moved} m");
    // Foxglove's scene: the part's faces are drawn in the `object` frame,
    // which /tf moves with it.
    let object = mcap::read::MessageStream::new_with_options(&bytes, options)
        .unwrap()
        .filter_map(Result::ok)
        .filter(|m| m.channel.topic == "/tf")
        .filter_map(|m| {
            <foxglove::messages::FrameTransform as foxglove::Decode>::decode(&m.data[..]).ok()
        })
        .filter(|t| t.child_frame_id == "object")
        .last()
        .expect("the object's frame on /tf");
    let t = object.translation.expect("a translation");
    let shown = (t.x * t.x + t.y * t.y + t.z * t.z).sqrt();
    assert!(
        (shown - moved).abs() < 0.02,
        "/tf shows the part {shown} m away, the truth {moved} m"
    );
    let _ = std::fs::remove_dir_all(&out);
}

/// `reach-sim --scenario random-moving --seed N --print-config` prints a
/// case as a scenario file that loads back as the same case.
#[test]
fn a_printed_random_moving_case_is_a_scenario_file_of_the_same_case() {
    let out = std::process::Command::new(binary("reach-sim"))
        .args([
            "--scenario",
            "random-moving",
            "--seed",
            "7",
            "--print-config",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let path = temp_path("reach-moving", "toml");
    std::fs::write(&path, &out.stdout).unwrap();
    let loaded = reach_sim::scenario::Scenario::load(path.to_str().unwrap(), None).unwrap();
    assert_eq!(loaded, reach_sim::scenario::Scenario::random_moving(7));
    let motion = loaded.object.motion.expect("it moves");
    let speed = nalgebra::Vector3::from(motion.velocity_m_s).norm();
    assert!((0.02..=0.2).contains(&speed), "{speed}");
    assert!(motion.angular_velocity_rad_s[1].abs() <= 0.2);
    assert!(loaded.control.feedforward && loaded.control.centre_on_face);
    let _ = std::fs::remove_file(&path);
}
