//! The shipped loop driver, `control_loop::run` (the function `reachd`'s
//! `main` calls), with reachd's own global allocator, against real iceoryx2
//! ports fed by a lockstep sensor/robot thread, never reaches the system
//! heap: for every controller and intrinsics mode, in sample- and
//! timer-triggered mode.
//!
//! The allocator counts by thread: `run` registers its thread when the
//! loop starts, and every allocation that thread makes afterwards is either
//! served by the static pool or counted as a heap allocation. The test also
//! checks that the pool really served iceoryx2's loan of each tick (so the
//! counter is watching the right thread and can count), and that a
//! deliberate allocation on the loop thread after registration is counted.

use crossbeam_queue::ArrayQueue;
use ipc_types::ServoState;
use reach_core::control::ControllerKind;
use reach_core::servo::{IntrinsicsMode, Servo};
use reach_rt::control_loop::{ControlLoop, EVENT_QUEUE, LoopOptions, Ports, Shared, Trigger};
use reach_rt::pool_alloc::{
    LoopAllocator, heap_allocations_in_loop, pool_allocations, register_loop_thread,
    unregister_loop_thread,
};
use reach_sim::Simulator;
use reach_tests::{scenario, spawn_lockstep_feeder, unique_namespace};
use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};

#[global_allocator]
static GLOBAL: LoopAllocator = LoopAllocator;

/// The allocator's counters are process-wide: one loop at a time.
static ONE_LOOP: Mutex<()> = Mutex::new(());

struct Outcome {
    ticks: u64,
    heap: u64,
    pooled: u64,
    state: ServoState,
}

fn run_shipped_loop(
    controller: ControllerKind,
    mode: IntrinsicsMode,
    trigger: Trigger,
    ticks: u64,
) -> Outcome {
    let _one = ONE_LOOP
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let ns = unique_namespace("alloc");
    let s = scenario("workcell");
    let config =
        reach_launcher::daemon_config::servo_config(&s, controller, mode).expect("servo config");
    let ports = Ports::open(&ns).expect("ports");
    let relay = reach_rt::relay::start(&ns).expect("relay");
    let shared = Arc::new(Shared::default());
    let events = Arc::new(ArrayQueue::new(EVENT_QUEUE));
    let servo = Servo::new(&config).unwrap();
    let mut control = ControlLoop::new(
        servo,
        0.05,
        10,
        Arc::clone(&shared),
        Arc::clone(&events),
        relay.relay(),
    );
    let stop = Arc::new(AtomicBool::new(false));
    let feeder = spawn_lockstep_feeder(&ns, Simulator::new(s).unwrap(), Arc::clone(&stop));
    let (h0, p0) = (heap_allocations_in_loop(), pool_allocations());
    reach_rt::control_loop::run(
        &ports,
        &mut control,
        LoopOptions {
            period_ns: 1_000_000,
            trigger,
            max_ticks: Some(ticks),
            freeze_after_ticks: None,
        },
    );
    let (heap, pooled) = (heap_allocations_in_loop() - h0, pool_allocations() - p0);
    stop.store(true, Ordering::Release);
    let _ = feeder.join();
    Outcome {
        ticks: shared.heartbeat.load(Ordering::Relaxed),
        heap,
        pooled,
        state: control.state(),
    }
}

fn check(controller: ControllerKind, mode: IntrinsicsMode, trigger: Trigger) {
    // Long enough for self-calibration to finish acquiring and servo.
    let ticks = if mode == IntrinsicsMode::Ekf {
        6_000
    } else {
        3_000
    };
    let o = run_shipped_loop(controller, mode, trigger, ticks);
    println!(
        "{controller:?}/{mode:?}/{trigger:?}: {} ticks, {} heap, {} pool allocations, state {:?}",
        o.ticks, o.heap, o.pooled, o.state
    );
    assert_eq!(o.ticks, ticks, "the loop ran its ticks");
    assert!(
        o.state != ServoState::WaitingForSensor,
        "the loop never saw a sample"
    );
    assert_eq!(
        o.heap, 0,
        "{controller:?}/{mode:?}/{trigger:?}: {} heap allocations on the loop thread in {ticks} ticks",
        o.heap
    );
    // The command's loan each tick plus the final halt's, each served by the pool:
    // the counter sees the loop thread's allocations.
    assert!(
        o.pooled > ticks,
        "only {} pool allocations in {ticks} ticks: the allocator is not watching the loop thread",
        o.pooled
    );
}

#[test]
fn quaternion_known_intrinsics_sample_trigger() {
    check(
        ControllerKind::Quaternion,
        IntrinsicsMode::Known,
        Trigger::Sample,
    );
}

#[test]
fn quaternion_known_intrinsics_timer_trigger() {
    check(
        ControllerKind::Quaternion,
        IntrinsicsMode::Known,
        Trigger::Timer,
    );
}

#[test]
fn quaternion_known_intrinsics_spin_trigger() {
    check(
        ControllerKind::Quaternion,
        IntrinsicsMode::Known,
        Trigger::Spin,
    );
}

#[test]
fn quaternion_paper_adaptive_intrinsics() {
    check(
        ControllerKind::Quaternion,
        IntrinsicsMode::Paper,
        Trigger::Sample,
    );
}

#[test]
fn quaternion_self_calibrated_intrinsics() {
    check(
        ControllerKind::Quaternion,
        IntrinsicsMode::Ekf,
        Trigger::Sample,
    );
}

#[test]
fn ibvs() {
    check(ControllerKind::Ibvs, IntrinsicsMode::Known, Trigger::Sample);
}

#[test]
fn ibvs_kf() {
    check(
        ControllerKind::IbvsKf,
        IntrinsicsMode::Known,
        Trigger::Sample,
    );
}

#[test]
fn the_counter_counts_a_heap_allocation_on_the_loop_thread() {
    let _one = ONE_LOOP
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let (h0, p0) = (heap_allocations_in_loop(), pool_allocations());
    register_loop_thread();
    let small = std::hint::black_box(vec![0u8; 32]);
    let large = std::hint::black_box(vec![0u8; 64 * 1024]);
    unregister_loop_thread();
    let after_unregister = std::hint::black_box(vec![0u8; 64 * 1024]);
    assert_eq!(
        small.len() + large.len() + after_unregister.len(),
        32 + 128 * 1024
    );
    assert_eq!(
        pool_allocations() - p0,
        1,
        "the small block came from the pool"
    );
    assert_eq!(
        heap_allocations_in_loop() - h0,
        1,
        "the large block is counted as a loop heap allocation, the one after unregistering is not"
    );
    // Another thread is never counted.
    let barrier = Arc::new(std::sync::Barrier::new(2));
    let other = {
        let barrier = Arc::clone(&barrier);
        std::thread::spawn(move || {
            barrier.wait();
            let n = std::hint::black_box(vec![0u8; 64 * 1024]).len();
            barrier.wait();
            n
        })
    };
    let h1 = heap_allocations_in_loop();
    register_loop_thread();
    barrier.wait();
    barrier.wait();
    unregister_loop_thread();
    assert_eq!(heap_allocations_in_loop(), h1);
    assert_eq!(other.join().unwrap(), 64 * 1024);
}
