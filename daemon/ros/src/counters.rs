//! What reach-ros refused or could not do, counted (and in `/reach/status`):
//! each kind logged once, when it first happens, so a peer that keeps
//! sending bad data does not flood the journal.

use std::sync::atomic::{AtomicU64, Ordering};

/// The counted events, in the order of [`Counters::NAMES`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(usize)]
pub enum Event {
    /// A twist published to MoveIt Servo.
    TwistSent,
    /// A halt forwarded as one zero twist.
    HaltSent,
    /// A command whose seq did not advance (old, republished): not sent.
    CommandOld,
    /// A command older than `timing.command_max_age_s` on arrival: not sent.
    CommandLate,
    /// A command with non-finite numbers: sent as a halt.
    CommandMalformed,
    /// No mount (end effector → camera) or command-frame transform: a halt sent instead.
    CommandNoTransform,
    /// A DDS write failed.
    PublishFailed,
    /// A `RobotState` published.
    RobotState,
    /// A transform refused: non-finite or non-unit.
    TfMalformed,
    /// A transform refused: empty or self-parented frame names.
    TfBadFrames,
    /// A transform refused: it would close a cycle.
    TfCycle,
    /// A TF message that could not be decoded.
    TfUndecodable,
    /// The base → camera path does not exist (a missing static transform).
    TfMissing,
    /// The base → camera path is older than `timing.tf_max_age_s`.
    TfStale,
    /// The path is stamped in the future (a clock jump).
    TfFuture,
    /// A service request forwarded to reachd.
    ControlRequest,
    /// A service request reachd did not answer (down, or no answer in time).
    ControlFailed,
    /// A call to MoveIt Servo (`servo.integration`) that Servo answered with success.
    ServoCall,
    /// A call to MoveIt Servo that failed: no answer in time, or `success: false`.
    ServoCallFailed,
}

/// The counters, shared by reach-ros's threads.
#[derive(Debug, Default)]
pub struct Counters {
    n: [AtomicU64; 19],
}

impl Counters {
    /// Their names, as `/reach/status` lists them.
    pub const NAMES: [&'static str; 19] = [
        "twists_sent",
        "halts_sent",
        "commands_old",
        "commands_late",
        "commands_malformed",
        "commands_no_transform",
        "publish_failures",
        "robot_states",
        "tf_malformed",
        "tf_bad_frames",
        "tf_cycle",
        "tf_undecodable",
        "tf_missing",
        "tf_stale",
        "tf_future",
        "control_requests",
        "control_failures",
        "servo_calls",
        "servo_call_failures",
    ];

    /// Counts `event`; logs `why` the first time a refusal of this kind happens.
    pub fn count(&self, event: Event, why: impl FnOnce() -> String) {
        let before = self.n[event as usize].fetch_add(1, Ordering::Relaxed);
        let normal = matches!(
            event,
            Event::TwistSent
                | Event::HaltSent
                | Event::RobotState
                | Event::ControlRequest
                | Event::ServoCall
        );
        if before == 0 && !normal {
            tracing::warn!(
                counter = Self::NAMES[event as usize],
                "{} (counted; logged once)",
                why()
            );
        }
    }

    /// Counts an event that is not a refusal.
    pub fn tick(&self, event: Event) {
        self.n[event as usize].fetch_add(1, Ordering::Relaxed);
    }

    /// The current count.
    #[must_use]
    pub fn get(&self, event: Event) -> u64 {
        self.n[event as usize].load(Ordering::Relaxed)
    }

    /// Every counter, by name.
    #[must_use]
    pub fn snapshot(&self) -> Vec<(&'static str, u64)> {
        Self::NAMES
            .iter()
            .zip(&self.n)
            .map(|(name, n)| (*name, n.load(Ordering::Relaxed)))
            .collect()
    }
}
