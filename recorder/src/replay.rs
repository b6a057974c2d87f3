//! `reach replay RUN.mcap` (architecture.md, the launcher): feeds the
//! recorded stripe samples and robot states through the same
//! `Servo::step`, with the config stored in the file, applies the recorded
//! control requests (`/servo/control`) at the tick reachd applied them,
//! through the same calls reachd's loop makes (`reach_rt::control_loop::
//! apply_request`, with the loop's recorded judgement of the sensor), and
//! compares every recomputed command with the recorded one, bit for bit,
//! and every recomputed answer with the recorded answer.
//!
//! What each tick used is in the file: a command names the sample and the
//! robot state it answered (`source_seq`, `source_robot_seq`), a command
//! that answers no new sample was not a step, and a command a safety rule
//! overrode (stale input, deadline misses: the wall clock's part) says so
//! and is not compared.

use crate::encode::{DecodeError, RecordedCommand, decode_command, decode_robot, decode_stripe};
use ipc_types::{ControlRecord, Goal, RobotState, StripeSample};
use reach_core::servo::{Inputs, Servo};
use reach_rt::config::DaemonConfig;
use reach_rt::control_loop::apply_request;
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
    /// Control requests applied again.
    pub requests: u64,
    /// Requests whose recomputed answer (accepted, refusal, armed, goal)
    /// differs from the recorded one.
    pub answers_differ: u64,
}

impl ReplayResult {
    /// Nothing differs and something was replayed.
    #[must_use]
    pub const fn matches(&self) -> bool {
        self.differ == 0 && self.answers_differ == 0 && self.ticks > 0
    }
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
    /// Commands in seq (tick) order.
    pub commands: Vec<RecordedCommand>,
    /// Control requests in the order they were applied.
    pub controls: Vec<ControlRecord>,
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
            "/servo/control" => rec
                .controls
                .push(decode_control(&m.data).map_err(|e| bad(&e))?),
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
    rec.controls.sort_by_key(|c| (c.tick, c.header.seq));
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
        requests: 0,
        answers_differ: 0,
    };
    let mut controls = rec.controls.iter().peekable();
    let mut last_source = 0;
    for c in &rec.commands {
        // The command of tick k is the seq-k command; the loop applies the
        // requests of a tick before it steps.
        while let Some(r) = controls.next_if(|r| r.tick <= c.seq) {
            apply(&mut servo, r, &mut result);
        }
        if c.source_seq == 0 || c.source_seq == last_source {
            continue; // a held or waiting command, not a step result
        }
        last_source = c.source_seq;
        step(&mut servo, rec, c, &mut result);
    }
    for r in controls {
        apply(&mut servo, r, &mut result);
    }
    Ok(result)
}

/// Applies one recorded request as the loop did and compares the answer.
fn apply(servo: &mut Servo, r: &ControlRecord, result: &mut ReplayResult) {
    let code = apply_request(servo, &r.request, r.sensor_live != 0);
    result.requests += 1;
    let recorded = &r.response;
    let same = code == recorded.refusal
        && u32::from(code == ipc_types::refusal::NONE) == recorded.accepted
        && u32::from(servo.armed()) == recorded.armed
        && same_goal(&servo.goal(), &recorded.goal);
    if !same {
        result.answers_differ += 1;
    }
}

/// Steps on the sample and robot state command `c` answered and compares.
fn step(servo: &mut Servo, rec: &Recording, c: &RecordedCommand, result: &mut ReplayResult) {
    let (Some(sample), Some(robot)) = (
        rec.stripes.get(&c.source_seq),
        rec.robots.get(&c.source_robot_seq),
    ) else {
        result.differ += 1;
        return;
    };
    let out = servo.step(&Inputs { sample, robot });
    result.ticks += 1;
    if c.safety_override {
        result.overridden += 1;
        return;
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

fn same_goal(a: &Goal, b: &Goal) -> bool {
    a.sheet_count == b.sheet_count
        && a.distance_m.to_bits() == b.distance_m.to_bits()
        && a.tau.to_bits() == b.tau.to_bits()
        && a.features
            .iter()
            .zip(&b.features)
            .all(|(x, y)| x.to_bits() == y.to_bits())
}

/// Reads a `/servo/control` message back into the record reachd published
/// (all but the answer's status, which replay does not compare).
pub fn decode_control(bytes: &[u8]) -> Result<ControlRecord, DecodeError> {
    reach_wire::channels::decode_control(bytes)
        .map_err(|e| DecodeError(format!("/servo/control: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encode::control_json;
    use ipc_types::{ControlKind, ControlRequest, Header, refusal};

    /// What the recorder writes for a request reads back as that request,
    /// exactly (replay applies it again), and the answer's fields with it.
    #[test]
    fn a_control_record_reads_back_as_the_request_applied() {
        let goal = Goal {
            distance_m: 0.3 + 1e-17,
            tau: 1.0 / 3.0,
            sheet_count: 2,
            reserved: 0,
            features: [0.1, -245.25, std::f64::consts::FRAC_PI_3, 1e-300],
        };
        let record = ControlRecord {
            header: Header::new(7, 123_456_789, 2_000_000),
            tick: 4242,
            sensor_live: 1,
            reserved: 0,
            request: ControlRequest {
                layout_version: ipc_types::LAYOUT_VERSION,
                kind: ControlKind::Arm as u32,
                use_current_goal: 0,
                reserved: 0,
                goal,
            },
            response: ipc_types::ControlResponse {
                accepted: 0,
                refusal: refusal::GOAL_OUT_OF_RANGE,
                armed: 0,
                goal: Goal { tau: 1.0, ..goal },
                ..ipc_types::ControlResponse::default()
            },
        };
        let back = decode_control(&control_json(&record)).unwrap();
        assert_eq!(back.tick, 4242);
        assert_eq!(back.sensor_live, 1);
        assert_eq!(back.header.seq, 7);
        assert_eq!(back.request, record.request);
        assert_eq!(back.response.refusal, refusal::GOAL_OUT_OF_RANGE);
        assert_eq!(back.response.accepted, 0);
        assert_eq!(back.response.goal, record.response.goal);
        let text: serde_json::Value = serde_json::from_slice(&control_json(&record)).unwrap();
        assert_eq!(text["request"]["kind"], "arm");
        assert_eq!(
            text["refusal_reason"],
            ipc_types::refusal::text(refusal::GOAL_OUT_OF_RANGE)
        );
    }

    fn check(msg: &serde_json::Value, schema: &serde_json::Value, path: &str) {
        let props = schema["properties"].as_object().unwrap();
        for (key, value) in msg.as_object().unwrap() {
            let s = props
                .get(key)
                .unwrap_or_else(|| panic!("{path}{key} is not in the schema"));
            let ok = match s["type"].as_str().unwrap() {
                "number" => value.is_number(),
                "integer" => value.is_u64(),
                "string" => value.is_string(),
                "boolean" => value.is_boolean(),
                "array" => value.is_array(),
                "object" => {
                    check(value, s, &format!("{path}{key}."));
                    true
                }
                _ => false,
            };
            assert!(ok, "{path}{key} = {value} does not match {s}");
        }
    }

    /// Every field the control channel writes is in its schema.
    #[test]
    fn the_control_message_matches_its_schema() {
        let schema = crate::encode::CONTROL.json_schema();
        let msg: serde_json::Value =
            serde_json::from_slice(&control_json(&ControlRecord::default())).unwrap();
        check(&msg, &schema, "");
    }
}
