//! `reach-sim --robot external`: the head without the robot, for a cell
//! whose arm is on ROS 2 (issue 25). The robot here is not reach-sim's:
//! this test's own thread plays an arm on TF as reach-ros reports one: it
//! integrates reachd's commands with a robot model of its own and
//! publishes its camera pose on `{ns}/robot_state` at 250 Hz on the wall
//! clock, never in step with anything. reach-sim renders the stripe at
//! each pose that arrives; reachd (`[pairing] mode = "interpolate"`)
//! servoes on it. Graded by reach-sim's truth, taken at the arm's poses.

use iceoryx2::port::update_connections::UpdateConnections;
use ipc_types::{RobotState, TwistCommand, service as leaf};
use reach_core::control::ControllerKind;
use reach_rt::ipc::{monotonic_ns, node, service};
use reach_rt::pairing::PairingMode;
use reach_sim::Simulator;
use reach_tests::{Child, Probe, converged_by_truth, scenario, servo_config, unique_namespace};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// The arm: the workcell's robot model driven by reachd's commands, its
/// pose published every `publish_every` ms.
fn arm(ns: String, stop: Arc<AtomicBool>, publish_every: u64) -> std::thread::JoinHandle<u64> {
    std::thread::spawn(move || {
        let node = node("test-arm").unwrap();
        let states = service::<RobotState>(&node, &ns, leaf::ROBOT_STATE)
            .unwrap()
            .publisher_builder()
            .create()
            .unwrap();
        let commands = service::<TwistCommand>(&node, &ns, leaf::COMMAND)
            .unwrap()
            .subscriber_builder()
            .buffer_size(64)
            .create()
            .unwrap();
        let mut arm = Simulator::new(scenario("workcell")).unwrap();
        let (period, mut next, mut published) = (Duration::from_millis(1), Instant::now(), 0);
        let mut k = 0u64;
        while !stop.load(Ordering::Acquire) {
            let _ = commands.update_connections();
            let mut newest = None;
            while let Ok(Some(c)) = commands.receive() {
                newest = Some(*c.payload());
            }
            if let Some(c) = newest {
                let t = c.twist_in_camera;
                arm.command(t.linear_m_s, t.angular_rad_s, c.is_halt(), c.header.seq);
            }
            arm.advance();
            k += 1;
            if k.is_multiple_of(publish_every) {
                let mut state = states.loan().unwrap();
                arm.robot_state(monotonic_ns(), state.payload_mut());
                state.send().unwrap();
                published += 1;
            }
            next += period;
            let now = Instant::now();
            if next > now {
                std::thread::sleep(next - now);
            } else {
                next = now;
            }
        }
        published
    })
}

#[test]
fn the_loop_closes_through_a_robot_that_is_not_reach_sims() {
    let ns = unique_namespace("external");
    let s = scenario("workcell");
    let mut cfg = reach_rt::config::DaemonConfig::defaults();
    cfg.servo = servo_config(&s, ControllerKind::Quaternion);
    cfg.pairing.mode = PairingMode::Interpolate;
    let path = reach_tests::temp_path("external-reachd", "toml");
    std::fs::write(&path, reach_rt::config::to_toml(&cfg)).unwrap();
    let probe = Probe::new(&ns);
    let mut daemon = Child::start_ready(
        "reachd",
        &["--config", path.to_str().unwrap(), "--namespace", &ns],
        &[],
    );
    let mut sim = Child::start_ready(
        "reach-sim",
        &[
            "--robot",
            "external",
            "--scenario",
            "workcell",
            "--namespace",
            &ns,
        ],
        &[],
    );
    let stop = Arc::new(AtomicBool::new(false));
    let robot = arm(ns.clone(), Arc::clone(&stop), 4);
    // Until converged by truth and held 5 s of the arm's time (60 s at
    // most): the features converge before the distance ratio τ does (at
    // λ_t = 0.5/s a τ 5 % off at convergence is 1.8 % off 2 s later, and
    // one run under load ended at 2.0 %), so τ is judged 5 s on.
    let (truth, statuses, _) = probe.collect(Duration::from_secs(60), |t, _, _| {
        converged_by_truth(&s, t).is_some_and(|at| {
            t.last()
                .is_some_and(|l| l.header.sim_time_ns as f64 * 1e-9 > at + 5.0)
        })
    });
    stop.store(true, Ordering::Release);
    let published = robot.join().unwrap();
    assert!(sim.terminate_cleanly(), "reach-sim: {}", sim.stderr());
    assert!(daemon.terminate_cleanly(), "reachd: {}", daemon.stderr());
    let _ = std::fs::remove_file(&path);
    let converged = converged_by_truth(&s, &truth);
    let last = statuses.last().expect("statuses").counters;
    eprintln!(
        "{published} arm states, {} truths; converged at {converged:?} s of the arm's time; samples used {}, unpaired {}, rejected {}",
        truth.len(),
        last.samples_used,
        last.unpaired_samples,
        last.rejected_samples()
    );
    assert!(converged.is_some(), "not converged by truth");
    // Each sample carries the stamp of the pose it was rendered at: every
    // one pairs exactly.
    assert_eq!(last.unpaired_samples, 0, "{last:?}");
    assert!(last.samples_used > 1000, "{last:?}");
    let end = truth.last().unwrap();
    assert!((end.tau - 1.0).abs() < 0.02, "τ at the end {}", end.tau);
}

#[test]
fn the_external_robot_takes_no_camera_frames_or_faults() {
    for extra in [&["--camera", "shm"][..], &["--stall-at", "1"][..]] {
        let mut args = vec!["--robot", "external", "--scenario", "workcell"];
        args.extend_from_slice(extra);
        let out = std::process::Command::new(reach_tests::binary("reach-sim"))
            .args(&args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{extra:?}: {err}");
        assert!(err.contains("--robot external"), "{err}");
    }
}
