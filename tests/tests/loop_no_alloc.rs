//! The real loop body, `ControlLoop::tick`, against real iceoryx2 ports,
//! never reaches the system heap over 10 000 ticks.
//!
//! The test installs reachd's own global allocator (`LoopAllocator`) and
//! runs each tick inside a `LoopScope`, exactly as `control_loop::run` does.
//! reach's code allocates nothing; iceoryx2 0.10's `loan_uninit` boxes one
//! small `Rc` per published sample, which the allocator serves from its
//! static lock-free pool. The test asserts zero heap allocations inside the
//! loop, and that the pool really served the two loans per tick (so the
//! check is not vacuous).

use crossbeam_queue::ArrayQueue;
use reach::control::ControllerKind;
use reach::ipc::monotonic_ns;
use reach::runtime::control_loop::{ControlLoop, EVENT_QUEUE, Ports, Shared, TickTiming};
use reach::runtime::pool_alloc::{
    LoopAllocator, LoopScope, heap_allocations_in_loop, pool_allocations,
};
use reach::servo::Servo;
use reach_sim::Simulator;
use reach_tests::{Feeder, scenario, servo_config, unique_namespace};
use std::sync::Arc;
use std::sync::atomic::Ordering;

#[global_allocator]
static GLOBAL: LoopAllocator = LoopAllocator;

#[test]
fn the_loop_body_never_touches_the_heap_over_ten_thousand_ticks() {
    let ns = unique_namespace("alloc");
    let s = scenario("workcell");
    let ports = Ports::open(&ns).expect("ports");
    let feeder = Feeder::new(&ns);
    let shared = Arc::new(Shared::default());
    let events = Arc::new(ArrayQueue::new(EVENT_QUEUE));
    let servo = Servo::new(&servo_config(&s, ControllerKind::Quaternion)).unwrap();
    let mut control = ControlLoop::new(servo, 0.05, 10, Arc::clone(&shared), Arc::clone(&events));
    let mut sim = Simulator::new(s).unwrap();
    let period_ns = 1_000_000;

    // The scope really diverts allocations: a Vec made inside it comes from the pool.
    let before = pool_allocations();
    {
        let _scope = LoopScope::enter();
        let v = std::hint::black_box(vec![0u8; 32]);
        assert_eq!(v.len(), 32);
    }
    assert_eq!(pool_allocations(), before + 1);

    let (mut heap, mut pooled) = (0u64, 0u64);
    for k in 0..11_000u64 {
        feeder.publish(&mut sim);
        let timing = TickTiming {
            wake_ns: monotonic_ns(),
            deadline_ns: monotonic_ns(),
            period_ns,
        };
        let (h0, p0) = (heap_allocations_in_loop(), pool_allocations());
        {
            let _scope = LoopScope::enter();
            control.tick(&ports, timing);
        }
        if k >= 1_000 {
            heap += heap_allocations_in_loop() - h0;
            pooled += pool_allocations() - p0;
        }
        sim.advance();
        while events.pop().is_some() {}
    }
    assert_eq!(shared.heartbeat.load(Ordering::Relaxed), 11_000);
    assert!(
        control.state() != ipc_types::ServoState::WaitingForSensor,
        "the loop never saw a sample"
    );
    assert_eq!(
        heap, 0,
        "{heap} heap allocations in 10 000 ticks of the loop body"
    );
    assert_eq!(
        pooled, 20_000,
        "the two iceoryx2 loans per tick were served by the pool"
    );
}
