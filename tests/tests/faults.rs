//! Faults, with the real binaries: one controller per namespace (a second
//! `reachd` refuses to start, exit code 4, and the first runs on
//! untouched); a frozen sensor that keeps republishing its last sample goes
//! stale by the sample's own seq and stamp and halts within `stale_after`.

use ipc_types::ServoState;
use reach_core::control::ControllerKind;
use reach_tests::{
    Child, daemon_config_file, next_status, scenario, status_probe, unique_namespace,
};
use std::time::{Duration, Instant};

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
    let mut sim = Child::start(
        "reach-sim",
        &[
            "--scenario",
            "workcell",
            "--namespace",
            &ns,
            "--realtime",
            "--rate",
            "1000",
            "--freeze-at",
            "1.5",
            "--duration",
            "2.5",
        ],
        &[],
    );
    // The last status in which a fresh sample was used, and the first Halted one after it.
    let (mut last_fresh, mut used, mut halted_at, mut repeated) = (None, 0u64, None, 0u64);
    let mut servoed = false;
    let watchdog = Instant::now();
    loop {
        while let Ok(Some(s)) = probe.1.receive() {
            let s = *s.payload();
            let state = ServoState::from_u32(s.state);
            servoed |= matches!(state, ServoState::Servoing | ServoState::Acquiring);
            if s.counters.samples_used > used {
                used = s.counters.samples_used;
                last_fresh = Some(s.header.stamp_ns);
                halted_at = None;
            } else if servoed && state == ServoState::Halted && halted_at.is_none() {
                halted_at = Some(s.header.stamp_ns);
            }
            repeated = s.counters.rejected_repeated;
        }
        if let Ok(Some(_)) = sim.0.try_wait() {
            break;
        }
        assert!(
            watchdog.elapsed() < Duration::from_secs(60),
            "reach-sim did not finish"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    assert!(servoed, "the daemon never servoed before the freeze");
    assert!(
        repeated > 100,
        "republished samples are counted: {repeated}"
    );
    let (fresh, halt) = (
        last_fresh.unwrap(),
        halted_at.expect("a frozen sensor must halt"),
    );
    let after_ms = (halt - fresh) as f64 * 1e-6;
    println!(
        "frozen sensor: halt {after_ms:.1} ms after the last fresh sample; {repeated} repeats counted"
    );
    // stale_after is 50 ms; a few ticks of slack, generous for a loaded machine.
    assert!(
        after_ms <= 50.0 + 25.0,
        "halted {after_ms:.1} ms after the last fresh sample"
    );
    assert!(
        after_ms >= 45.0,
        "halted before stale_after: {after_ms:.1} ms"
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
