//! The systemd notify protocol for reach-sim and reach-rec, whose main loops
//! are not real-time: READY=1 once their ports exist, WATCHDOG=1 from the
//! main loop at half the watchdog interval, STOPPING=1 on the way out.
//! (reachd does this from its helper thread, driven by the loop's heartbeat.)

use sd_notify::NotifyState;
use std::time::{Duration, Instant};

/// Watchdog pacing for a main loop.
#[derive(Debug)]
pub struct Notifier {
    interval: Option<Duration>,
    last: Instant,
}

impl Notifier {
    /// Reads `WATCHDOG_USEC` and sends READY=1 (a no-op outside systemd).
    #[must_use]
    pub fn ready(status: &str) -> Self {
        let _ = sd_notify::notify(&[NotifyState::Ready, NotifyState::Status(status)]);
        Self {
            interval: sd_notify::watchdog_enabled().map(|d| d / 2),
            last: Instant::now(),
        }
    }

    /// Sends WATCHDOG=1 if half the interval has passed; call every loop turn.
    pub fn tick(&mut self) {
        if let Some(i) = self.interval
            && self.last.elapsed() >= i
        {
            let _ = sd_notify::notify(&[NotifyState::Watchdog]);
            self.last = Instant::now();
        }
    }

    /// Sends STOPPING=1.
    pub fn stopping(&self) {
        let _ = sd_notify::notify(&[NotifyState::Stopping]);
    }
}
