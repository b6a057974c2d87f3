//! Process faults with the real binaries and real signals (issue 11):
//! SIGKILL of reach-sim halts the daemon within `stale_after` and a new
//! reach-sim on the namespace is picked up and reaches the face; SIGKILL of
//! reachd brings the robot to rest within its command timeout and a new
//! reachd cleans the dead node and reaches the face from where the robot
//! stands; an occluded stripe halts and servoing resumes by itself. Graded
//! by the emulator's truth; processes start on READY=1; timeouts are
//! watchdogs only.

use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use ipc_types::{RobotState, ServoState, SimTruth, service as leaf};
use reach_tests::rules::{check_stale_halt, robot_rest};
use reach_tests::{
    Child, Probe, converged_by_truth, scenario, start_workcell_daemon, unique_namespace,
};
use std::time::Duration;

const STALE_AFTER_NS: u64 = 50_000_000;
const PERIOD_NS: u64 = 1_000_000;

fn start_sim(ns: &str, extra: &[&str]) -> Child {
    let mut args = vec!["--scenario", "workcell", "--namespace", ns];
    args.extend_from_slice(extra);
    Child::start_ready("reach-sim", &args, &[])
}

fn robot_probe(ns: &str) -> (Node<ipc::Service>, Subscriber<ipc::Service, RobotState, ()>) {
    let node = reach_rt::ipc::node("robot-probe").unwrap();
    let sub = reach_rt::ipc::service::<RobotState>(&node, ns, leaf::ROBOT_STATE)
        .unwrap()
        .subscriber_builder()
        .buffer_size(128)
        .create()
        .unwrap();
    (node, sub)
}

fn truth_after(truth: &[SimTruth], first_seq_reset: bool) -> Vec<SimTruth> {
    // A new reach-sim starts its seq at 1 again: keep the last run only.
    let start = if first_seq_reset {
        truth
            .windows(2)
            .rposition(|w| w[1].header.seq < w[0].header.seq)
            .map_or(0, |i| i + 1)
    } else {
        0
    };
    truth[start..].to_vec()
}

#[test]
fn sigkill_of_reach_sim_halts_in_time_and_a_new_sim_is_picked_up() {
    let ns = unique_namespace("killsim");
    let probe = Probe::new(&ns);
    let mut daemon = start_workcell_daemon(&ns);
    let mut sim = start_sim(&ns, &["--realtime", "--duration", "30"]);
    // Servoing for a while (300 commands that move), then SIGKILL. The
    // timeouts only end a test that would otherwise hang.
    let (_, mut statuses, commands) = probe.collect(Duration::from_secs(60), |_, _, c| {
        c.iter().filter(|(_, c)| !c.is_halt()).count() >= 300
    });
    assert!(commands.iter().any(|(_, c)| !c.is_halt()), "never servoed");
    sim.signal(libc::SIGKILL);
    let _ = sim.0.wait();
    let killed_at = statuses.len();
    let stale_before = statuses.last().map_or(0, |s| s.counters.stale_ticks);
    let (_, after, _) = probe.collect(Duration::from_secs(30), |_, s, _| {
        s.iter().any(|s| s.counters.stale_ticks > stale_before)
    });
    statuses.extend(after);
    // Judged in reachd's own status stamps: the rule, stale_after + one period.
    let halt = check_stale_halt(&statuses, killed_at, STALE_AFTER_NS, PERIOD_NS)
        .unwrap_or_else(|e| panic!("SIGKILL reach-sim: {e}"));
    println!(
        "SIGKILL reach-sim: halt {:.1} ms after the last fresh tick (deadline {:.1} ms)",
        halt.age_ns as f64 * 1e-6,
        halt.deadline_age_ns as f64 * 1e-6
    );

    // A new sensor on the namespace: the daemon picks it up and the robot,
    // restarted at the scenario's start, reaches the face.
    let mut sim = start_sim(&ns, &["--realtime", "--duration", "11"]);
    let (truth, _, _) = probe.collect(Duration::from_secs(90), |_, _, _| {
        matches!(sim.0.try_wait(), Ok(Some(_)))
    });
    let truth = truth_after(&truth, true);
    let converged = converged_by_truth(&scenario("workcell"), &truth);
    println!(
        "new reach-sim: {} truth samples, converged by truth at {converged:?} s, final τ {:.4}",
        truth.len(),
        truth.last().map_or(f64::NAN, |t| t.tau)
    );
    assert!(converged.is_some(), "the run with the new sensor converges");
    assert!(daemon.terminate_cleanly(), "{}", daemon.stderr());
}

#[test]
fn sigkill_of_reachd_stops_the_robot_and_a_new_reachd_finishes_the_reach() {
    let ns = unique_namespace("killd");
    let s = scenario("workcell");
    let probe = Probe::new(&ns);
    let robot = robot_probe(&ns);
    let mut daemon = start_workcell_daemon(&ns);
    let mut sim = start_sim(&ns, &["--realtime", "--duration", "20"]);
    let _ = probe.collect(Duration::from_secs(60), |_, _, c| {
        c.iter().filter(|(_, c)| !c.is_halt()).count() >= 1000
    });
    daemon.signal(libc::SIGKILL);
    let _ = daemon.0.wait();
    // The robot's own report, in sim time: moving under the last command
    // it applied, then at rest once the command timeout passed and it
    // braked at its limits. 30 s only ends a test that would otherwise hang.
    let mut states = Vec::new();
    let hang_guard = std::time::Instant::now();
    let rest = loop {
        while let Ok(Some(r)) = robot.1.receive() {
            states.push(*r.payload());
        }
        if let Some(rest) = robot_rest(&states) {
            break rest;
        }
        assert!(
            hang_guard.elapsed() < Duration::from_secs(30),
            "hang guard: the robot never came to rest"
        );
        std::thread::sleep(Duration::from_millis(1));
    };
    let dt = 1.0 / s.control.rate_hz;
    let brake = (rest.peak.0 / s.robot.a_max_m_s2).max(rest.peak.1 / s.robot.alpha_max_rad_s2);
    let bound = s.robot.command_timeout_s + brake + (s.robot.delay_ticks as f64 + 2.0) * dt;
    println!(
        "SIGKILL reachd: robot at rest {:.1} ms of sim time after applying the last command \
         (timeout {:.0} ms, braking from {:.3} m/s, {:.3} rad/s: bound {:.1} ms)",
        (rest.rest_s - rest.applied_s) * 1e3,
        s.robot.command_timeout_s * 1e3,
        rest.peak.0,
        rest.peak.1,
        bound * 1e3
    );
    assert!(
        rest.peak.0 > 0.0,
        "the robot was not moving under the last command: nothing to judge"
    );
    assert!(
        rest.rest_s - rest.applied_s <= bound,
        "robot at rest only {:.1} ms of sim time after the last command (bound {:.1} ms)",
        (rest.rest_s - rest.applied_s) * 1e3,
        bound * 1e3
    );
    // It kept the last command until the timeout: no earlier stop.
    assert!(
        rest.rest_s - rest.applied_s
            >= s.robot.command_timeout_s - (s.robot.delay_ticks as f64 + 1.0) * dt,
        "the robot stopped before its command timeout"
    );

    // A new reachd: cleans the dead node, takes over, reaches the face from
    // where the robot stands.
    while probe.truth.receive().ok().flatten().is_some() {}
    let mut daemon = start_workcell_daemon(&ns);
    let (truth, status, _) = probe.collect(Duration::from_secs(90), |_, _, _| {
        matches!(sim.0.try_wait(), Ok(Some(_)))
    });
    assert!(
        status
            .iter()
            .any(|x| x.state == ServoState::Servoing as u32),
        "the new reachd servoes"
    );
    let converged = converged_by_truth(&s, &truth);
    println!(
        "new reachd: converged by truth at {converged:?} s, final τ {:.4}",
        truth.last().map_or(f64::NAN, |t| t.tau)
    );
    assert!(converged.is_some(), "the new reachd reaches the face");
    assert!(daemon.terminate_cleanly(), "{}", daemon.stderr());
}

#[test]
fn an_occluded_stripe_halts_and_servoing_resumes_and_converges() {
    // Lockstep: the halt and the resumption are judged per sample.
    let ns = unique_namespace("occlude");
    let probe = Probe::new(&ns);
    let mut daemon = start_workcell_daemon(&ns);
    let mut sim = start_sim(
        &ns,
        &[
            "--duration",
            "10",
            "--occlude-at",
            "1.0",
            "--occlude-for",
            "0.5",
        ],
    );
    let (truth, status, _) = probe.collect(Duration::from_secs(120), |_, _, _| {
        matches!(sim.0.try_wait(), Ok(Some(_)))
    });
    assert!(sim.0.wait().unwrap().success(), "{}", sim.stderr());
    let state_at = |t_s: f64| {
        status
            .iter()
            .find(|x| x.header.sim_time_ns as f64 * 1e-9 >= t_s)
            .map(|x| ServoState::from_u32(x.state))
    };
    assert_eq!(state_at(0.9), Some(ServoState::Servoing));
    assert_eq!(state_at(1.01), Some(ServoState::Halted), "occluded: halt");
    assert_eq!(state_at(1.49), Some(ServoState::Halted));
    assert_eq!(
        state_at(1.52),
        Some(ServoState::Servoing),
        "the stripe is back: servoing resumes by itself"
    );
    let last = status.last().unwrap();
    assert!(
        last.counters.rejected_profile >= 450,
        "each occluded sample counted"
    );
    let converged = converged_by_truth(&scenario("workcell"), &truth);
    println!(
        "occlusion 1.0–1.5 s: {} samples refused, converged by truth at {converged:?} s",
        last.counters.rejected_profile
    );
    assert!(converged.is_some(), "and the reach converges");
    assert!(daemon.terminate_cleanly(), "{}", daemon.stderr());
}
