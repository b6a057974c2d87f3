//! The real loop body, `ControlLoop::tick`, against real iceoryx2 ports,
//! over 10 000 ticks (counting allocator, armed on this thread around each
//! tick only; the test itself publishes the samples).
//!
//! iceoryx2 0.10's `Publisher::loan_uninit` boxes one small `Rc` per loaned
//! sample (`ChunkMutInnerSharedState`), and the tick publishes two samples
//! (command, status). Those two are the only allocations allowed: the test
//! fails on any allocation of reach's own code (servo, safety rules,
//! draining, status), and on any further one iceoryx2 might add.

use crossbeam_queue::ArrayQueue;
use ipc_types::{RobotState, StripeSample, service as leaf};
use reach::control::ControllerKind;
use reach::ipc::{monotonic_ns, service};
use reach::runtime::control_loop::{ControlLoop, EVENT_QUEUE, Ports, Shared, TickTiming};
use reach::servo::Servo;
use reach_sim::Simulator;
use reach_tests::{scenario, servo_config, unique_namespace};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

struct Counting;
static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
thread_local! {
    static ARMED: Cell<bool> = const { Cell::new(false) };
}

// SAFETY: forwards to the system allocator; only counts.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if ARMED.with(Cell::get) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if ARMED.with(Cell::get) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn the_loop_body_allocates_nothing_over_ten_thousand_ticks() {
    let ns = unique_namespace("alloc");
    let s = scenario("workcell");
    let ports = Ports::open(&ns).expect("ports");
    let node = reach::ipc::node("alloc-feeder").expect("node");
    let stripe = service::<StripeSample>(&node, &ns, leaf::STRIPE)
        .unwrap()
        .publisher_builder()
        .create()
        .unwrap();
    let robot = service::<RobotState>(&node, &ns, leaf::ROBOT_STATE)
        .unwrap()
        .publisher_builder()
        .create()
        .unwrap();
    let shared = Arc::new(Shared::default());
    let events = Arc::new(ArrayQueue::new(EVENT_QUEUE));
    let servo = Servo::new(&servo_config(&s, ControllerKind::Quaternion)).unwrap();
    let mut control = ControlLoop::new(servo, 0.05, 10, Arc::clone(&shared), Arc::clone(&events));
    let mut sim = Simulator::new(s).unwrap();
    let period_ns = 1_000_000;
    let mut counted = 0u64;
    for k in 0..11_000u64 {
        let now = monotonic_ns();
        let mut sample = stripe.loan().unwrap();
        sim.sample(now, sample.payload_mut());
        sample.send().unwrap();
        let mut state = robot.loan().unwrap();
        sim.robot_state(now, state.payload_mut());
        state.send().unwrap();
        let timing = TickTiming {
            wake_ns: monotonic_ns(),
            deadline_ns: monotonic_ns(),
            period_ns,
        };
        let before = ALLOCATIONS.load(Ordering::Relaxed);
        ARMED.with(|a| a.set(k >= 1_000));
        control.tick(&ports, timing);
        ARMED.with(|a| a.set(false));
        counted += ALLOCATIONS.load(Ordering::Relaxed) - before;
        // Answer like the robot would, so the servo keeps moving.
        sim.advance();
        while events.pop().is_some() {}
    }
    assert!(shared.heartbeat.load(Ordering::Relaxed) == 11_000);
    assert!(
        control.state() != ipc_types::ServoState::WaitingForSensor,
        "the loop never saw a sample"
    );
    let loans = 2 * 10_000;
    assert_eq!(
        counted, loans,
        "{counted} allocations in 10 000 ticks; only iceoryx2's {loans} per-loan boxes are allowed"
    );
}
