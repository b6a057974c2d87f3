//! reachd and reach-sim as real processes on real iceoryx2 shared memory
//! (issue 4). The test process subscribes like any other node.

use ipc_types::{ServoState, ServoStatus, SimTruth};
use reach_core::control::ControllerKind;
use reach_tests::{
    Child, Probe, converged_by_truth, daemon_config_file, scenario, unique_namespace,
};
use std::time::Duration;

fn deviation(truth: &[SimTruth]) -> f64 {
    reach_sim::metrics::path(truth).max_deviation_m
}

fn lockstep(
    name: &str,
    controller: ControllerKind,
    rate_hz: f64,
    duration_s: f64,
    extra: &[&str],
) -> (Vec<SimTruth>, Vec<ServoStatus>, Child) {
    let ns = unique_namespace(name);
    let s = scenario(name);
    let cfg = daemon_config_file(&s, controller, rate_hz, &ns);
    let probe = Probe::new(&ns);
    // The sensor starts once the daemon's ports exist (READY=1): a lockstep
    // sample published before would have no subscriber and no answer.
    let daemon = Child::start_ready(
        "reachd",
        &["--config", cfg.to_str().unwrap(), "--namespace", &ns],
        &[],
    );
    let duration = format!("{duration_s}");
    let mut args = vec![
        "--scenario",
        name,
        "--namespace",
        &ns,
        "--duration",
        &duration,
    ];
    args.extend_from_slice(extra);
    let mut sim = Child::start("reach-sim", &args, &[]);
    let expected = (duration_s * 1000.0).round() as usize;
    // Until every frame is seen, or reach-sim has finished (a probe on a
    // loaded machine may miss a few; the grading uses what it saw).
    let (truth, status, _) = probe.collect(Duration::from_secs(300), |t, _, _| {
        t.len() >= expected || matches!(sim.0.try_wait(), Ok(Some(_)))
    });
    let exit = sim.wait_timeout(Duration::from_secs(30));
    assert!(
        exit.is_some_and(|e| e.success()),
        "reach-sim failed: {}",
        sim.stderr()
    );
    (truth, status, daemon)
}

#[test]
fn workcell_converges_straight_in_lockstep_and_all_controllers_run() {
    let (truth, _, mut daemon) =
        lockstep("workcell", ControllerKind::Quaternion, 4000.0, 10.0, &[]);
    assert_eq!(truth.len(), 10_000, "every frame's truth arrived");
    let converged = converged_by_truth(&scenario("workcell"), &truth);
    let dev = deviation(&truth);
    println!(
        "workcell/quaternion via processes: converged at {converged:?} s, max deviation {:.4} mm, final τ {:.4}",
        dev * 1e3,
        truth.last().unwrap().tau
    );
    assert!(
        converged.is_some_and(|t| t <= 10.0),
        "not converged within 10 s of sim time"
    );
    assert!(
        dev <= 1e-3,
        "camera centre left the straight line by {:.3} mm",
        dev * 1e3
    );
    assert!(daemon.terminate_cleanly());

    for controller in [ControllerKind::Ibvs, ControllerKind::IbvsKf] {
        let (truth, status, mut daemon) = lockstep("workcell", controller, 4000.0, 2.0, &[]);
        let last = status.last().expect("status");
        println!(
            "workcell/{} via processes (2 s): final τ {:.4}, state {}, samples used {}",
            controller.name(),
            truth.last().unwrap().tau,
            ServoState::from_u32(last.state).name(),
            last.counters.samples_used
        );
        // Every sample was handled, used or refused; whatever the law achieved.
        let handled = last.counters.samples_used + last.counters.rejected_samples();
        assert!(
            handled >= 1990,
            "{} handled only {handled} samples",
            controller.name()
        );
        assert!(daemon.terminate_cleanly());
    }
}

#[test]
fn paper_converges_in_lockstep() {
    let (truth, _, mut daemon) = lockstep("paper", ControllerKind::Quaternion, 10_000.0, 75.0, &[]);
    let converged = converged_by_truth(&scenario("paper"), &truth);
    println!(
        "paper/quaternion via processes: converged at {converged:?} s, final τ {:.4}",
        truth.last().unwrap().tau
    );
    assert!(converged.is_some(), "paper did not converge in 75 s");
    assert!(daemon.terminate_cleanly());
}

#[test]
fn nan_and_over_capacity_samples_are_rejected_and_counted() {
    let (_, status, mut daemon) = lockstep(
        "workcell",
        ControllerKind::Quaternion,
        4000.0,
        2.0,
        &[
            "--nan-at",
            "0.5",
            "--overcapacity-at",
            "1.0",
            "--fault-samples",
            "5",
        ],
    );
    let last = status.last().expect("status").counters;
    println!("counters after faults: {last:?}");
    assert_eq!(last.rejected_non_finite, 5);
    assert_eq!(last.rejected_capacity, 5);
    // The daemon kept running: it still publishes and exits cleanly.
    assert!(daemon.0.try_wait().unwrap().is_none(), "daemon died");
    assert!(daemon.terminate_cleanly());
}

#[test]
fn a_stalled_sensor_halts_within_stale_after_and_servoing_resumes() {
    let ns = unique_namespace("stall");
    let s = scenario("workcell");
    let cfg = daemon_config_file(&s, ControllerKind::Quaternion, 1000.0, &ns);
    let probe = Probe::new(&ns);
    let mut daemon = Child::start_ready(
        "reachd",
        &["--config", cfg.to_str().unwrap(), "--namespace", &ns],
        &[],
    );
    let mut sim = Child::start(
        "reach-sim",
        &[
            "--scenario",
            "workcell",
            "--namespace",
            &ns,
            "--realtime",
            "--duration",
            "2.5",
            "--stall-at",
            "1.0",
            "--stall-for",
            "0.5",
        ],
        &[],
    );
    let (_, status, commands) =
        probe.collect(Duration::from_secs(30), |_, _, _| sim_done(&mut sim));
    assert!(!commands.is_empty());
    // Find the stall: the first halt after servoing started, and the resumption.
    let servo_idx = commands
        .iter()
        .position(|(_, c)| !c.is_halt())
        .expect("servoing started");
    let halt_idx = servo_idx
        + commands[servo_idx..]
            .iter()
            .position(|(_, c)| c.is_halt())
            .expect("a halt during the stall");
    let resume_idx = halt_idx
        + commands[halt_idx..]
            .iter()
            .position(|(_, c)| !c.is_halt())
            .expect("servoing resumed");
    let halted = commands[resume_idx].0 - commands[halt_idx].0;
    // The halt answered the last sample before the stall; its age when halting:
    let last_sample_stamp = commands[halt_idx - 1].1.source_stamp_ns;
    let halt_stamp = commands[halt_idx].1.header.stamp_ns;
    let reaction_ms = (halt_stamp - last_sample_stamp) as f64 / 1e6;
    println!(
        "stall: halted {:.0} ms after the last sample, for {:.0} ms, then resumed",
        reaction_ms,
        halted.as_secs_f64() * 1e3
    );
    assert!(
        reaction_ms <= 50.0 + 15.0,
        "halted {reaction_ms} ms after the last sample; stale_after is 50 ms"
    );
    assert!(
        halted >= Duration::from_millis(300),
        "the halt lasted only {halted:?}"
    );
    assert!(status.iter().any(|s| s.counters.stale_ticks > 0));
    assert!(
        commands[halt_idx..resume_idx]
            .iter()
            .all(|(_, c)| c.twist_in_camera.linear_m_s == [0.0; 3])
    );
    assert!(daemon.terminate_cleanly());
}

fn sim_done(sim: &mut Child) -> bool {
    matches!(sim.0.try_wait(), Ok(Some(_)))
}

#[test]
fn a_bad_config_exits_2_naming_the_key() {
    let path = std::env::temp_dir().join(format!("reachd-bad-{}.toml", std::process::id()));
    let mut cfg = reach_rt::config::DaemonConfig::defaults();
    cfg.servo.gains.translation_per_s = 5000.0;
    std::fs::write(&path, reach_rt::config::to_toml(&cfg)).unwrap();
    let mut daemon = Child::start("reachd", &["--config", path.to_str().unwrap()], &[]);
    let status = daemon.wait_timeout(Duration::from_secs(10)).expect("exits");
    let err = daemon.stderr();
    assert_eq!(status.code(), Some(2), "{err}");
    assert!(
        err.contains("servo.gains.translation_per_s") && err.contains("(0, 1000]"),
        "{err}"
    );
}
