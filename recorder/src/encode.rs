//! What each reach stream looks like in the recording (architecture.md,
//! reach-rec channels): JSON with a jsonschema for the plotted streams,
//! `foxglove.PointCloud` for the laser profile (binary, lossless, shown in
//! the 3D panel), `foxglove.FrameTransform` for `/tf`. The decoders read
//! back exactly what the encoders wrote; replay depends on that.

use foxglove::Encode;
use foxglove::messages::{
    PackedElementField, PointCloud, Timestamp, packed_element_field::NumericType,
};
use ipc_types::{
    COMMAND_HALT, COMMAND_VALID, LAYOUT_VERSION, MAX_POINTS, MAX_SHEETS, RobotState, ServoState,
    ServoStatus, SimTruth, StripePoint, StripeSample, TwistCommand,
};
use reach_core::camera::Intrinsics;
use reach_core::sheet::LightSheet;
use serde_json::json;

/// Seconds of a nanosecond count.
#[must_use]
pub fn seconds(ns: u64) -> f64 {
    ns as f64 * 1e-9
}

/// A foxglove timestamp.
#[must_use]
pub fn timestamp(ns: u64) -> Timestamp {
    Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32)
}

/// One JSON channel: topic, schema name and its properties' JSON types.
#[derive(Debug, Clone, Copy)]
pub struct JsonChannel {
    /// MCAP topic.
    pub topic: &'static str,
    /// Schema name.
    pub schema: &'static str,
    /// (property, JSON type); arrays are of numbers.
    pub properties: &'static [(&'static str, &'static str)],
}

impl JsonChannel {
    /// The jsonschema Foxglove reads to offer the fields for plotting.
    #[must_use]
    pub fn jsonschema(&self) -> String {
        let props: serde_json::Map<String, serde_json::Value> = self
            .properties
            .iter()
            .map(|(name, ty)| {
                let t = if *ty == "array" {
                    json!({"type": "array", "items": {"type": "number"}})
                } else {
                    json!({ "type": ty })
                };
                ((*name).to_string(), t)
            })
            .collect();
        json!({"type": "object", "title": self.schema, "properties": props}).to_string()
    }
}

/// `/sim/truth`.
pub const TRUTH: JsonChannel = JsonChannel {
    topic: "/sim/truth",
    schema: "reach.SimTruth",
    properties: &[
        ("t", "number"),
        ("seq", "integer"),
        ("position", "array"),
        ("orientation", "array"),
        ("tau", "number"),
        ("theta", "number"),
        ("rho", "number"),
        ("features", "array"),
        ("features_goal", "array"),
        ("normal", "array"),
        ("distance_m", "number"),
    ],
};
/// `/servo/status`.
pub const STATUS: JsonChannel = JsonChannel {
    topic: "/servo/status",
    schema: "reach.ServoStatus",
    properties: &[
        ("t", "number"),
        ("seq", "integer"),
        ("stamp_ns", "integer"),
        ("state", "string"),
        ("state_code", "integer"),
        ("tau", "number"),
        ("theta", "number"),
        ("rho", "number"),
        ("tau_goal", "number"),
        ("theta_goal", "number"),
        ("rho_goal", "number"),
        ("features", "array"),
        ("features_goal", "array"),
        ("v", "array"),
        ("w", "array"),
        ("v_norm", "number"),
        ("w_norm", "number"),
        ("normal", "array"),
        ("normal_world", "array"),
        ("observability", "number"),
        ("distance_m", "number"),
        ("intrinsics", "array"),
        ("intrinsics_std", "array"),
        ("cond", "number"),
        ("step_ns", "integer"),
        ("late_ns", "integer"),
        ("work_ns", "integer"),
        ("work_cpu_ns", "integer"),
        ("max_work_cpu_ns", "integer"),
        ("max_connection_work_cpu_ns", "integer"),
        ("counters", "object"),
    ],
};
/// `/servo/command`.
pub const COMMAND: JsonChannel = JsonChannel {
    topic: "/servo/command",
    schema: "reach.TwistCommand",
    properties: &[
        ("t", "number"),
        ("seq", "integer"),
        ("stamp_ns", "integer"),
        ("source_seq", "integer"),
        ("source_stamp_ns", "integer"),
        ("source_robot_seq", "integer"),
        ("v", "array"),
        ("w", "array"),
        ("halt", "boolean"),
        ("valid", "boolean"),
        ("safety_override", "boolean"),
        ("state", "integer"),
    ],
};
/// `/robot/state`.
pub const ROBOT: JsonChannel = JsonChannel {
    topic: "/robot/state",
    schema: "reach.RobotState",
    properties: &[
        ("t", "number"),
        ("seq", "integer"),
        ("stamp_ns", "integer"),
        ("sim_time_ns", "integer"),
        ("layout_version", "integer"),
        ("position", "array"),
        ("orientation", "array"),
        ("twist", "object"),
        ("applied_command_seq", "integer"),
    ],
};
/// `/sensor/stripe_meta`: the profile's header, sheet and point counts.
pub const STRIPE_META: JsonChannel = JsonChannel {
    topic: "/sensor/stripe_meta",
    schema: "reach.StripeSampleHeader",
    properties: &[
        ("t", "number"),
        ("seq", "integer"),
        ("stamp_ns", "integer"),
        ("sim_time_ns", "integer"),
        ("layout_version", "integer"),
        ("sheet_count", "integer"),
        ("point_counts", "array"),
    ],
};

/// Every JSON channel.
pub const JSON_CHANNELS: [JsonChannel; 5] = [TRUTH, STATUS, COMMAND, ROBOT, STRIPE_META];

fn to_bytes(v: &serde_json::Value) -> Vec<u8> {
    serde_json::to_vec(v).unwrap_or_default()
}

/// `/sim/truth` JSON.
#[must_use]
pub fn truth_json(t: &SimTruth) -> Vec<u8> {
    to_bytes(&json!({
        "t": seconds(t.header.sim_time_ns), "seq": t.header.seq,
        "position": t.camera_in_world.position_m, "orientation": t.camera_in_world.orientation_wxyz,
        "tau": t.tau, "theta": t.features[0], "rho": t.features[1],
        "features": &t.features[..2 * t.sheet_count as usize], "features_goal": &t.features_goal[..2 * t.sheet_count as usize],
        "normal": t.normal_in_camera, "distance_m": t.distance_m,
    }))
}

fn norm(v: &[f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// The status counters as JSON, one field per cause.
fn counters_json(c: &ipc_types::Counters) -> serde_json::Value {
    json!({
            "ticks": c.ticks, "samples_used": c.samples_used, "rejected": c.rejected_samples(),
        "rejected_non_finite": c.rejected_non_finite, "rejected_capacity": c.rejected_capacity,
        "rejected_backwards": c.rejected_backwards, "rejected_layout": c.rejected_layout,
        "rejected_profile": c.rejected_profile, "stale_ticks": c.stale_ticks,
        "deadline_misses": c.deadline_misses, "overruns": c.overruns,
        "connection_ticks": c.connection_ticks, "halts": c.halts,
        "rejected_repeated": c.rejected_repeated,
        "rejected_robot_state": c.rejected_robot_state,
        "rejected_sheet_count": c.rejected_sheet_count,
        "rejected_track_lost": c.rejected_track_lost,
        "rejected_line": c.rejected_line,
        "rejected_distance": c.rejected_distance,
        "rejected_jacobian": c.rejected_jacobian,
        "rejected_adaptation": c.rejected_adaptation,
        "rejected_twist": c.rejected_twist,
        "publish_failures": c.publish_failures,
        "loop_heap_allocations": c.loop_heap_allocations,
        "loop_pool_allocations": c.loop_pool_allocations,
    })
}

/// `/servo/status` JSON.
#[must_use]
pub fn status_json(s: &ServoStatus) -> Vec<u8> {
    let c = &s.counters;
    let n = (2 * s.sheet_count as usize).min(s.features.len());
    to_bytes(&json!({
        "t": seconds(s.header.sim_time_ns), "seq": s.header.seq, "stamp_ns": s.header.stamp_ns,
        "state": ServoState::from_u32(s.state).name(), "state_code": s.state,
        "tau": s.tau, "theta": s.features[0], "rho": s.features[1],
        "tau_goal": s.tau_goal, "theta_goal": s.features_goal[0], "rho_goal": s.features_goal[1],
        "features": &s.features[..n], "features_goal": &s.features_goal[..n],
        "v": s.twist_in_camera.linear_m_s, "w": s.twist_in_camera.angular_rad_s,
        "v_norm": norm(&s.twist_in_camera.linear_m_s), "w_norm": norm(&s.twist_in_camera.angular_rad_s),
        "normal": s.normal_in_camera, "normal_world": s.normal_in_world, "observability": s.observability,
        "distance_m": s.distance_m, "intrinsics": s.intrinsics, "intrinsics_std": s.intrinsics_std,
        "cond": if s.cond.is_finite() { s.cond } else { -1.0 }, "step_ns": s.step_ns, "late_ns": s.late_ns,
        "work_ns": s.work_ns, "work_cpu_ns": s.work_cpu_ns, "max_work_cpu_ns": s.max_work_cpu_ns,
        "max_connection_work_cpu_ns": s.max_connection_work_cpu_ns,
        "counters": counters_json(c),
    }))
}

/// `/servo/command` JSON.
#[must_use]
pub fn command_json(c: &TwistCommand) -> Vec<u8> {
    to_bytes(&json!({
        "t": seconds(c.header.sim_time_ns), "seq": c.header.seq, "stamp_ns": c.header.stamp_ns,
        "source_seq": c.source_seq, "source_stamp_ns": c.source_stamp_ns, "source_robot_seq": c.source_robot_seq,
        "v": c.twist_in_camera.linear_m_s, "w": c.twist_in_camera.angular_rad_s,
        "halt": c.is_halt(), "valid": c.flags & COMMAND_VALID != 0, "state": c.state,
        "safety_override": c.flags & ipc_types::COMMAND_SAFETY_OVERRIDE != 0,
    }))
}

/// `/robot/state` JSON.
#[must_use]
pub fn robot_json(r: &RobotState) -> Vec<u8> {
    to_bytes(&json!({
        "t": seconds(r.header.sim_time_ns), "seq": r.header.seq, "stamp_ns": r.header.stamp_ns,
        "sim_time_ns": r.header.sim_time_ns, "layout_version": r.header.layout_version,
        "position": r.camera_in_world.position_m, "orientation": r.camera_in_world.orientation_wxyz,
        "twist": { "linear": r.twist_in_camera.linear_m_s, "angular": r.twist_in_camera.angular_rad_s },
        "applied_command_seq": r.applied_command_seq,
    }))
}

/// `/sensor/stripe_meta` JSON.
#[must_use]
pub fn stripe_meta_json(s: &StripeSample) -> Vec<u8> {
    let counts: Vec<u32> = s.sheets.iter().map(|p| p.point_count).collect();
    to_bytes(&json!({
        "t": seconds(s.header.sim_time_ns), "seq": s.header.seq, "stamp_ns": s.header.stamp_ns,
        "sim_time_ns": s.header.sim_time_ns, "layout_version": s.header.layout_version,
        "sheet_count": s.sheet_count, "point_counts": counts,
    }))
}

/// Bytes per point in the `/sensor/stripe` point cloud.
pub const POINT_STRIDE: usize = 13;

/// `/sensor/stripe` as a `foxglove.PointCloud` in the camera frame, one
/// element per profile point: u, v (float32, pixels), intensity (float32),
/// the sheet index (uint8). Lossless, every point up to the capacity; the
/// stripe in 3D is drawn from it in `/scene`.
#[must_use]
pub fn stripe_cloud(s: &StripeSample) -> Vec<u8> {
    let mut data = Vec::with_capacity(POINT_STRIDE * 1200);
    for (sheet, profile) in s.sheets.iter().enumerate().take(MAX_SHEETS) {
        let n = (profile.point_count as usize).min(MAX_POINTS);
        for p in &profile.points[..n] {
            data.extend_from_slice(&p.u.to_le_bytes());
            data.extend_from_slice(&p.v.to_le_bytes());
            data.extend_from_slice(&p.intensity.to_le_bytes());
            data.push(sheet as u8);
        }
    }
    let field = |name: &str, offset: u32, ty: NumericType| PackedElementField {
        name: name.into(),
        offset,
        r#type: ty as i32,
    };
    let cloud = PointCloud {
        timestamp: Some(timestamp(s.header.sim_time_ns)),
        frame_id: "camera".into(),
        pose: Some(crate::scene::identity()),
        point_stride: POINT_STRIDE as u32,
        fields: vec![
            field("u", 0, NumericType::Float32),
            field("v", 4, NumericType::Float32),
            field("intensity", 8, NumericType::Float32),
            field("sheet", 12, NumericType::Uint8),
        ],
        data: data.into(),
    };
    let mut buf = Vec::with_capacity(cloud.encoded_len().unwrap_or(0));
    let _ = cloud.encode(&mut buf);
    buf
}

/// What reverse projection the 3D stripe in `/scene` uses.
#[derive(Debug, Clone)]
pub struct Projection {
    /// Intrinsics the daemon is told.
    pub intrinsics: Intrinsics,
    /// The head's sheets.
    pub sheets: Vec<LightSheet>,
}

/// Why a recorded message could not be decoded.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct DecodeError(pub String);

fn field<'a>(v: &'a serde_json::Value, key: &str) -> Result<&'a serde_json::Value, DecodeError> {
    v.get(key)
        .ok_or_else(|| DecodeError(format!("missing `{key}`")))
}
fn u64_of(v: &serde_json::Value, key: &str) -> Result<u64, DecodeError> {
    field(v, key)?
        .as_u64()
        .ok_or_else(|| DecodeError(format!("`{key}` is not an integer")))
}
fn f64s<const N: usize>(v: &serde_json::Value) -> Result<[f64; N], DecodeError> {
    let a = v
        .as_array()
        .ok_or_else(|| DecodeError("not an array".into()))?;
    let mut out = [0.0; N];
    if a.len() != N {
        return Err(DecodeError(format!("expected {N} numbers")));
    }
    for (o, x) in out.iter_mut().zip(a) {
        // NaN and ±inf are written as null by serde_json; read them back as NaN.
        *o = x.as_f64().unwrap_or(f64::NAN);
    }
    Ok(out)
}

/// Rebuilds a `StripeSample` from its meta JSON and point cloud.
pub fn decode_stripe(meta: &[u8], cloud: &[u8]) -> Result<StripeSample, DecodeError> {
    use foxglove::Decode;
    let m: serde_json::Value =
        serde_json::from_slice(meta).map_err(|e| DecodeError(e.to_string()))?;
    let cloud = PointCloud::decode(cloud).map_err(|e| DecodeError(e.to_string()))?;
    let mut s = StripeSample::default();
    s.header.seq = u64_of(&m, "seq")?;
    s.header.stamp_ns = u64_of(&m, "stamp_ns")?;
    s.header.sim_time_ns = u64_of(&m, "sim_time_ns")?;
    s.header.layout_version = u64_of(&m, "layout_version")? as u32;
    s.sheet_count = u64_of(&m, "sheet_count")? as u32;
    let counts = field(&m, "point_counts")?
        .as_array()
        .ok_or_else(|| DecodeError("point_counts".into()))?;
    for (i, c) in counts.iter().enumerate().take(MAX_SHEETS) {
        s.sheets[i].sheet_id = i as u32;
        s.sheets[i].point_count = c.as_u64().unwrap_or(0) as u32;
    }
    let mut filled = [0usize; MAX_SHEETS];
    for chunk in cloud.data.chunks_exact(POINT_STRIDE) {
        let sheet = chunk[12] as usize;
        if sheet >= MAX_SHEETS || filled[sheet] >= MAX_POINTS {
            return Err(DecodeError("point cloud does not match its meta".into()));
        }
        let f4 = |o: usize| f32::from_le_bytes(chunk[o..o + 4].try_into().unwrap_or([0; 4]));
        s.sheets[sheet].points[filled[sheet]] = StripePoint {
            u: f4(0),
            v: f4(4),
            intensity: f4(8),
            flags: 0,
        };
        filled[sheet] += 1;
    }
    Ok(s)
}

/// Rebuilds a `RobotState` from its JSON.
pub fn decode_robot(bytes: &[u8]) -> Result<RobotState, DecodeError> {
    let v: serde_json::Value =
        serde_json::from_slice(bytes).map_err(|e| DecodeError(e.to_string()))?;
    let mut r = RobotState::default();
    r.header.seq = u64_of(&v, "seq")?;
    r.header.stamp_ns = u64_of(&v, "stamp_ns")?;
    r.header.sim_time_ns = u64_of(&v, "sim_time_ns")?;
    r.header.layout_version = v
        .get("layout_version")
        .and_then(serde_json::Value::as_u64)
        .unwrap_or(u64::from(LAYOUT_VERSION)) as u32;
    r.camera_in_world.position_m = f64s(field(&v, "position")?)?;
    r.camera_in_world.orientation_wxyz = f64s(field(&v, "orientation")?)?;
    let twist = field(&v, "twist")?;
    r.twist_in_camera.linear_m_s = f64s(field(twist, "linear")?)?;
    r.twist_in_camera.angular_rad_s = f64s(field(twist, "angular")?)?;
    r.applied_command_seq = u64_of(&v, "applied_command_seq")?;
    Ok(r)
}

/// The parts of a recorded command replay compares.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecordedCommand {
    /// The command's seq.
    pub seq: u64,
    /// The stripe sample it answered.
    pub source_seq: u64,
    /// The robot state paired with it.
    pub source_robot_seq: u64,
    /// v.
    pub v: [f64; 3],
    /// ω.
    pub w: [f64; 3],
    /// Halt flag.
    pub halt: bool,
    /// A safety rule replaced the servo's output.
    pub safety_override: bool,
    /// The daemon's `ServoState` after the tick (u32).
    pub state: u32,
}

/// Reads a recorded command.
pub fn decode_command(bytes: &[u8]) -> Result<RecordedCommand, DecodeError> {
    let v: serde_json::Value =
        serde_json::from_slice(bytes).map_err(|e| DecodeError(e.to_string()))?;
    Ok(RecordedCommand {
        seq: u64_of(&v, "seq")?,
        source_seq: u64_of(&v, "source_seq")?,
        source_robot_seq: u64_of(&v, "source_robot_seq")?,
        v: f64s(field(&v, "v")?)?,
        w: f64s(field(&v, "w")?)?,
        halt: field(&v, "halt")?.as_bool().unwrap_or(true),
        safety_override: v
            .get("safety_override")
            .and_then(serde_json::Value::as_bool)
            .unwrap_or(false),
        state: v
            .get("state")
            .and_then(serde_json::Value::as_u64)
            .and_then(|s| u32::try_from(s).ok())
            .unwrap_or(0),
    })
}

/// Whether a command's flags say halt (for symmetry with the decoder).
#[must_use]
pub const fn halt_flag(c: &TwistCommand) -> bool {
    c.flags & COMMAND_HALT != 0
}

/// `/servo/control`: one control request reachd's loop applied, its answer
/// and the tick it was applied at (reach-rec writes it, `reach replay`
/// applies it again). The jsonschema of [`control_json`].
pub const CONTROL_SCHEMA: &str = r#"{"type":"object","title":"reach.ControlRecord","properties":{
"t":{"type":"number"},"seq":{"type":"integer"},"stamp_ns":{"type":"integer"},
"tick":{"type":"integer"},"sensor_live":{"type":"boolean"},
"request":{"type":"object","properties":{"kind":{"type":"string"},"kind_code":{"type":"integer"},
"layout_version":{"type":"integer"},"use_current_goal":{"type":"boolean"},
"goal":{"type":"object","properties":{"distance_m":{"type":"number"},"tau":{"type":"number"},
"sheet_count":{"type":"integer"},"features":{"type":"array","items":{"type":"number"}}}}}},
"accepted":{"type":"boolean"},"refusal":{"type":"integer"},"refusal_reason":{"type":"string"},
"armed":{"type":"boolean"},
"goal":{"type":"object","properties":{"distance_m":{"type":"number"},"tau":{"type":"number"},
"sheet_count":{"type":"integer"},"features":{"type":"array","items":{"type":"number"}}}}}}"#;

/// `/servo/control` JSON (schema [`CONTROL_SCHEMA`]): sim time, tick, the
/// request's kind and parameters, accepted or refused with the reason, and
/// the goal held after it. Numbers are written exactly (replay reads them).
#[must_use]
pub fn control_json(r: &ipc_types::ControlRecord) -> Vec<u8> {
    // Every feature slot, used or not: replay rebuilds the request exactly.
    let goal = |g: &ipc_types::Goal| {
        json!({"distance_m": g.distance_m, "tau": g.tau, "sheet_count": g.sheet_count,
               "features": g.features})
    };
    let (q, a) = (&r.request, &r.response);
    let kind = match ipc_types::ControlKind::from_u32(q.kind) {
        Some(ipc_types::ControlKind::Arm) => "arm",
        Some(ipc_types::ControlKind::Disarm) => "disarm",
        Some(ipc_types::ControlKind::Teach) => "teach",
        Some(ipc_types::ControlKind::GetStatus) => "status",
        None => "unknown",
    };
    serde_json::to_vec(&json!({
        "t": r.header.sim_time_ns as f64 * 1e-9, "seq": r.header.seq,
        "stamp_ns": r.header.stamp_ns, "tick": r.tick, "sensor_live": r.sensor_live != 0,
        "request": {"kind": kind, "kind_code": q.kind, "layout_version": q.layout_version,
                    "use_current_goal": q.use_current_goal != 0, "goal": goal(&q.goal)},
        "accepted": a.accepted != 0, "refusal": a.refusal,
        "refusal_reason": ipc_types::refusal::text(a.refusal), "armed": a.armed != 0,
        "goal": goal(&a.goal),
    }))
    .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every field a channel writes is in its published schema, with the
    /// schema's JSON type (a viewer plots what the schema offers).
    #[test]
    fn every_json_message_matches_its_published_schema() {
        let mut stripe = Box::<StripeSample>::default();
        stripe.sheet_count = 2;
        let mut status = ServoStatus {
            sheet_count: 2,
            ..ServoStatus::default()
        };
        status.cond = 3.0;
        let encoded = [
            (TRUTH, truth_json(&ipc_types::SimTruth::default())),
            (STATUS, status_json(&status)),
            (COMMAND, command_json(&TwistCommand::default())),
            (ROBOT, robot_json(&RobotState::default())),
            (STRIPE_META, stripe_meta_json(&stripe)),
        ];
        for (channel, bytes) in encoded {
            let schema: serde_json::Value = serde_json::from_str(&channel.jsonschema()).unwrap();
            let props = schema["properties"].as_object().unwrap();
            let msg: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
            for (key, value) in msg.as_object().unwrap() {
                let ty =
                    props.get(key).unwrap_or_else(|| {
                        panic!("{}: `{key}` is not in the schema", channel.topic)
                    })["type"]
                        .as_str()
                        .unwrap();
                let ok = match ty {
                    "number" => value.is_number(),
                    "integer" => value.is_u64() || value.is_i64(),
                    "string" => value.is_string(),
                    "boolean" => value.is_boolean(),
                    "array" => value.is_array(),
                    "object" => value.is_object(),
                    _ => false,
                };
                assert!(ok, "{}: `{key}` = {value} is not a {ty}", channel.topic);
            }
        }
    }
}
