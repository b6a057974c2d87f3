//! `reach replay RUN.mcap` (architecture.md, the launcher): feeds the
//! recorded stripe samples and robot states through the same
//! `Servo::step`, with the config stored in the file, and compares every
//! recomputed command with the recorded one, bit for bit.

use crate::encode::{RecordedCommand, decode_command, decode_robot, decode_stripe};
use ipc_types::{RobotState, ServoState, StripeSample};
use reach_core::servo::{Inputs, Servo};
use reach_rt::config::DaemonConfig;
use std::collections::HashMap;

/// The outcome of a replay.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReplayResult {
    /// Servo steps replayed (commands that answered a new sample).
    pub ticks: u64,
    /// Commands whose recomputed twist or halt flag differs, plus those whose
    /// inputs are missing from the file.
    pub differ: u64,
    /// Commands a safety rule overrode (not compared; the servo still steps).
    pub overridden: u64,
}

/// Why a file cannot be replayed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// Not an MCAP file, or not one reach-rec wrote.
    #[error("unreadable recording: {0}")]
    Unreadable(String),
}

/// Everything replay needs from a file.
#[derive(Debug, Default)]
pub struct Recording {
    /// The reachd config TOML.
    pub config: Option<String>,
    /// Stripe samples by seq.
    pub stripes: HashMap<u64, Box<StripeSample>>,
    /// Robot states by seq.
    pub robots: HashMap<u64, RobotState>,
    /// Commands in file order.
    pub commands: Vec<RecordedCommand>,
}

/// Reads a recording with the streaming reader (a file cut short by a crash
/// reads up to its last complete chunk).
pub fn read(bytes: &[u8]) -> Result<Recording, ReplayError> {
    let bad = |e: &dyn std::fmt::Display| ReplayError::Unreadable(e.to_string());
    let options = enumset::enum_set!(mcap::read::Options::IgnoreEndMagic);
    let mut rec = Recording::default();
    for record in mcap::read::LinearReader::new_with_options(bytes, options).map_err(|e| bad(&e))? {
        match record {
            Ok(mcap::records::Record::Metadata(m)) if m.name == "reach.reachd_config" => {
                rec.config = m.metadata.get("toml").cloned();
            }
            Ok(_) => {}
            Err(_) => break,
        }
    }
    let mut metas: HashMap<u32, Vec<u8>> = HashMap::new();
    let mut clouds: HashMap<u32, Vec<u8>> = HashMap::new();
    for message in
        mcap::read::MessageStream::new_with_options(bytes, options).map_err(|e| bad(&e))?
    {
        let Ok(m) = message else { break };
        match m.channel.topic.as_str() {
            "/sensor/stripe_meta" => {
                metas.insert(m.sequence, m.data.into_owned());
            }
            "/sensor/stripe" => {
                clouds.insert(m.sequence, m.data.into_owned());
            }
            "/robot/state" => {
                let r = decode_robot(&m.data).map_err(|e| bad(&e))?;
                rec.robots.insert(r.header.seq, r);
            }
            "/servo/command" => rec
                .commands
                .push(decode_command(&m.data).map_err(|e| bad(&e))?),
            _ => {}
        }
    }
    for (seq, meta) in &metas {
        if let Some(cloud) = clouds.get(seq) {
            let s = decode_stripe(meta, cloud).map_err(|e| bad(&e))?;
            rec.stripes.insert(s.header.seq, Box::new(s));
        }
    }
    rec.commands.sort_by_key(|c| c.seq);
    Ok(rec)
}

/// Replays a recording.
pub fn replay(rec: &Recording) -> Result<ReplayResult, ReplayError> {
    let text = rec
        .config
        .as_deref()
        .ok_or_else(|| ReplayError::Unreadable("the file holds no reachd config".into()))?;
    let config = DaemonConfig::from_toml(text)
        .map_err(|e| ReplayError::Unreadable(format!("stored config: {e}")))?;
    let mut servo = Servo::new(&config.servo)
        .map_err(|e| ReplayError::Unreadable(format!("stored config: {e}")))?;
    let mut result = ReplayResult {
        ticks: 0,
        differ: 0,
        overridden: 0,
    };
    let mut last_source = 0;
    for c in &rec.commands {
        if c.source_seq == 0 || c.source_seq == last_source {
            continue; // a held or waiting command, not a step result
        }
        last_source = c.source_seq;
        let (Some(sample), Some(robot)) = (
            rec.stripes.get(&c.source_seq),
            rec.robots.get(&c.source_robot_seq),
        ) else {
            result.differ += 1;
            continue;
        };
        // The operator's Arm and Disarm are not in the streams, but their
        // effect is: the state each command was published in.
        match ServoState::from_u32(c.state) {
            ServoState::Disarmed if servo.armed() => servo.disarm(),
            ServoState::Acquiring | ServoState::Servoing | ServoState::Converged
                if !servo.armed() =>
            {
                let _ = servo.arm(None, true);
            }
            _ => {}
        }
        let out = servo.step(&Inputs { sample, robot });
        result.ticks += 1;
        if c.safety_override {
            result.overridden += 1;
            continue;
        }
        let (v, w): ([f64; 3], [f64; 3]) = if out.halt {
            ([0.0; 3], [0.0; 3])
        } else {
            (out.twist.v.into(), out.twist.w.into())
        };
        let same = out.halt == c.halt
            && v.iter().zip(&c.v).all(|(a, b)| a.to_bits() == b.to_bits())
            && w.iter().zip(&c.w).all(|(a, b)| a.to_bits() == b.to_bits());
        if !same {
            result.differ += 1;
        }
    }
    Ok(result)
}
