//! The JSON documents of the plotted streams: each MCAP channel of
//! reach-rec (architecture.md, reach-rec channels) and each Zenoh telemetry
//! stream of reach-bridge (`reach/{cell}/{stream}`) carries one of these.
//!
//! A document is one struct: serde writes (and, for what replay reads back,
//! reads) it, and schemars derives the JSON Schema Foxglove reads to offer
//! the fields for plotting from the same struct, so the two cannot disagree.
//! Non-finite numbers are written as `null` (serde_json's rule) and read
//! back as NaN.

use ipc_types::{
    COMMAND_SAFETY_OVERRIDE, COMMAND_VALID, Counters as WireCounters, FaceMotionStatus,
    LAYOUT_VERSION, LoopTiming, MAX_SHEETS, RobotState, ServoState, ServoStatus, SimTruth,
    StripeSample, TwistCommand,
};
use schemars::{JsonSchema, Schema};
use serde::{Deserialize, Deserializer, Serialize};

/// Seconds of a nanosecond count.
#[must_use]
pub fn seconds(ns: u64) -> f64 {
    ns as f64 * 1e-9
}

/// One JSON channel: its MCAP topic (and Zenoh stream), the schema's name,
/// and the document type the schema is derived from.
#[derive(Debug, Clone, Copy)]
pub struct JsonChannel {
    /// MCAP topic.
    pub topic: &'static str,
    /// Schema name (the schema's `title`).
    pub schema: &'static str,
    derive: fn() -> Schema,
}

fn schema_of<T: JsonSchema>() -> Schema {
    // Subschemas inline (no `$ref`): a viewer reads each channel's schema
    // on its own.
    let settings = schemars::generate::SchemaSettings::draft07().with(|s| {
        s.inline_subschemas = true;
    });
    settings.into_generator().into_root_schema_for::<T>()
}

impl JsonChannel {
    const fn of<T: JsonSchema>(topic: &'static str, schema: &'static str) -> Self {
        Self {
            topic,
            schema,
            derive: schema_of::<T>,
        }
    }

    /// The JSON Schema of the channel's documents, titled with its name.
    #[must_use]
    pub fn json_schema(&self) -> serde_json::Value {
        let mut schema = (self.derive)();
        schema.insert("title".into(), self.schema.into());
        schema.to_value()
    }

    /// [`Self::json_schema`] as text, as MCAP stores it.
    #[must_use]
    pub fn jsonschema(&self) -> String {
        self.json_schema().to_string()
    }
}

/// `/sim/truth`: the emulator's ground truth.
pub const TRUTH: JsonChannel = JsonChannel::of::<Truth>("/sim/truth", "reach.SimTruth");
/// `/servo/status`: reachd's status each tick.
pub const STATUS: JsonChannel = JsonChannel::of::<Status>("/servo/status", "reach.ServoStatus");
/// `/servo/command`: reachd's command each tick.
pub const COMMAND: JsonChannel = JsonChannel::of::<Command>("/servo/command", "reach.TwistCommand");
/// `/robot/state`: the robot's state.
pub const ROBOT: JsonChannel = JsonChannel::of::<Robot>("/robot/state", "reach.RobotState");
/// `/sensor/stripe_meta`: the profile's header, sheet and point counts.
pub const STRIPE_META: JsonChannel =
    JsonChannel::of::<StripeMeta>("/sensor/stripe_meta", "reach.StripeSampleHeader");

/// `/servo/control`: each control request reachd's loop applied, with its
/// answer and the tick it was applied at (`reach replay` applies it again).
pub const CONTROL: JsonChannel =
    JsonChannel::of::<ControlLog>("/servo/control", "reach.ControlRecord");

/// Every JSON channel.
pub const JSON_CHANNELS: [JsonChannel; 6] = [TRUTH, STATUS, COMMAND, ROBOT, STRIPE_META, CONTROL];

/// A document as bytes (serde_json cannot fail on these types: string
/// keys, no maps of other keys).
fn to_bytes(doc: &impl Serialize) -> Vec<u8> {
    serde_json::to_vec(doc).unwrap_or_default()
}

/// The first `2 × sheets` features, never past the array.
fn features(values: &[f64], sheets: u32) -> Vec<f64> {
    values[..(2 * sheets as usize).min(values.len())].to_vec()
}

fn norm(v: &[f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// A number as written (`null` for a non-finite one), read back as NaN.
fn number_or_nan<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// Numbers as written, each `null` read back as NaN.
fn numbers_or_nan<'de, D: Deserializer<'de>, const N: usize>(d: D) -> Result<[f64; N], D::Error> {
    let v = Vec::<Option<f64>>::deserialize(d)?;
    if v.len() != N {
        return Err(serde::de::Error::invalid_length(
            v.len(),
            &format!("{N} numbers").as_str(),
        ));
    }
    let mut out = [f64::NAN; N];
    for (o, x) in out.iter_mut().zip(v) {
        *o = x.unwrap_or(f64::NAN);
    }
    Ok(out)
}

const fn current_layout() -> u32 {
    LAYOUT_VERSION
}

/// `/sim/truth`.
#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
pub struct Truth {
    /// Sim time, s.
    pub t: f64,
    /// Frame number (the matching stripe sample's seq).
    pub seq: u64,
    /// True camera position in the world, m.
    pub position: [f64; 3],
    /// True camera orientation in the world (w, x, y, z).
    pub orientation: [f64; 4],
    /// True τ = r / r*.
    pub tau: f64,
    /// True θ of the first sheet, rad.
    pub theta: f64,
    /// True ρ of the first sheet, px.
    pub rho: f64,
    /// True (θ, ρ) per sheet.
    pub features: Vec<f64>,
    /// Goal (θ*, ρ*) per sheet.
    pub features_goal: Vec<f64>,
    /// Grasping face normal, camera frame.
    pub normal: [f64; 3],
    /// Grasping face distance, m.
    pub distance_m: f64,
    /// The goal camera position, fixed to the object (it moves with a
    /// moving object), m.
    pub goal_position: [f64; 3],
    /// The goal camera orientation (w, x, y, z).
    pub goal_orientation: [f64; 4],
    /// The object's velocity at the goal camera centre, world frame, m/s.
    pub object_velocity: [f64; 3],
    /// The object's angular velocity, world frame, rad/s.
    pub object_angular_velocity: [f64; 3],
    /// The lines' crossing less the grasping face's centre, in its plane,
    /// world frame, m (`null` when a line misses the face's plane).
    pub centre_offset: [Option<f64>; 3],
}

impl From<&SimTruth> for Truth {
    fn from(t: &SimTruth) -> Self {
        Self {
            t: seconds(t.header.sim_time_ns),
            seq: t.header.seq,
            position: t.camera_in_world.position_m,
            orientation: t.camera_in_world.orientation_wxyz,
            tau: t.tau,
            theta: t.features[0],
            rho: t.features[1],
            features: features(&t.features, t.sheet_count),
            features_goal: features(&t.features_goal, t.sheet_count),
            normal: t.normal_in_camera,
            distance_m: t.distance_m,
            goal_position: t.goal_in_world.position_m,
            goal_orientation: t.goal_in_world.orientation_wxyz,
            object_velocity: t.object_velocity.linear_m_s,
            object_angular_velocity: t.object_velocity.angular_rad_s,
            centre_offset: t.centre_offset_m.map(|v| v.is_finite().then_some(v)),
        }
    }
}

/// The status counters: the daemon's own, one field per cause under its
/// own name, and the sum of the rejected samples.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, JsonSchema)]
pub struct Counters {
    /// All rejected stripe samples.
    pub rejected: u64,
    /// Every counter of the daemon's status.
    #[serde(flatten)]
    pub each: WireCounters,
}

impl From<&WireCounters> for Counters {
    fn from(c: &WireCounters) -> Self {
        Self {
            rejected: c.rejected_samples(),
            each: *c,
        }
    }
}

/// `/servo/status`.
#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
pub struct Status {
    /// Sim time of the sample used, s.
    pub t: f64,
    /// Status seq.
    pub seq: u64,
    /// CLOCK_MONOTONIC at publish, ns.
    pub stamp_ns: u64,
    /// The daemon's state by name.
    pub state: String,
    /// The daemon's state as its wire code.
    pub state_code: u32,
    /// Measured τ.
    pub tau: f64,
    /// Measured θ of the first sheet, rad.
    pub theta: f64,
    /// Measured ρ of the first sheet, px.
    pub rho: f64,
    /// τ*.
    pub tau_goal: f64,
    /// θ* of the first sheet.
    pub theta_goal: f64,
    /// ρ* of the first sheet.
    pub rho_goal: f64,
    /// Measured (θ, ρ) per sheet.
    pub features: Vec<f64>,
    /// Goal (θ*, ρ*) per sheet.
    pub features_goal: Vec<f64>,
    /// Commanded linear velocity, camera frame, m/s.
    pub v: [f64; 3],
    /// Commanded angular velocity, camera frame, rad/s.
    pub w: [f64; 3],
    /// |v|.
    pub v_norm: f64,
    /// |ω|.
    pub w_norm: f64,
    /// Estimated face normal, camera frame.
    pub normal: [f64; 3],
    /// Estimated face normal, world frame.
    pub normal_world: [f64; 3],
    /// How well the normal is observed (λ₂/λ₃).
    pub observability: f64,
    /// Estimated face distance, m.
    pub distance_m: f64,
    /// Intrinsics in use (α_u, α_v, u0, v0).
    pub intrinsics: [f64; 4],
    /// One-sigma uncertainty of each intrinsic.
    pub intrinsics_std: [f64; 4],
    /// Condition number of the control Jacobian (-1 when not finite).
    pub cond: f64,
    /// The loop's timing (`step_ns`, `late_ns`, the work figures), as its
    /// own fields.
    #[serde(flatten)]
    pub timing: LoopTiming,
    /// The safety counters.
    pub counters: Counters,
    /// The face's estimated motion and the feed-forward (docs/moving.md).
    pub face_motion: FaceMotionStatus,
}

impl From<&ServoStatus> for Status {
    fn from(s: &ServoStatus) -> Self {
        let twist = &s.twist_in_camera;
        Self {
            t: seconds(s.header.sim_time_ns),
            seq: s.header.seq,
            stamp_ns: s.header.stamp_ns,
            state: ServoState::from_u32(s.state).name().to_string(),
            state_code: s.state,
            tau: s.tau,
            theta: s.features[0],
            rho: s.features[1],
            tau_goal: s.tau_goal,
            theta_goal: s.features_goal[0],
            rho_goal: s.features_goal[1],
            features: features(&s.features, s.sheet_count),
            features_goal: features(&s.features_goal, s.sheet_count),
            v: twist.linear_m_s,
            w: twist.angular_rad_s,
            v_norm: norm(&twist.linear_m_s),
            w_norm: norm(&twist.angular_rad_s),
            normal: s.normal_in_camera,
            normal_world: s.normal_in_world,
            observability: s.observability,
            distance_m: s.distance_m,
            intrinsics: s.intrinsics,
            intrinsics_std: s.intrinsics_std,
            cond: if s.cond.is_finite() { s.cond } else { -1.0 },
            timing: s.timing,
            counters: Counters::from(&s.counters),
            face_motion: s.face_motion,
        }
    }
}

/// `/servo/command`; replay reads it back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Command {
    /// Sim time of the sample answered, s.
    pub t: f64,
    /// Command seq.
    pub seq: u64,
    /// CLOCK_MONOTONIC at publish, ns.
    pub stamp_ns: u64,
    /// The stripe sample it answers.
    pub source_seq: u64,
    /// That sample's stamp, ns.
    pub source_stamp_ns: u64,
    /// The robot state paired with that sample.
    pub source_robot_seq: u64,
    /// Linear velocity, camera frame, m/s.
    #[serde(deserialize_with = "numbers_or_nan")]
    pub v: [f64; 3],
    /// Angular velocity, camera frame, rad/s.
    #[serde(deserialize_with = "numbers_or_nan")]
    pub w: [f64; 3],
    /// The halt flag.
    pub halt: bool,
    /// The twist is a valid control output.
    #[serde(default)]
    pub valid: bool,
    /// A safety rule replaced the servo's output.
    #[serde(default)]
    pub safety_override: bool,
    /// The daemon's state after the tick (wire code).
    #[serde(default)]
    pub state: u32,
}

impl From<&TwistCommand> for Command {
    fn from(c: &TwistCommand) -> Self {
        Self {
            t: seconds(c.header.sim_time_ns),
            seq: c.header.seq,
            stamp_ns: c.header.stamp_ns,
            source_seq: c.source_seq,
            source_stamp_ns: c.source_stamp_ns,
            source_robot_seq: c.source_robot_seq,
            v: c.twist_in_camera.linear_m_s,
            w: c.twist_in_camera.angular_rad_s,
            halt: c.is_halt(),
            valid: c.flags & COMMAND_VALID != 0,
            safety_override: c.flags & COMMAND_SAFETY_OVERRIDE != 0,
            state: c.state,
        }
    }
}

/// A twist, camera frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Twist {
    /// m/s.
    #[serde(deserialize_with = "numbers_or_nan")]
    pub linear: [f64; 3],
    /// rad/s.
    #[serde(deserialize_with = "numbers_or_nan")]
    pub angular: [f64; 3],
}

/// `/robot/state`; replay reads it back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Robot {
    /// Sim time of the reading, s.
    #[serde(deserialize_with = "number_or_nan")]
    pub t: f64,
    /// Robot state seq.
    pub seq: u64,
    /// CLOCK_MONOTONIC of the reading, ns.
    pub stamp_ns: u64,
    /// Sim time of the reading, ns.
    pub sim_time_ns: u64,
    /// The writer's layout version (absent in old recordings: this one's).
    #[serde(default = "current_layout")]
    pub layout_version: u32,
    /// Camera position in the world, m.
    #[serde(deserialize_with = "numbers_or_nan")]
    pub position: [f64; 3],
    /// Camera orientation in the world (w, x, y, z).
    #[serde(deserialize_with = "numbers_or_nan")]
    pub orientation: [f64; 4],
    /// The twist the robot executes.
    pub twist: Twist,
    /// The last command the robot applied.
    pub applied_command_seq: u64,
}

impl From<&RobotState> for Robot {
    fn from(r: &RobotState) -> Self {
        Self {
            t: seconds(r.header.sim_time_ns),
            seq: r.header.seq,
            stamp_ns: r.header.stamp_ns,
            sim_time_ns: r.header.sim_time_ns,
            layout_version: r.header.layout_version,
            position: r.camera_in_world.position_m,
            orientation: r.camera_in_world.orientation_wxyz,
            twist: Twist {
                linear: r.twist_in_camera.linear_m_s,
                angular: r.twist_in_camera.angular_rad_s,
            },
            applied_command_seq: r.applied_command_seq,
        }
    }
}

impl Robot {
    /// The robot state this document describes.
    #[must_use]
    pub fn to_state(&self) -> RobotState {
        let mut r = RobotState::default();
        r.header.seq = self.seq;
        r.header.stamp_ns = self.stamp_ns;
        r.header.sim_time_ns = self.sim_time_ns;
        r.header.layout_version = self.layout_version;
        r.camera_in_world.position_m = self.position;
        r.camera_in_world.orientation_wxyz = self.orientation;
        r.twist_in_camera.linear_m_s = self.twist.linear;
        r.twist_in_camera.angular_rad_s = self.twist.angular;
        r.applied_command_seq = self.applied_command_seq;
        r
    }
}

/// `/sensor/stripe_meta`: a stripe sample's header and counts (the points
/// are in the `/sensor/stripe` point cloud); replay reads it back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct StripeMeta {
    /// Sim time of the exposure, s.
    #[serde(deserialize_with = "number_or_nan")]
    pub t: f64,
    /// Frame number.
    pub seq: u64,
    /// CLOCK_MONOTONIC when the sample left the sensor, ns.
    pub stamp_ns: u64,
    /// Sim time of the exposure, ns.
    pub sim_time_ns: u64,
    /// The writer's layout version.
    pub layout_version: u32,
    /// Sheets present.
    pub sheet_count: u32,
    /// Points per profile, one per profile slot.
    pub point_counts: Vec<u32>,
}

impl From<&StripeSample> for StripeMeta {
    fn from(s: &StripeSample) -> Self {
        Self {
            t: seconds(s.header.sim_time_ns),
            seq: s.header.seq,
            stamp_ns: s.header.stamp_ns,
            sim_time_ns: s.header.sim_time_ns,
            layout_version: s.header.layout_version,
            sheet_count: s.sheet_count,
            point_counts: s
                .sheets
                .iter()
                .take(MAX_SHEETS)
                .map(|p| p.point_count)
                .collect(),
        }
    }
}

/// `/sim/truth` JSON.
#[must_use]
pub fn truth_json(t: &SimTruth) -> Vec<u8> {
    to_bytes(&Truth::from(t))
}

/// `/servo/status` JSON.
#[must_use]
pub fn status_json(s: &ServoStatus) -> Vec<u8> {
    to_bytes(&Status::from(s))
}

/// `/servo/command` JSON.
#[must_use]
pub fn command_json(c: &TwistCommand) -> Vec<u8> {
    to_bytes(&Command::from(c))
}

/// `/robot/state` JSON.
#[must_use]
pub fn robot_json(r: &RobotState) -> Vec<u8> {
    to_bytes(&Robot::from(r))
}

/// `/sensor/stripe_meta` JSON.
#[must_use]
pub fn stripe_meta_json(s: &StripeSample) -> Vec<u8> {
    to_bytes(&StripeMeta::from(s))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn type_matches(value: &serde_json::Value, ty: &str) -> bool {
        match ty {
            "number" => value.is_number(),
            "integer" => value.is_u64() || value.is_i64(),
            "string" => value.is_string(),
            "boolean" => value.is_boolean(),
            "array" => value.is_array(),
            "object" => value.is_object(),
            _ => false,
        }
    }

    /// Every field a document holds is in its channel's schema with the
    /// schema's JSON type, recursively, and every property the schema lists
    /// is in the document (a viewer plots what the schema offers).
    fn check(path: &str, schema: &serde_json::Value, value: &serde_json::Value) {
        let ty = schema["type"]
            .as_str()
            .unwrap_or_else(|| panic!("{path}: no type"));
        assert!(type_matches(value, ty), "{path}: {value} is not a {ty}");
        if ty == "object" {
            let props = schema["properties"].as_object().expect("properties");
            let fields = value.as_object().unwrap();
            assert_eq!(
                props.keys().collect::<Vec<_>>().len(),
                fields.len(),
                "{path}: schema and document list other fields"
            );
            for (key, v) in fields {
                let sub = props
                    .get(key)
                    .unwrap_or_else(|| panic!("{path}: `{key}` is not in the schema"));
                check(&format!("{path}.{key}"), sub, v);
            }
        }
    }

    #[test]
    fn every_document_matches_its_published_schema() {
        let mut stripe = Box::<StripeSample>::default();
        stripe.sheet_count = 2;
        let status = ServoStatus {
            sheet_count: 2,
            cond: 3.0,
            ..ServoStatus::default()
        };
        let encoded = [
            (TRUTH, truth_json(&SimTruth::default())),
            (STATUS, status_json(&status)),
            (COMMAND, command_json(&TwistCommand::default())),
            (ROBOT, robot_json(&RobotState::default())),
            (STRIPE_META, stripe_meta_json(&stripe)),
        ];
        for (channel, bytes) in encoded {
            let schema: serde_json::Value = serde_json::from_str(&channel.jsonschema()).unwrap();
            assert_eq!(schema["title"], channel.schema);
            assert!(
                !channel.jsonschema().contains("$ref"),
                "{}: a schema a viewer reads alone",
                channel.topic
            );
            let doc: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
            check(channel.topic, &schema, &doc);
        }
    }

    /// The field names Foxglove's layout and architecture.md name, spelled
    /// out by hand (a renamed field fails here, not in a viewer).
    #[test]
    fn the_documented_fields_are_written() {
        let status: serde_json::Value =
            serde_json::from_slice(&status_json(&ServoStatus::default())).unwrap();
        for key in [
            "t", "seq", "state", "tau", "theta", "rho", "v_norm", "w_norm", "cond", "counters",
        ] {
            assert!(status.get(key).is_some(), "status lacks `{key}`");
        }
        assert_eq!(status["state"], "Starting");
        assert_eq!(status["cond"], 0.0);
        let robot: serde_json::Value =
            serde_json::from_slice(&robot_json(&RobotState::default())).unwrap();
        assert!(robot["twist"]["linear"].is_array() && robot["twist"]["angular"].is_array());
    }

    #[test]
    fn non_finite_numbers_come_back_as_nan() {
        let mut r = RobotState::default();
        r.header.seq = 7;
        r.camera_in_world.position_m = [1.0, f64::NAN, f64::INFINITY];
        r.twist_in_camera.angular_rad_s = [0.5, -0.25, f64::NAN];
        let back: Robot = serde_json::from_slice(&robot_json(&r)).unwrap();
        let state = back.to_state();
        assert_eq!(state.header.seq, 7);
        assert_eq!(state.camera_in_world.position_m[0], 1.0);
        assert!(state.camera_in_world.position_m[1].is_nan());
        assert!(state.camera_in_world.position_m[2].is_nan());
        assert_eq!(&state.twist_in_camera.angular_rad_s[..2], &[0.5, -0.25]);
        assert!(state.twist_in_camera.angular_rad_s[2].is_nan());
    }

    #[test]
    fn a_status_of_a_bad_sheet_count_does_not_read_past_its_features() {
        let status = ServoStatus {
            sheet_count: 9,
            ..ServoStatus::default()
        };
        let doc: serde_json::Value = serde_json::from_slice(&status_json(&status)).unwrap();
        assert_eq!(
            doc["features"].as_array().unwrap().len(),
            ipc_types::MAX_FEATURES
        );
    }
}

/// A goal as `/servo/control` writes it: every feature slot, used or not,
/// so that replay rebuilds the request exactly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct GoalDoc {
    /// r*, m.
    #[serde(deserialize_with = "number_or_nan")]
    pub distance_m: f64,
    /// τ*.
    #[serde(deserialize_with = "number_or_nan")]
    pub tau: f64,
    /// Sheets in `features`.
    pub sheet_count: u32,
    /// (θ*, ρ*) per sheet slot, rad and px.
    #[serde(deserialize_with = "numbers_or_nan")]
    pub features: [f64; ipc_types::MAX_FEATURES],
}

impl From<&ipc_types::Goal> for GoalDoc {
    fn from(g: &ipc_types::Goal) -> Self {
        Self {
            distance_m: g.distance_m,
            tau: g.tau,
            sheet_count: g.sheet_count,
            features: g.features,
        }
    }
}

impl From<&GoalDoc> for ipc_types::Goal {
    fn from(g: &GoalDoc) -> Self {
        Self {
            distance_m: g.distance_m,
            tau: g.tau,
            sheet_count: g.sheet_count,
            reserved: 0,
            features: g.features,
        }
    }
}

/// The request of a `/servo/control` record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ControlRequestDoc {
    /// `arm`, `disarm`, `teach`, `status`, or `unknown`.
    pub kind: String,
    /// The request's kind as sent (ipc_types `ControlKind`).
    pub kind_code: u32,
    /// The sender's layout version.
    pub layout_version: u32,
    /// Arm with the goal reachd holds.
    pub use_current_goal: bool,
    /// Arm's goal.
    pub goal: GoalDoc,
}

/// `/servo/control`: sim time, tick, the request's kind and parameters,
/// accepted or refused with the reason, and the goal held after it. Numbers
/// are written exactly (replay reads them back).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ControlLog {
    /// Sim time of the last sample stepped, s.
    pub t: f64,
    /// Record number.
    pub seq: u64,
    /// CLOCK_MONOTONIC when applied, ns.
    pub stamp_ns: u64,
    /// The loop tick it was applied at.
    pub tick: u64,
    /// Whether the loop judged the sensor live (Arm's and Teach's input).
    pub sensor_live: bool,
    /// The request as received.
    pub request: ControlRequestDoc,
    /// Accepted (else refused).
    pub accepted: bool,
    /// The refusal code (0: accepted).
    pub refusal: u32,
    /// Why, in words.
    pub refusal_reason: String,
    /// Armed after it.
    pub armed: bool,
    /// The goal held after it.
    pub goal: GoalDoc,
}

const fn control_kind_name(kind: u32) -> &'static str {
    match ipc_types::ControlKind::from_u32(kind) {
        Some(ipc_types::ControlKind::Arm) => "arm",
        Some(ipc_types::ControlKind::Disarm) => "disarm",
        Some(ipc_types::ControlKind::Teach) => "teach",
        Some(ipc_types::ControlKind::GetStatus) => "status",
        Some(ipc_types::ControlKind::MoveTo) => "move_to",
        None => "unknown",
    }
}

impl From<&ipc_types::ControlRecord> for ControlLog {
    fn from(r: &ipc_types::ControlRecord) -> Self {
        let (q, a) = (&r.request, &r.response);
        Self {
            t: seconds(r.header.sim_time_ns),
            seq: r.header.seq,
            stamp_ns: r.header.stamp_ns,
            tick: r.tick,
            sensor_live: r.sensor_live != 0,
            request: ControlRequestDoc {
                kind: control_kind_name(q.kind).to_string(),
                kind_code: q.kind,
                layout_version: q.layout_version,
                use_current_goal: q.use_current_goal != 0,
                goal: GoalDoc::from(&q.goal),
            },
            accepted: a.accepted != 0,
            refusal: a.refusal,
            refusal_reason: ipc_types::refusal::text(a.refusal).to_string(),
            armed: a.armed != 0,
            goal: GoalDoc::from(&a.goal),
        }
    }
}

impl ControlLog {
    /// The record reachd published (all but the answer's status, which
    /// replay does not compare, and the sim time, which it does not need).
    #[must_use]
    pub fn record(&self) -> ipc_types::ControlRecord {
        let mut r = ipc_types::ControlRecord {
            tick: self.tick,
            sensor_live: u32::from(self.sensor_live),
            request: ipc_types::ControlRequest {
                layout_version: self.request.layout_version,
                kind: self.request.kind_code,
                use_current_goal: u32::from(self.request.use_current_goal),
                reserved: 0,
                goal: (&self.request.goal).into(),
            },
            ..ipc_types::ControlRecord::default()
        };
        r.header.seq = self.seq;
        r.header.stamp_ns = self.stamp_ns;
        r.response.accepted = u32::from(self.accepted);
        r.response.refusal = self.refusal;
        r.response.armed = u32::from(self.armed);
        r.response.goal = (&self.goal).into();
        r
    }
}

/// `/servo/control` JSON ([`CONTROL`]).
#[must_use]
pub fn control_json(r: &ipc_types::ControlRecord) -> Vec<u8> {
    to_bytes(&ControlLog::from(r))
}

/// Reads a `/servo/control` document back into the record.
pub fn decode_control(bytes: &[u8]) -> Result<ipc_types::ControlRecord, serde_json::Error> {
    serde_json::from_slice::<ControlLog>(bytes).map(|d| d.record())
}
