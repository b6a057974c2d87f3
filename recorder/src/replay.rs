//! `reach replay RUN.mcap` (architecture.md, the launcher): feeds the
//! recorded stripe samples and robot states through the same
//! `Servo::step`, with the config stored in the file, applies the recorded
//! control requests (`/servo/control`) at the tick reachd applied them,
//! through the same calls reachd's loop makes (`reach_rt::control_loop::
//! apply_request`, with the loop's recorded judgement of the sensor), and
//! compares every recomputed command with the recorded one, bit for bit,
//! and every recomputed answer with the recorded answer.
//!
//! A recording made with every camera frame (`reach-rec --image-rate full
//! --cam-config FILE`: the file holds `/camera/image` for every frame the
//! recorder saw, none lost, and reach-cam's config) is replayed from the
//! frames: reach-cam's own per-frame work (`reach_cam::frames`: the header
//! check, the extraction with its tracking windows, the frame's verdict,
//! the sample) runs again on every frame in order, and the servo steps on
//! the samples it gives, each compared point for point with the sample
//! reach-cam published. Without every frame, the recorded samples are
//! replayed as they are.
//!
//! What each tick used is in the file: a command names the sample and the
//! robot state it answered (`source_seq`, `source_robot_seq`), a command
//! that answers no new sample was not a step, and a command a safety rule
//! overrode (stale input, deadline misses: the wall clock's part) says so
//! and is not compared.

use crate::encode::{DecodeError, RecordedCommand, decode_command, decode_robot, decode_stripe};
use ipc_types::frame::{FrameInfo, PIXEL_MONO8, PIXEL_MONO16};
use ipc_types::{ControlRecord, Goal, Header, RobotState, StripeSample, Twist};
use reach_cam::config::{CamConfig, Source};
use reach_cam::frames::FrameExtraction;
use reach_core::rig::HandEye;
use reach_core::servo::{Inputs, Servo};
use reach_rt::config::DaemonConfig;
use reach_rt::control_loop::apply_request;
use reach_rt::pairing::{PairingMode, RING, between};
use std::collections::BTreeMap;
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
    /// Recorded frames extracted again (0: the samples replayed as recorded).
    pub frames: u64,
    /// Frames whose sample from the extraction differs from reach-cam's
    /// (points, counts, stamps; or one of the two has none).
    pub samples_differ: u64,
    /// Frames reach-cam saw (the recording's totals), when the file has
    /// images and reach-cam's config but not every frame.
    pub frames_missing: u64,
}

impl ReplayResult {
    /// Nothing differs and something was replayed.
    #[must_use]
    pub const fn matches(&self) -> bool {
        self.differ == 0 && self.answers_differ == 0 && self.samples_differ == 0 && self.ticks > 0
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
    /// reach-cam's config TOML.
    pub cam_config: Option<String>,
    /// `/camera/image` by frame id.
    pub frames: BTreeMap<u64, RecordedFrame>,
    /// The file's totals (`reach.totals`).
    pub totals: BTreeMap<String, String>,
}

/// One `/camera/image`.
#[derive(Debug, Clone)]
pub struct RecordedFrame {
    /// Sim time of the frame (the image's timestamp), ns.
    pub sim_time_ns: u64,
    /// Pixels per row, rows, bytes per row.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Bytes per row.
    pub step: u32,
    /// `mono8` or `mono16`.
    pub encoding: String,
    /// The pixels.
    pub data: Vec<u8>,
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
            Ok(mcap::records::Record::Metadata(m)) if m.name == "reach.cam_config" => {
                rec.cam_config = m.metadata.get("toml").cloned();
            }
            Ok(mcap::records::Record::Metadata(m)) if m.name == "reach.totals" => {
                rec.totals.extend(m.metadata);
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
            "/camera/image" => {
                use foxglove::Decode;
                let image =
                    foxglove::messages::RawImage::decode(&m.data[..]).map_err(|e| bad(&e))?;
                let sim_time_ns = image.timestamp.map_or(0, |t| {
                    u64::from(t.sec()) * 1_000_000_000 + u64::from(t.nsec())
                });
                rec.frames.insert(
                    u64::from(m.sequence),
                    RecordedFrame {
                        sim_time_ns,
                        width: image.width,
                        height: image.height,
                        step: image.step,
                        encoding: image.encoding,
                        data: image.data.to_vec(),
                    },
                );
            }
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
        frames: 0,
        samples_differ: 0,
        frames_missing: 0,
    };
    let extracted = extract_again(rec, &mut result)?;
    let stripes = extracted.as_ref().unwrap_or(&rec.stripes);
    // reachd's own mapping of flange states and camera twists
    // (`[rig] hand_eye`; none for the identity).
    let mount =
        (!config.rig.hand_eye.is_identity()).then(|| HandEye::from_spec(&config.rig.hand_eye));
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
        step(
            &mut servo,
            rec,
            stripes,
            c,
            (config.pairing.mode, mount.as_ref()),
            &mut result,
        );
    }
    for r in controls {
        apply(&mut servo, r, &mut result);
    }
    Ok(result)
}

/// The recording's frames extracted again as reach-cam did, when the file
/// holds every frame and reach-cam's config; the samples by frame id.
fn extract_again(
    rec: &Recording,
    result: &mut ReplayResult,
) -> Result<Option<HashMap<u64, Box<StripeSample>>>, ReplayError> {
    let Some(text) = rec.cam_config.as_deref() else {
        return Ok(None);
    };
    if rec.frames.is_empty() {
        return Ok(None);
    }
    let total = |k: &str| rec.totals.get(k).and_then(|v| v.parse::<u64>().ok());
    let seen = total("frame.seen").unwrap_or(0);
    let lost = total("frame.gaps").unwrap_or(0);
    if seen != rec.frames.len() as u64 || lost > 0 {
        // Not every frame: the tracking windows could not be followed.
        result.frames_missing = (seen + lost).saturating_sub(rec.frames.len() as u64);
        return Ok(None);
    }
    let config = CamConfig::from_toml(text)
        .map_err(|e| ReplayError::Unreadable(format!("stored reach-cam config: {e}")))?;
    let (ox, oy) = match config.source() {
        Ok(Source::GigeAddress(_) | Source::GigeName(_)) => {
            (config.gige.offset_x, config.gige.offset_y)
        }
        _ => (0, 0),
    };
    let mut work = FrameExtraction::new(&config);
    let mut out = HashMap::new();
    for (&id, f) in &rec.frames {
        result.frames += 1;
        let (pixel_format, bit_depth) = match f.encoding.as_str() {
            "mono8" => (PIXEL_MONO8, 8),
            "mono16" => (PIXEL_MONO16, config.camera.bit_depth),
            _ => (0, 0),
        };
        let recorded = rec.stripes.get(&id);
        // The sample's stamp is the frame's mid-exposure, which the image
        // does not carry: the published sample's is taken.
        let stamp = recorded.map_or(0, |s| s.header.stamp_ns);
        let info = FrameInfo {
            header: Header::new(id, stamp, f.sim_time_ns),
            frame_id: id,
            exposure_start_ns: stamp,
            exposure_end_ns: stamp,
            width: f.width,
            height: f.height,
            pixel_format,
            bit_depth,
            stride_bytes: f.step,
            offset_x: ox,
            offset_y: oy,
            reserved: 0,
        };
        let (_, verdict) = work.process(&info, Some(&f.data));
        match (verdict, recorded) {
            (Ok(()), Some(r)) => {
                let mut s = Box::<StripeSample>::default();
                work.fill_sample(&mut s, &info);
                if !same_points(&s, r) {
                    result.samples_differ += 1;
                }
                out.insert(id, s);
            }
            (Err(_), None) => {}
            _ => result.samples_differ += 1,
        }
    }
    Ok(Some(out))
}

/// The same sample as far as the servo reads it: seq, stamps, sheets,
/// every point's position, bit for bit.
fn same_points(a: &StripeSample, b: &StripeSample) -> bool {
    a.header.seq == b.header.seq
        && a.header.stamp_ns == b.header.stamp_ns
        && a.header.sim_time_ns == b.header.sim_time_ns
        && a.sheet_count == b.sheet_count
        && a.sheets.iter().zip(&b.sheets).all(|(x, y)| {
            x.sheet_id == y.sheet_id
                && x.point_count == y.point_count
                && x.points
                    .iter()
                    .zip(&y.points)
                    .take(x.point_count as usize)
                    .all(|(p, q)| p.u.to_bits() == q.u.to_bits() && p.v.to_bits() == q.v.to_bits())
        })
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

/// The robot state reachd paired `sample` with, from the recorded state
/// `seq` it named: that state (`latest`, or a state at the sample's very
/// stamp), else the pose between it and the next recorded state that
/// advances on it, by reachd's own rule (`reach_rt::pairing::between`).
fn paired(
    rec: &Recording,
    seq: u64,
    sample: &StripeSample,
    pairing: PairingMode,
) -> Option<RobotState> {
    let a = rec.robots.get(&seq)?;
    let stamp = sample.header.stamp_ns;
    if pairing == PairingMode::Latest || a.header.stamp_ns == stamp {
        return Some(*a);
    }
    let b = (seq + 1..seq + 1 + 4 * RING as u64)
        .filter_map(|k| rec.robots.get(&k))
        .find(|b| b.header.stamp_ns > a.header.stamp_ns)?;
    Some(between(a, b, stamp))
}

/// Steps on the sample and robot state command `c` answered and compares.
fn step(
    servo: &mut Servo,
    rec: &Recording,
    stripes: &HashMap<u64, Box<StripeSample>>,
    c: &RecordedCommand,
    (pairing, mount): (PairingMode, Option<&HandEye>),
    result: &mut ReplayResult,
) {
    let sample = stripes.get(&c.source_seq);
    let robot = sample
        .and_then(|sample| paired(rec, c.source_robot_seq, sample, pairing))
        .map(|r| mount.map_or(r, |x| x.camera_state(&r)));
    let (Some(sample), Some(robot)) = (sample, robot) else {
        result.differ += 1;
        return;
    };
    let out = servo.step(&Inputs {
        sample,
        robot: &robot,
    });
    result.ticks += 1;
    if c.safety_override {
        result.overridden += 1;
        return;
    }
    let (v, w): ([f64; 3], [f64; 3]) = if out.halt {
        ([0.0; 3], [0.0; 3])
    } else {
        let camera = Twist {
            linear_m_s: out.twist.v.into(),
            angular_rad_s: out.twist.w.into(),
        };
        let t = mount.map_or(camera, |x| x.flange_twist(&camera));
        (t.linear_m_s, t.angular_rad_s)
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
