//! The ROS 2 messages reach-ros speaks, as plain serde structs in the field
//! order of their `.msg` / `.srv` definitions: CDR encodes a struct as its
//! fields in order, so the order is the wire format. Each type's DDS name
//! follows the ROS 2 convention `package::msg::dds_::Name_`, which
//! ros2-client derives from the package and the name given here.

use serde::{Deserialize, Serialize};

/// `(package, name)` of a ROS 2 message or service type.
pub type TypeName = (&'static str, &'static str);

/// `builtin_interfaces/msg/Time`: ROS time, seconds and nanoseconds since the
/// Unix epoch (CLOCK_REALTIME unless `use_sim_time`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Time {
    /// Whole seconds.
    pub sec: i32,
    /// Nanoseconds, 0 ≤ nanosec < 1e9.
    pub nanosec: u32,
}

impl Time {
    /// From nanoseconds since the epoch (clamped to what the type holds).
    #[must_use]
    pub fn from_ns(ns: i64) -> Self {
        let ns = ns.max(0);
        let sec = (ns / 1_000_000_000).min(i64::from(i32::MAX));
        Self {
            sec: sec as i32,
            nanosec: (ns % 1_000_000_000) as u32,
        }
    }

    /// Nanoseconds since the epoch.
    #[must_use]
    pub fn to_ns(self) -> i64 {
        i64::from(self.sec) * 1_000_000_000 + i64::from(self.nanosec)
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Header {
    /// When the data was true.
    pub stamp: Time,
    /// The frame the data is expressed in.
    pub frame_id: String,
}

/// `geometry_msgs/msg/Vector3`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Vector3 {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
}

impl From<[f64; 3]> for Vector3 {
    fn from(v: [f64; 3]) -> Self {
        Self {
            x: v[0],
            y: v[1],
            z: v[2],
        }
    }
}

impl From<Vector3> for [f64; 3] {
    fn from(v: Vector3) -> Self {
        [v.x, v.y, v.z]
    }
}

/// `geometry_msgs/msg/Quaternion` (x, y, z, w: scalar last, as ROS orders it).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
    /// w.
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Self {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

/// `geometry_msgs/msg/Twist`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Twist {
    /// m/s.
    pub linear: Vector3,
    /// rad/s.
    pub angular: Vector3,
}

/// `geometry_msgs/msg/TwistStamped`: MoveIt Servo's twist input.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TwistStamped {
    /// Stamp (ROS time) and the frame the twist is expressed in.
    pub header: Header,
    /// The twist.
    pub twist: Twist,
}

impl ros2_client::Message for TwistStamped {}

/// The type name of [`TwistStamped`].
pub const TWIST_STAMPED: TypeName = ("geometry_msgs", "TwistStamped");

/// `geometry_msgs/msg/Transform`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Transform {
    /// The child frame's origin in the parent frame, metres.
    pub translation: Vector3,
    /// The child frame's orientation in the parent frame.
    pub rotation: Quaternion,
}

/// `geometry_msgs/msg/TransformStamped`: `header.frame_id` is the parent,
/// `child_frame_id` the child.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TransformStamped {
    /// Stamp and parent frame.
    pub header: Header,
    /// The child frame.
    pub child_frame_id: String,
    /// Child in parent.
    pub transform: Transform,
}

/// `tf2_msgs/msg/TFMessage`, on `/tf` and `/tf_static`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TfMessage {
    /// The transforms.
    pub transforms: Vec<TransformStamped>,
}

impl ros2_client::Message for TfMessage {}

/// The type name of [`TfMessage`].
pub const TF_MESSAGE: TypeName = ("tf2_msgs", "TFMessage");

/// `std_srvs/srv/Trigger` request: empty. An empty IDL struct is not
/// allowed, so the ROS 2 IDL generator gives it one `uint8` placeholder,
/// which is what goes on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct TriggerRequest {
    /// Always 0; present only because an IDL struct needs a member.
    pub structure_needs_at_least_one_member: u8,
}

impl ros2_client::Message for TriggerRequest {}

/// `std_srvs/srv/Trigger` response.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct TriggerResponse {
    /// Whether reachd accepted the request.
    pub success: bool,
    /// reachd's answer, or why there is none.
    pub message: String,
}

impl ros2_client::Message for TriggerResponse {}

/// The type name of the Trigger service.
pub const TRIGGER: TypeName = ("std_srvs", "Trigger");

/// `moveit_msgs/srv/ServoCommandType` request: the command type MoveIt
/// Servo is to accept (its constants: JOINT_JOG 0, TWIST 1, POSE 2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct ServoCommandTypeRequest {
    /// One of the constants below.
    pub command_type: i8,
}

impl ServoCommandTypeRequest {
    /// `TWIST`: `geometry_msgs/TwistStamped` on `~/delta_twist_cmds`.
    pub const TWIST: i8 = 1;
}

impl ros2_client::Message for ServoCommandTypeRequest {}

/// `moveit_msgs/srv/ServoCommandType` response.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct ServoCommandTypeResponse {
    /// Whether Servo switched.
    pub success: bool,
}

impl ros2_client::Message for ServoCommandTypeResponse {}

/// The type name of Servo's `~/switch_command_type`.
pub const SERVO_COMMAND_TYPE: TypeName = ("moveit_msgs", "ServoCommandType");

/// `std_srvs/srv/SetBool` request (Servo's `~/pause_servo`: true pauses).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct SetBoolRequest {
    /// The value to set.
    pub data: bool,
}

impl ros2_client::Message for SetBoolRequest {}

/// `std_srvs/srv/SetBool` response.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct SetBoolResponse {
    /// Whether the server did it.
    pub success: bool,
    /// The server's word on it.
    pub message: String,
}

impl ros2_client::Message for SetBoolResponse {}

/// The type name of `std_srvs/srv/SetBool`.
pub const SET_BOOL: TypeName = ("std_srvs", "SetBool");

/// `diagnostic_msgs/msg/KeyValue`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct KeyValue {
    /// The name.
    pub key: String,
    /// The value, as text.
    pub value: String,
}

/// `diagnostic_msgs/msg/DiagnosticStatus`: reach's status on `/reach/status`.
/// A type every ROS 2 install carries (common_interfaces), so `ros2 topic
/// echo /reach/status` works without building a reach package. The fields
/// reach fills are documented in the README ("On a ROS 2 cell").
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct DiagnosticStatus {
    /// 0 OK, 1 WARN, 2 ERROR, 3 STALE (the DiagnosticStatus constants).
    pub level: u8,
    /// The component: the ROS node's name.
    pub name: String,
    /// reachd's state name (or why there is none).
    pub message: String,
    /// The iceoryx2 namespace of the cell.
    pub hardware_id: String,
    /// Everything else, key by key.
    pub values: Vec<KeyValue>,
}

impl ros2_client::Message for DiagnosticStatus {}

/// The type name of [`DiagnosticStatus`].
pub const DIAGNOSTIC_STATUS: TypeName = ("diagnostic_msgs", "DiagnosticStatus");

/// DiagnosticStatus levels.
pub mod level {
    /// OK.
    pub const OK: u8 = 0;
    /// WARN.
    pub const WARN: u8 = 1;
    /// ERROR.
    pub const ERROR: u8 = 2;
    /// STALE: no status from reachd.
    pub const STALE: u8 = 3;
}
