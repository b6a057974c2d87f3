//! `{ns}/command` → MoveIt Servo (issue 25): what goes out for each command
//! reachd publishes. Pure: the caller reads the clocks and the transforms
//! and does the I/O.
//!
//! - A command whose seq does not advance is an old one: nothing.
//! - A halt (or a command not flagged valid, or one with non-finite
//!   numbers) goes out as one zero twist; further halts send nothing, so
//!   Servo's own `incoming_command_timeout` also stops the arm.
//! - A command older than the age limit on arrival: nothing (the arm is
//!   stopped by Servo's timeout, as if reachd had gone quiet).
//! - Otherwise the end-effector twist that moves the camera as commanded,
//!   in the command frame; without the transforms, a halt instead.

use crate::counters::Event;
use crate::geometry::{Rigid, ee_twist_for_camera, rotate};
use ipc_types::{COMMAND_VALID, TwistCommand};

/// What to publish for one command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Out {
    /// Nothing; the event says why.
    Nothing(Event),
    /// A zero twist (a halt); the event says why.
    Zero(Event),
    /// This twist (v, ω), in the command frame.
    Twist([f64; 3], [f64; 3]),
}

/// The transforms a command needs: the mount (`camera_in_ee`) and the end
/// effector in the command frame (`ee_in_command`; the identity when the
/// command frame is the end effector).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mount {
    /// The camera in the end-effector frame.
    pub camera_in_ee: Rigid,
    /// The end effector in the frame the twist is sent in.
    pub ee_in_command: Rigid,
}

/// The forwarder's memory: the last seq seen and whether the last thing
/// sent was a halt.
#[derive(Debug, Clone, Copy, Default)]
pub struct Forwarder {
    last_seq: Option<u64>,
    halted: bool,
}

impl Forwarder {
    /// A forwarder that has sent nothing.
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// Whether the last thing sent was a halt.
    #[must_use]
    pub const fn halted(&self) -> bool {
        self.halted
    }

    /// The output for `cmd`, `age_ns` old on arrival, with the transforms
    /// as they are now (`Err`: why there are none).
    pub fn on_command<E>(
        &mut self,
        cmd: &TwistCommand,
        age_ns: i64,
        max_age_ns: i64,
        mount: impl FnOnce() -> Result<Mount, E>,
    ) -> Out {
        if self.last_seq.is_some_and(|s| cmd.header.seq <= s) {
            return Out::Nothing(Event::CommandOld);
        }
        self.last_seq = Some(cmd.header.seq);
        let t = &cmd.twist_in_camera;
        let finite = t
            .linear_m_s
            .iter()
            .chain(&t.angular_rad_s)
            .all(|v| v.is_finite());
        let reason = if cmd.is_halt() || cmd.flags & COMMAND_VALID == 0 {
            Some(Event::HaltSent)
        } else if !finite {
            Some(Event::CommandMalformed)
        } else if age_ns > max_age_ns {
            return Out::Nothing(Event::CommandLate);
        } else {
            None
        };
        let out = match (reason, reason.is_none().then(mount)) {
            (Some(why), _) => Err(why),
            (None, Some(Ok(m))) => {
                let (v, w) = ee_twist_for_camera(&m.camera_in_ee, t.linear_m_s, t.angular_rad_s);
                let q = m.ee_in_command.rotation_wxyz;
                Ok((rotate(q, v), rotate(q, w)))
            }
            (None, _) => Err(Event::CommandNoTransform),
        };
        match out {
            Ok((v, w)) => {
                self.halted = false;
                Out::Twist(v, w)
            }
            Err(why) if self.halted => Out::Nothing(why),
            Err(why) => {
                self.halted = true;
                Out::Zero(why)
            }
        }
    }
}
