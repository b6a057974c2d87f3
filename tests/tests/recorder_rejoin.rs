//! A recorder killed with SIGKILL and a new one that joins (issue 11): what
//! the first wrote reads back, and connecting the second costs the loop no
//! allocation; the deadline misses a connection costs are measured and
//! printed. Alone in its test binary, so no other test loads the machine
//! while the loop's timing is measured.

use ipc_types::ServoStatus;
use reach_tests::{Child, next_status, start_workcell_daemon, status_probe, unique_namespace};

fn recorder(ns: &str, out: &std::path::Path) -> Child {
    Child::start_ready(
        "reach-rec",
        &["--out", out.to_str().unwrap(), "--namespace", ns],
        &[],
    )
}

/// Statuses until `n` more ticks have passed.
fn ticks(probe: &reach_tests::StatusProbe, daemon: &mut Child, n: u64) -> ServoStatus {
    let first = next_status(probe, daemon);
    let mut last = first;
    while last.counters.ticks < first.counters.ticks + n {
        last = next_status(probe, daemon);
    }
    last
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
    let before = ticks(&probe, &mut daemon, 500);
    let joined = reach_tests::Probe::new(&ns);
    let after = ticks(&probe, &mut daemon, 1000);
    let connect_misses = after.counters.deadline_misses - before.counters.deadline_misses;
    let (_, seen, _) = joined.collect(std::time::Duration::from_secs(10), |_, s, _| !s.is_empty());
    assert!(!seen.is_empty(), "the new subscribers are connected");

    // And a real recorder joining.
    let before = ticks(&probe, &mut daemon, 500);
    let second = recorder(&ns, &dir.join("second.mcap"));
    let after = ticks(&probe, &mut daemon, 1000);
    let join_misses = after.counters.deadline_misses - before.counters.deadline_misses;
    println!(
        "killed recorder: {readable} messages readable; connecting new subscribers: \
         {connect_misses} deadline misses; a new reach-rec starting and joining: {join_misses} \
         deadline misses; loop heap allocations {}",
        after.counters.loop_heap_allocations
    );
    assert_eq!(
        after.counters.loop_heap_allocations, 0,
        "no loop allocation"
    );
    // Not asserted: connecting a subscriber runs iceoryx2's connection set-up
    // (shared-memory open and map) on the loop thread at its next send and
    // costs this unprioritised 1 kHz loop a few ticks (measured 2–8 on the
    // 2-core CI machine). It is counted in `deadline_misses`, never hidden;
    // README, "Reliability".
    drop(second);
    sim.signal(libc::SIGTERM);
    let _ = sim.wait_timeout(std::time::Duration::from_secs(10));
    assert!(daemon.terminate_cleanly(), "{}", daemon.stderr());
    let _ = std::fs::remove_dir_all(&dir);
}
