//! The loop driver the binary runs: waits for each tick as the [`Trigger`]
//! says and calls [`ControlLoop::tick`] on reachd's iceoryx2 [`Ports`].

use super::{ControlLoop, Ports, TickTiming, Trigger};
use crate::ipc::monotonic_ns;
use iceoryx2::port::update_connections::UpdateConnections;
use std::sync::Arc;
use std::sync::atomic::Ordering;

/// Sleeps until `deadline_ns` on CLOCK_MONOTONIC (absolute, so it never drifts).
pub fn sleep_until(deadline_ns: u64) {
    let ts = rustix::time::Timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as i64,
        tv_nsec: (deadline_ns % 1_000_000_000) as i64,
    };
    while let Err(e) =
        rustix::thread::clock_nanosleep_absolute(rustix::thread::ClockId::Monotonic, &ts)
    {
        if e != rustix::io::Errno::INTR {
            break;
        }
    }
}

/// How [`run`] drives the loop.
#[derive(Debug, Clone, Copy)]
pub struct LoopOptions {
    /// The tick period (the deadline spacing in every trigger mode), ns.
    pub period_ns: u64,
    /// What wakes the loop.
    pub trigger: Trigger,
    /// Return after this many ticks (tests and benches); `None`: until stop.
    pub max_ticks: Option<u64>,
    /// Test hook: stall the loop (heartbeat stops) after this many ticks,
    /// still honouring stop.
    pub freeze_after_ticks: Option<u64>,
}

/// Waits for the next tick. Returns the wake time and whether the deadline
/// (rather than a sample) woke the loop.
fn wait(ports: &Ports, trigger: Trigger, deadline_ns: u64) -> (u64, bool) {
    match trigger {
        Trigger::Timer => {
            sleep_until(deadline_ns);
            (monotonic_ns(), true)
        }
        Trigger::Sample | Trigger::Spin => loop {
            // A notification may belong to a sample an earlier tick already
            // took; wake only for a sample that is really there.
            if ports.stripe.has_samples().unwrap_or(false) {
                return (monotonic_ns(), false);
            }
            let now = monotonic_ns();
            if now >= deadline_ns {
                return (now, true);
            }
            if trigger == Trigger::Sample {
                let timeout = core::time::Duration::from_nanos(deadline_ns - now);
                let _ = crate::ipc::wait_for_event(&ports.sample_ready, timeout);
            } else {
                core::hint::spin_loop();
            }
        },
    }
}

/// The loop driver the binary runs: until `shared.stop` (or `max_ticks`),
/// then the final halt. Its thread is the loop thread for the allocator's
/// accounting from the first wait on.
pub fn run(ports: &Ports, control: &mut ControlLoop, options: LoopOptions) {
    let shared = Arc::clone(&control.shared);
    let period_ns = options.period_ns;
    // Drain notifications that predate the loop, so the first wait is real.
    let _ = ports.sample_ready.try_wait(|_| {});
    let _ = ports.stripe.update_connections();
    let _ = ports.robot.update_connections();
    crate::pool_alloc::register_loop_thread();
    let mut deadline = monotonic_ns() + period_ns;
    let mut ticks = 0u64;
    loop {
        let (wake_ns, by_deadline) = wait(ports, options.trigger, deadline);
        let wake_cpu_ns = crate::ipc::thread_cpu_ns();
        let wake_allocations =
            crate::pool_alloc::pool_allocations() + crate::pool_alloc::heap_allocations_in_loop();
        if shared.stop.load(Ordering::Acquire) {
            break;
        }
        control.tick(
            ports,
            TickTiming {
                wake_ns,
                deadline_ns: deadline,
                period_ns,
                by_deadline,
            },
        );
        control.record_work(
            monotonic_ns().saturating_sub(wake_ns),
            crate::ipc::thread_cpu_ns().saturating_sub(wake_cpu_ns),
            period_ns,
            (crate::pool_alloc::pool_allocations() + crate::pool_alloc::heap_allocations_in_loop())
                .saturating_sub(wake_allocations),
        );
        ticks += 1;
        if options.max_ticks.is_some_and(|n| ticks >= n) {
            break;
        }
        if options.freeze_after_ticks.is_some_and(|n| ticks >= n) {
            while !shared.stop.load(Ordering::Acquire) {
                sleep_until(monotonic_ns() + 5_000_000);
            }
            break;
        }
        if by_deadline {
            deadline += period_ns;
            // After an overrun, skip the missed deadlines instead of bursting.
            while deadline <= wake_ns {
                deadline += period_ns;
            }
        } else {
            // A sample started this tick. The next deadline is one and a half
            // periods on, so a sensor at the loop rate with some jitter
            // wakes the loop itself, and the deadline only fires when
            // samples really stop (the stale-input halt keeps its timing).
            deadline = wake_ns + period_ns + period_ns / 2;
        }
    }
    control.publish_final_halt(ports);
    crate::pool_alloc::unregister_loop_thread();
}
