//! The helper thread: everything that allocates or blocks and so must stay
//! off the loop thread (architecture.md, reachd): logging the loop's events,
//! and the systemd notify protocol. `WATCHDOG=1` is sent only while the
//! loop's heartbeat advances, so a frozen loop is caught by systemd.

use crate::control_loop::{Event, Shared};
use crossbeam_queue::ArrayQueue;
use ipc_types::ServoState;
use sd_notify::NotifyState;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Drains events and drives sd_notify until `done` is set.
pub fn run(shared: &Arc<Shared>, events: &Arc<ArrayQueue<Event>>, done: &Arc<AtomicBool>) {
    let watchdog = sd_notify::watchdog_enabled().map(|d| d / 2);
    let mut ready = false;
    let mut stopping = false;
    let mut last_beat = 0u64;
    let mut last_ping = Instant::now();
    let mut last_state = u32::MAX;
    let mut last_dropped = 0u64;
    let mut rejections = Rejections::default();
    loop {
        while let Some(event) = events.pop() {
            rejections.log(&event);
        }
        rejections.summarise();
        let dropped = shared.events_dropped.load(Ordering::Relaxed);
        if dropped != last_dropped {
            tracing::warn!(
                dropped = dropped - last_dropped,
                "loop events dropped: the event queue was full"
            );
            last_dropped = dropped;
        }
        let beat = shared.heartbeat.load(Ordering::Acquire);
        if !ready && beat > 0 {
            ready = true;
            let _ = sd_notify::notify(&[NotifyState::Ready]);
            tracing::info!("loop running; READY=1");
        }
        let state = shared.state.load(Ordering::Relaxed);
        if state != last_state && ready {
            let text = format!("state {}", ServoState::from_u32(state).name());
            let _ = sd_notify::notify(&[NotifyState::Status(&text)]);
            last_state = state;
        }
        if let Some(interval) = watchdog
            && last_ping.elapsed() >= interval
            && beat != last_beat
        {
            let _ = sd_notify::notify(&[NotifyState::Watchdog]);
            last_ping = Instant::now();
            last_beat = beat;
        }
        if shared.stop.load(Ordering::Acquire) && !stopping {
            stopping = true;
            let _ = sd_notify::notify(&[NotifyState::Stopping]);
            tracing::info!("stop requested; STOPPING=1");
        }
        if done.load(Ordering::Acquire) {
            while let Some(event) = events.pop() {
                rejections.log(&event);
            }
            rejections.flush();
            return;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Rejections arrive at up to the sample rate: log the first of a run and
/// then one summary a second, so a bad sensor cannot flood the journal.
#[derive(Debug, Default)]
struct Rejections {
    pending: u64,
    last_reason: Option<reach_core::servo::Rejection>,
    since: Option<Instant>,
}

impl Rejections {
    fn log(&mut self, event: &Event) {
        if let Event::Rejected(why) = event {
            if self.since.is_none() || self.last_reason != Some(*why) {
                tracing::warn!(reason = %why, "sample rejected");
                self.since = Some(Instant::now());
                self.last_reason = Some(*why);
            } else {
                self.pending += 1;
            }
        } else {
            log(event);
        }
    }

    fn summarise(&mut self) {
        if self
            .since
            .is_some_and(|t| t.elapsed() >= Duration::from_secs(1))
        {
            self.flush();
        }
    }

    fn flush(&mut self) {
        if self.pending > 0 {
            tracing::warn!(count = self.pending, last_reason = ?self.last_reason, "more samples rejected");
        }
        self.pending = 0;
        self.since = None;
    }
}

fn log(event: &Event) {
    match event {
        Event::State { from, to } => {
            tracing::info!(from = from.name(), to = to.name(), "state change");
        }
        Event::Rejected(why) => tracing::warn!(reason = %why, "sample rejected"),
        Event::Stale { age_ns } => tracing::warn!(
            age_ms = *age_ns as f64 / 1e6,
            "input stale: zero twist with halt"
        ),
        Event::MissedDeadlines { count } => {
            tracing::error!(count, "deadline misses in a row: halting");
        }
        Event::PublishFailed => tracing::warn!("command publish failed"),
        Event::NotIdentifiable { bound } => {
            let worst = bound.iter().fold(0.0_f64, |m, b| m.max(*b));
            tracing::error!(
                alpha_u_pct = 100.0 * bound[0],
                alpha_v_pct = 100.0 * bound[1],
                u0_pct = 100.0 * bound[2],
                v0_pct = 100.0 * bound[3],
                "intrinsics not identifiable from this rig's motion: the Cramér–Rao bound reached {:.3} % (worst intrinsic), above the tolerance; holding with zero twist, not servoing on a guess",
                100.0 * worst
            );
        }
        Event::Control {
            kind,
            refusal,
            armed,
        } => {
            let what = match ipc_types::ControlKind::from_u32(*kind) {
                Some(ipc_types::ControlKind::Arm) => "arm",
                Some(ipc_types::ControlKind::Disarm) => "disarm",
                Some(ipc_types::ControlKind::Teach) => "teach",
                Some(ipc_types::ControlKind::GetStatus) => "status",
                Some(ipc_types::ControlKind::MoveTo) => "move_to",
                None => "unknown",
            };
            if *refusal == ipc_types::refusal::NONE {
                tracing::info!(request = what, armed, "control request accepted");
            } else {
                tracing::warn!(
                    request = what,
                    armed,
                    reason = ipc_types::refusal::text(*refusal),
                    "control request refused"
                );
            }
        }
    }
}
