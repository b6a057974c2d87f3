//! reachd and reach-sim as real processes on real iceoryx2 shared memory
//! (issue 4). The test process subscribes like any other node.

use ipc_types::{ServoState, ServoStatus, SimTruth};
use reach_core::control::ControllerKind;
use reach_tests::rules::check_stale_halt;
use reach_tests::{
    Child, Probe, converged_by_truth, daemon_config_file, scenario, start_workcell_sim,
    unique_namespace,
};
use std::time::Duration;

/// reachd's default `stale_after_s` (50 ms) and the 1 kHz loop's period.
const STALE_AFTER_NS: u64 = 50_000_000;
const PERIOD_NS: u64 = 1_000_000;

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
    let (truth, mut status, _) = probe.collect(Duration::from_secs(300), |t, _, _| {
        t.len() >= expected || matches!(sim.0.try_wait(), Ok(Some(_)))
    });
    let exit = sim.wait_timeout(Duration::from_secs(30));
    // reachd keeps ticking (and halting on staleness) after reach-sim is
    // gone: the statuses of its next 100 ticks carry the final counters,
    // whatever the probe had not yet received when reach-sim exited (seen
    // under load: the last two steps' statuses). 30 s only ends a test
    // that would otherwise hang.
    let ticks_at_exit = status.last().map_or(0, |s| s.counters.ticks);
    let (_, after, _) = probe.collect(Duration::from_secs(30), |_, s, _| {
        s.last()
            .is_some_and(|s| s.counters.ticks >= ticks_at_exit + 100)
    });
    status.extend(after);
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
fn injected_faults_are_rejected_and_counted_each_under_its_cause() {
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
            "--empty-at",
            "1.3",
            "--time-jump-at",
            "1.6",
            "--fault-samples",
            "5",
        ],
    );
    let last = status.last().expect("status").counters;
    println!("counters after faults: {last:?}");
    // Each injected fault under its own counter (README: reach-sim's fault
    // injection), five samples each; the time jump is one sample stamped
    // 1 s back.
    assert_eq!(last.rejected_non_finite, 5);
    assert_eq!(last.rejected_capacity, 5);
    assert_eq!(last.rejected_profile, 5, "empty samples");
    assert_eq!(
        last.rejected_backwards, 1,
        "the sample stamped back in time"
    );
    assert_eq!(
        last.rejected_samples(),
        16,
        "nothing else was refused: {last:?}"
    );
    // Every other sample was used (the last status is from after reach-sim
    // exited: see lockstep).
    assert_eq!(
        last.samples_used + 16,
        2000,
        "every other sample was used: {} + 16 of 2000",
        last.samples_used
    );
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
    let mut sim = start_workcell_sim(&ns, "2.5", &["--stall-at", "1.0", "--stall-for", "0.5"]);
    // 30 s only ends a test that would otherwise hang; nothing is timed by it.
    let (_, status, _) = probe.collect(Duration::from_secs(30), |_, _, _| sim_done(&mut sim));
    // Judged in reachd's own status stamps (wake-up and lateness of each
    // tick), after servoing started: the rule, stale_after + one period.
    let servo_idx = status
        .iter()
        .position(|s| ServoState::from_u32(s.state) == ServoState::Servoing)
        .expect("servoing started");
    let halt = check_stale_halt(&status, servo_idx, STALE_AFTER_NS, PERIOD_NS)
        .unwrap_or_else(|e| panic!("stall: {e}"));
    let fresh = status[halt.fresh];
    // Servoing resumes on the very tick that takes the first sample after
    // the stall, and every tick until then halts with zero twist.
    let resume = (halt.halt + 1..status.len())
        .find(|&i| status[i].header.sim_time_ns != fresh.header.sim_time_ns)
        .expect("a sample after the stall");
    let resumed = status[resume];
    println!(
        "stall: halted {:.1} ms after the fresh tick (deadline {:.1} ms), resumed after {:.3} s of sim time",
        halt.age_ns as f64 * 1e-6,
        halt.deadline_age_ns as f64 * 1e-6,
        (resumed.header.sim_time_ns - fresh.header.sim_time_ns) as f64 * 1e-9
    );
    assert!(
        status[halt.halt..resume].iter().all(|s| {
            ServoState::from_u32(s.state) == ServoState::Halted
                && s.twist_in_camera.linear_m_s == [0.0; 3]
                && s.twist_in_camera.angular_rad_s == [0.0; 3]
        }),
        "a tick without fresh input moved the robot"
    );
    // The halt is the stall's: the next sample is 0.5 s of sim time on
    // (reach-sim's robot keeps its clock while the sensor is silent).
    assert!(
        resumed.header.sim_time_ns - fresh.header.sim_time_ns >= 500_000_000 - PERIOD_NS,
        "the halt found is not the stall's: {fresh:?} -> {resumed:?}"
    );
    assert_eq!(
        ServoState::from_u32(resumed.state),
        ServoState::Servoing,
        "servoing resumes with the first sample after the stall"
    );
    assert!(resumed.twist_in_camera.linear_m_s != [0.0; 3]);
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
