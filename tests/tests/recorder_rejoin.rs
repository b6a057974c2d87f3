//! A recorder killed with SIGKILL and a new one that joins (issue 11): what
//! the first wrote reads back, and connecting the second costs the loop no
//! allocation, and no connection work it cannot fit in a tick. Status
//! observers and control clients cost the loop thread no connection work at
//! all (reachd's relay thread serves them); a command subscriber does, the
//! daemon counts those ticks (`connection_ticks`) with their CPU time, which
//! must stay under the period. Deadline misses (the scheduler waking the
//! unprioritised loop late while a process starts on two cores) are printed.
//! Alone in its test binary, so no other test loads the machine while the
//! loop's timing is measured.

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
    let mut work = (first.timing.work_cpu_ns, first.timing.work_ns);
    while last.counters.ticks < first.counters.ticks + n {
        last = next_status(probe, daemon);
        work = (
            work.0.max(last.timing.work_cpu_ns),
            work.1.max(last.timing.work_ns),
        );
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

    // What joining asks of the loop. The loop thread allocates one small
    // block a tick (the command's loan); a tick that allocates more did
    // iceoryx2 connection work on the loop's own ports, and the daemon counts
    // it (`connection_ticks`) with its CPU time.
    let (base, quiet_work) = ticks_with_work(&probe, &mut daemon, 1000);
    assert!(
        base.timing.work_ns > 0 && base.timing.work_cpu_ns > 0,
        "the daemon measures its ticks' work"
    );

    // Observers of the status and operators are the relay thread's: a new
    // status subscriber and a control client with a request cost the loop
    // no connection work at all.
    let node = reach_rt::ipc::node("rejoin-observer").unwrap();
    let observer = reach_rt::ipc::service::<ServoStatus>(&node, &ns, ipc_types::service::STATUS)
        .unwrap()
        .subscriber_builder()
        .buffer_size(16)
        .create()
        .unwrap();
    let operator = reach_launcher::control::ControlClient::connect(&ns).unwrap();
    let answer = operator
        .request(
            &reach_launcher::control::ControlClient::simple(ipc_types::ControlKind::GetStatus),
            std::time::Duration::from_secs(5),
        )
        .expect("the daemon answers");
    assert_eq!(answer.accepted, 1);
    let observed = ticks(&probe, &mut daemon, 1000);
    assert!(
        observer.receive().unwrap().is_some(),
        "the observer is connected"
    );
    assert_eq!(
        observed.counters.connection_ticks, base.counters.connection_ticks,
        "a status subscriber or a control client made the loop thread set up a connection"
    );

    // Subscribers of the command (every stream, from this already running
    // process, without a process starting beside it): connection work on
    // the loop thread, counted, and small against the period.
    let joined = reach_tests::Probe::new(&ns);
    let (after, connect_work) = ticks_with_work(&probe, &mut daemon, 1000);
    let (_, seen, _) = joined.collect(std::time::Duration::from_secs(10), |_, s, _| !s.is_empty());
    assert!(!seen.is_empty(), "the new subscribers are connected");
    let connect_ticks = after.counters.connection_ticks - observed.counters.connection_ticks;
    let connect_misses = after.counters.deadline_misses - observed.counters.deadline_misses;

    // And a real recorder joining.
    let before = ticks(&probe, &mut daemon, 500);
    let second = recorder(&ns, &dir.join("second.mcap"));
    let (after, join_work) = ticks_with_work(&probe, &mut daemon, 1000);
    let join_ticks = after.counters.connection_ticks - before.counters.connection_ticks;
    let join_misses = after.counters.deadline_misses - before.counters.deadline_misses;
    let period_ns = 1_000_000;
    println!(
        "killed recorder: {readable} messages readable; 1000 quiet ticks: longest {} ns CPU \
         ({} ns wall); a status subscriber and a control client: 0 loop connection ticks; \
         command subscribers from a running process: {connect_ticks} loop connection ticks, \
         longest tick seen {} ns CPU, {connect_misses} deadline misses; a new reach-rec \
         starting and joining: {join_ticks} loop connection ticks, longest tick seen {} ns CPU \
         ({} ns wall), {join_misses} deadline misses; longest connection tick since start {} ns \
         CPU; overruns since start {}; loop heap allocations {}",
        quiet_work.0,
        quiet_work.1,
        connect_work.0,
        join_work.0,
        join_work.1,
        after.timing.max_connection_work_cpu_ns,
        after.counters.overruns,
        after.counters.loop_heap_allocations
    );
    assert_eq!(
        after.counters.loop_heap_allocations, 0,
        "no loop allocation"
    );
    assert!(
        connect_ticks > 0 && join_ticks > 0,
        "command subscribers joining are connection work on the loop thread, and counted"
    );
    // The one connection the loop sets up itself fits in its tick.
    assert!(
        after.timing.max_connection_work_cpu_ns < period_ns,
        "a tick that set up a connection took {} ns of CPU, over the period",
        after.timing.max_connection_work_cpu_ns
    );
    drop(second);
    sim.signal(libc::SIGTERM);
    let _ = sim.wait_timeout(std::time::Duration::from_secs(10));
    assert!(daemon.terminate_cleanly(), "{}", daemon.stderr());
    let _ = std::fs::remove_dir_all(&dir);
}
