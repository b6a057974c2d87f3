//! The real `reachd` binary, servoing the real `reach-sim` in realtime for
//! more than two seconds, reports in its own status that its loop thread
//! never reached the system heap, and that the allocator did see that
//! thread's allocations (iceoryx2's loan of the command each tick, served by the pool).
//! Started on readiness (the first status), never on a sleep.

use ipc_types::ServoState;
use reach_core::control::ControllerKind;
use reach_tests::{
    Child, daemon_config_file, next_status, scenario, start_workcell_sim, status_probe,
    unique_namespace,
};
use std::time::{Duration, Instant};

fn servo_in_realtime(trigger: &str) {
    let ns = unique_namespace(&format!("ship{trigger}"));
    let s = scenario("workcell");
    let cfg = daemon_config_file(&s, ControllerKind::Quaternion, 1000.0, &ns);
    let probe = status_probe(&ns);
    let mut daemon = Child::start(
        "reachd",
        &[
            "--config",
            cfg.to_str().unwrap(),
            "--namespace",
            &ns,
            "--trigger",
            trigger,
        ],
        &[],
    );
    // Readiness: the first status.
    let first = next_status(&probe, &mut daemon);
    assert_eq!(first.counters.loop_heap_allocations, 0);
    let mut sim = start_workcell_sim(&ns, "4.5", &["--rate", "1000"]);
    let mut servoing = 0u64;
    let mut last = first;
    let watchdog = Instant::now();
    loop {
        let mut any = false;
        while let Ok(Some(x)) = probe.1.receive() {
            let x = *x.payload();
            if matches!(
                ServoState::from_u32(x.state),
                ServoState::Servoing | ServoState::Converged
            ) {
                servoing += 1;
            }
            last = x;
            any = true;
        }
        if let Ok(Some(_)) = sim.0.try_wait() {
            break;
        }
        assert!(
            watchdog.elapsed() < Duration::from_secs(120),
            "reach-sim did not finish"
        );
        if !any {
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    let c = last.counters;
    println!(
        "trigger {trigger}: {} ticks, {servoing} servoing statuses, {} used samples, loop heap {}, pool {}",
        c.ticks, c.samples_used, c.loop_heap_allocations, c.loop_pool_allocations
    );
    assert!(
        c.samples_used >= 2_000 && servoing >= 1_000,
        "too little servoing to judge: {} samples used, {servoing} servoing statuses",
        c.samples_used
    );
    assert_eq!(
        c.loop_heap_allocations, 0,
        "reachd's loop thread reached the heap {} times in {} ticks",
        c.loop_heap_allocations, c.ticks
    );
    assert!(
        c.loop_pool_allocations >= c.ticks,
        "{} pool allocations in {} ticks: the counter does not see the loop thread",
        c.loop_pool_allocations,
        c.ticks
    );
    assert!(daemon.terminate_cleanly(), "{}", daemon.stderr());
}

#[test]
fn timer_triggered_reachd_never_reaches_the_heap() {
    servo_in_realtime("timer");
}

#[test]
fn sample_triggered_reachd_never_reaches_the_heap() {
    servo_in_realtime("sample");
}
