//! A recorder killed with SIGKILL and a new one that joins (issue 11): what
//! the first wrote reads back, and connecting the second causes the loop no
//! allocation and no deadline miss: no tick's own work (iceoryx2's
//! connection set-up on the loop thread included) reaches a period, counted
//! by the daemon as `overruns` over every tick. Deadline misses without an
//! overrun (the scheduler waking the unprioritised loop late while a process
//! starts on two cores) are printed. Alone in its test binary, so no other
//! test loads the machine while the loop's timing is measured.

use ipc_types::ServoStatus;
use reach_tests::{Child, next_status, start_workcell_daemon, status_probe, unique_namespace};

fn recorder(ns: &str, out: &std::path::Path) -> Child {
    Child::start_ready(
        "reach-rec",
        &["--out", out.to_str().unwrap(), "--namespace", ns],
        &[],
    )
}

/// Statuses until `n` more ticks have passed: the last one, and the longest
/// tick among those seen (CPU time, wall time).
fn ticks_with_work(
    probe: &reach_tests::StatusProbe,
    daemon: &mut Child,
    n: u64,
) -> (ServoStatus, (u64, u64)) {
    let first = next_status(probe, daemon);
    let mut last = first;
    let mut work = (first.work_cpu_ns, first.work_ns);
    while last.counters.ticks < first.counters.ticks + n {
        last = next_status(probe, daemon);
        work = (work.0.max(last.work_cpu_ns), work.1.max(last.work_ns));
    }
    (last, work)
}

fn ticks(probe: &reach_tests::StatusProbe, daemon: &mut Child, n: u64) -> ServoStatus {
    ticks_with_work(probe, daemon, n).0
}

#[test]
fn a_killed_recorder_reads_back_and_a_new_one_joins_without_a_loop_allocation() {
    let ns = unique_namespace("rejoin");
    let dir = std::env::temp_dir().join(format!("reach-rejoin-{ns}"));
    std::fs::create_dir_all(&dir).unwrap();
    let probe = status_probe(&ns);
    let mut daemon = start_workcell_daemon(&ns);
    let mut sim = reach_tests::start_workcell_sim(&ns, "30", &[]);
    let mut first = recorder(&ns, &dir.join("first.mcap"));
    ticks(&probe, &mut daemon, 1000);
    first.signal(libc::SIGKILL);
    let _ = first.0.wait();
    let bytes = std::fs::read(dir.join("first.mcap")).unwrap();
    let options = enumset::enum_set!(mcap::read::Options::IgnoreEndMagic);
    let readable = mcap::read::MessageStream::new_with_options(&bytes, options)
        .unwrap()
        .take_while(Result::is_ok)
        .count();
    assert!(readable > 0, "what the killed recorder wrote reads back");

    // What a recorder's connection asks of the loop, without a process
    // starting beside it (on two cores a starting process alone costs the
    // unprioritised loop a few ticks): new subscribers to every stream the
    // daemon publishes, created by this already running test process.
    let (before, quiet_work) = ticks_with_work(&probe, &mut daemon, 1000);
    assert!(
        before.work_ns > 0 && before.work_cpu_ns > 0,
        "the daemon measures its ticks' work"
    );
    let joined = reach_tests::Probe::new(&ns);
    let (after, connect_work) = ticks_with_work(&probe, &mut daemon, 1000);
    let connect_misses = after.counters.deadline_misses - before.counters.deadline_misses;
    let connect_overruns = after.counters.overruns - before.counters.overruns;
    let (_, seen, _) = joined.collect(std::time::Duration::from_secs(10), |_, s, _| !s.is_empty());
    assert!(!seen.is_empty(), "the new subscribers are connected");

    // And a real recorder joining.
    let before = ticks(&probe, &mut daemon, 500);
    let second = recorder(&ns, &dir.join("second.mcap"));
    let (after, join_work) = ticks_with_work(&probe, &mut daemon, 1000);
    let join_misses = after.counters.deadline_misses - before.counters.deadline_misses;
    let join_overruns = after.counters.overruns - before.counters.overruns;
    println!(
        "killed recorder: {readable} messages readable; 1000 quiet ticks: longest {} ns CPU \
         ({} ns wall); connecting new subscribers: \
         {connect_overruns} overruns, longest tick seen {} ns CPU ({} ns wall), \
         {connect_misses} deadline misses; a new reach-rec starting and joining: \
         {join_overruns} overruns, longest tick seen {} ns CPU ({} ns wall), {join_misses} \
         deadline misses; longest tick since start {} ns CPU; loop heap allocations {}",
        quiet_work.0,
        quiet_work.1,
        connect_work.0,
        connect_work.1,
        join_work.0,
        join_work.1,
        after.max_work_cpu_ns,
        after.counters.loop_heap_allocations
    );
    assert_eq!(
        after.counters.loop_heap_allocations, 0,
        "no loop allocation"
    );
    // The connection set-up runs on the loop thread at its next send; it must
    // fit in the tick with room to spare, so it cannot cause a miss.
    assert_eq!(
        (connect_overruns, join_overruns),
        (0, 0),
        "a tick's own work reached the period while peers connected"
    );
    drop(second);
    sim.signal(libc::SIGTERM);
    let _ = sim.wait_timeout(std::time::Duration::from_secs(10));
    assert!(daemon.terminate_cleanly(), "{}", daemon.stderr());
    let _ = std::fs::remove_dir_all(&dir);
}
