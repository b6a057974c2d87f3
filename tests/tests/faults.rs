//! Faults, with the real binaries: one controller per namespace (a second
//! `reachd` refuses to start, exit code 4, and the first runs on
//! untouched); a frozen sensor that keeps republishing its last sample goes
//! stale by the sample's own seq and stamp and halts within `stale_after`.

use ipc_types::ServoState;
use reach_core::control::ControllerKind;
use reach_tests::rules::check_stale_halt;
use reach_tests::{
    Child, daemon_config_file, next_status, scenario, start_workcell_sim, status_probe,
    unique_namespace,
};
use std::time::{Duration, Instant};

/// reachd's default `stale_after_s` (50 ms) and the 1 kHz loop's period.
const STALE_AFTER_NS: u64 = 50_000_000;
const PERIOD_NS: u64 = 1_000_000;

#[test]
fn a_second_reachd_on_a_namespace_in_use_refuses_to_start() {
    let ns = unique_namespace("two");
    let probe = status_probe(&ns);
    let mut first = Child::start("reachd", &["--namespace", &ns], &[]);
    let before = next_status(&probe, &mut first);

    let mut second = Child::start("reachd", &["--namespace", &ns], &[]);
    let exit = second
        .wait_timeout(Duration::from_secs(30))
        .expect("the second reachd must exit by itself");
    let message = second.stderr();
    assert_eq!(exit.code(), Some(4), "exit code; stderr: {message}");
    assert!(
        message.contains(&format!("namespace `{ns}` already has a controller")),
        "the message names the namespace: {message}"
    );

    // The first daemon still runs and still publishes.
    while probe.1.receive().ok().flatten().is_some() {}
    let after = next_status(&probe, &mut first);
    assert!(after.header.seq > before.header.seq);
    assert!(first.terminate_cleanly(), "{}", first.stderr());
}

#[test]
fn a_frozen_sensor_is_stale_by_its_own_stamp_and_halts_within_stale_after() {
    let ns = unique_namespace("frozen");
    let cfg = daemon_config_file(
        &scenario("workcell"),
        ControllerKind::Quaternion,
        1000.0,
        &ns,
    );
    let probe = status_probe(&ns);
    let mut daemon = Child::start(
        "reachd",
        &["--config", cfg.to_str().unwrap(), "--namespace", &ns],
        &[],
    );
    next_status(&probe, &mut daemon);
    let mut sim = start_workcell_sim(&ns, "2.5", &["--rate", "1000", "--freeze-at", "1.5"]);
    // Every status until reach-sim finishes; 60 s only ends a test that
    // would otherwise hang, nothing is timed by it.
    let mut statuses = Vec::new();
    let hang_guard = Instant::now();
    loop {
        while let Ok(Some(s)) = probe.1.receive() {
            statuses.push(*s.payload());
        }
        if let Ok(Some(_)) = sim.0.try_wait() {
            break;
        }
        assert!(
            hang_guard.elapsed() < Duration::from_secs(60),
            "hang guard: reach-sim did not finish"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    while let Ok(Some(s)) = probe.1.receive() {
        statuses.push(*s.payload());
    }
    let servoed = statuses
        .iter()
        .position(|s| ServoState::from_u32(s.state) == ServoState::Servoing)
        .expect("the daemon never servoed before the freeze");
    // Judged in reachd's own status stamps: the first tick more than
    // stale_after past the last fresh sample halts, its deadline within
    // stale_after + one period.
    let halt = check_stale_halt(&statuses, servoed, STALE_AFTER_NS, PERIOD_NS)
        .unwrap_or_else(|e| panic!("frozen sensor: {e}"));
    let last = statuses.last().expect("statuses").counters;
    let used = statuses[halt.fresh].counters.samples_used;
    println!(
        "frozen sensor: halt {:.1} ms after the last fresh tick (deadline {:.1} ms); {} repeats counted",
        halt.age_ns as f64 * 1e-6,
        halt.deadline_age_ns as f64 * 1e-6,
        last.rejected_repeated
    );
    // The frozen sensor republishes until the end: every republished
    // sample is a repeat, none is used, and the loop stays halted.
    assert!(
        last.rejected_repeated >= 1,
        "republished samples are counted"
    );
    assert_eq!(
        last.samples_used, used,
        "a republished sample was used as fresh input"
    );
    assert!(
        statuses[halt.halt..]
            .iter()
            .all(|s| ServoState::from_u32(s.state) == ServoState::Halted),
        "the loop moved again on republished samples"
    );
    assert!(daemon.terminate_cleanly(), "{}", daemon.stderr());
}

#[test]
fn a_build_of_another_layout_cannot_connect_and_says_why() {
    // Another build's `{ns}/command`: same name, another payload type (as
    // another LAYOUT_VERSION's type name would be).
    let ns = unique_namespace("layout");
    let node = reach_rt::ipc::node("other-build").unwrap();
    let _foreign = reach_rt::ipc::service::<[u64; 4]>(&node, &ns, ipc_types::service::COMMAND)
        .unwrap()
        .publisher_builder()
        .create()
        .unwrap();
    let mut daemon = Child::start("reachd", &["--namespace", &ns], &[]);
    let exit = daemon
        .wait_timeout(Duration::from_secs(30))
        .expect("reachd must exit by itself");
    let message = daemon.stderr();
    assert_eq!(exit.code(), Some(3), "exit code; stderr: {message}");
    assert!(
        message.contains(&format!("{ns}/command")) && message.contains("another layout version"),
        "the message names the service and the cause: {message}"
    );
}
