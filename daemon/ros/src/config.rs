//! `ros.toml` (config/ros.toml is the documented example). Every key is
//! checked; a bad one is reported with its full key, and the binary exits
//! 2. The defaults are what a stock cell needs: node `/reach` on domain 0,
//! MoveIt Servo's default input, frames `base_link`, `tool0`,
//! `camera_optical_frame`.

use reach_config::ConfigError;
use reach_wire::zenoh::ZenohSettings;
use std::path::{Path, PathBuf};

/// Where the installed config lives.
pub const SYSTEM_CONFIG: &str = "/etc/reach/ros.toml";

/// `[node]`: the ROS node.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NodeSection {
    /// The node's name (`reach` gives `/reach`).
    pub name: String,
    /// The node's ROS namespace (`/` for none).
    pub ros_namespace: String,
    /// The DDS domain (ROS_DOMAIN_ID), 0–232.
    pub domain_id: u16,
    /// How services map to DDS: `enhanced` (Fast DDS, ROS 2's default RMW),
    /// `cyclone` (rmw_cyclonedds), `basic`.
    pub service_mapping: String,
    /// The ROS 2 middleware the cell runs: `dds` (rmw_fastrtps_cpp,
    /// rmw_cyclonedds_cpp) or `zenoh` (rmw_zenoh_cpp; `[zenoh]` says where
    /// its router is).
    pub middleware: Middleware,
}

/// `node.middleware`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Middleware {
    /// DDS (RTPS over UDP), as ROS 2's default RMWs.
    Dds,
    /// rmw_zenoh's wire format over a Zenoh session.
    Zenoh,
}

impl Default for NodeSection {
    fn default() -> Self {
        Self {
            name: "reach".into(),
            ros_namespace: "/".into(),
            domain_id: 0,
            service_mapping: "enhanced".into(),
            middleware: Middleware::Dds,
        }
    }
}

/// `[topics]`: ROS topic names.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Topics {
    /// MoveIt Servo's twist input.
    pub twist: String,
    /// The dynamic transforms.
    pub tf: String,
    /// The static transforms.
    pub tf_static: String,
    /// reach's status (`diagnostic_msgs/DiagnosticStatus`).
    pub status: String,
}

impl Default for Topics {
    fn default() -> Self {
        Self {
            twist: "/servo_node/delta_twist_cmds".into(),
            tf: "/tf".into(),
            tf_static: "/tf_static".into(),
            status: "/reach/status".into(),
        }
    }
}

/// `[frames]`: the TF frames.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Frames {
    /// The robot's base: `RobotState.camera_in_world` is the camera in it.
    pub base: String,
    /// MoveIt Servo's `ee_frame`: the twist moves its origin.
    pub end_effector: String,
    /// The camera (its optical frame: reach's camera frame).
    pub camera: String,
    /// The frame of the twist's `header.frame_id` (default: the end effector).
    pub command: String,
}

impl Default for Frames {
    fn default() -> Self {
        Self {
            base: "base_link".into(),
            end_effector: "tool0".into(),
            camera: "camera_optical_frame".into(),
            command: "tool0".into(),
        }
    }
}

/// `[qos]`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Qos {
    /// KEEP_LAST depth of the twist publisher and the TF subscriptions.
    pub depth: usize,
    /// The `/tf` subscription's reliability. RELIABLE (the default, tf2's
    /// own listener's choice) matches only RELIABLE publishers and has a
    /// lost sample sent again; BEST_EFFORT matches RELIABLE and BEST_EFFORT
    /// publishers (a robot driver whose `/tf` is BEST_EFFORT) and never
    /// asks for a pose a newer one has replaced. `/tf_static` is always
    /// RELIABLE and TRANSIENT_LOCAL.
    pub tf_reliability: Reliability,
}

impl Default for Qos {
    fn default() -> Self {
        Self {
            depth: 10,
            tf_reliability: Reliability::Reliable,
        }
    }
}

/// `qos.tf_reliability`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reliability {
    /// Delivered at most once; nothing lost is sent again.
    BestEffort,
    /// Every sample acknowledged, a lost one sent again.
    Reliable,
}

/// `[timing]`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Timing {
    /// A transform path older than this publishes no robot state, seconds.
    pub tf_max_age_s: f64,
    /// A command older than this when it reaches reach-ros is not sent, s.
    pub command_max_age_s: f64,
    /// `/reach/status` at most this often, Hz.
    pub status_hz: f64,
    /// How long a service call waits for reachd, seconds.
    pub control_timeout_s: f64,
}

impl Default for Timing {
    fn default() -> Self {
        Self {
            tf_max_age_s: 0.1,
            command_max_age_s: 0.05,
            status_hz: 10.0,
            control_timeout_s: 2.0,
        }
    }
}

/// `[services]`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Services {
    /// Serve `/reach/arm`, `/reach/disarm`, `/reach/teach`.
    pub control: bool,
    /// Publish `/reach/status`.
    pub status: bool,
}

impl Default for Services {
    fn default() -> Self {
        Self {
            control: true,
            status: true,
        }
    }
}

/// `[servo]`: MoveIt Servo integration.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Servo {
    /// Call Servo's `~/switch_command_type` (TWIST) at start and keep its
    /// `~/pause_servo` in step with reachd's arming (paused on disarm,
    /// resumed on arm).
    pub integration: bool,
    /// Servo's node (for its services).
    pub node: String,
}

impl Default for Servo {
    fn default() -> Self {
        Self {
            integration: false,
            node: "/servo_node".into(),
        }
    }
}

/// `[zenoh]` (reach-bridge's keys) with rmw_zenoh's own session defaults:
/// a peer that connects to the Zenoh router on this host (`ros2 run
/// rmw_zenoh_cpp rmw_zenohd`) and listens on loopback for the peers the
/// router introduces, no multicast scouting. Used when `node.middleware =
/// "zenoh"`.
#[must_use]
pub fn rmw_zenoh_session() -> ZenohSettings {
    ZenohSettings {
        mode: "peer".into(),
        connect: vec!["tcp/localhost:7447".into()],
        listen: vec!["tcp/localhost:0".into()],
        multicast_scouting: false,
        ..ZenohSettings::default()
    }
}

/// The whole reach-ros config.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RosConfig {
    /// The iceoryx2 namespace of the cell's daemon.
    pub namespace: String,
    /// `[node]`.
    pub node: NodeSection,
    /// `[topics]`.
    pub topics: Topics,
    /// `[frames]`.
    pub frames: Frames,
    /// `[qos]`.
    pub qos: Qos,
    /// `[timing]`.
    pub timing: Timing,
    /// `[services]`.
    pub services: Services,
    /// `[servo]`.
    pub servo: Servo,
    /// `[zenoh]`: the session, when `node.middleware = "zenoh"`.
    pub zenoh: ZenohSettings,
}

impl Default for RosConfig {
    fn default() -> Self {
        Self {
            namespace: ipc_types::DEFAULT_NAMESPACE.into(),
            node: NodeSection::default(),
            topics: Topics::default(),
            frames: Frames::default(),
            qos: Qos::default(),
            timing: Timing::default(),
            services: Services::default(),
            servo: Servo::default(),
            zenoh: rmw_zenoh_session(),
        }
    }
}

/// Why the config could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The file could not be read.
    #[error("{0}: {1}")]
    Read(PathBuf, std::io::Error),
    /// A key is bad.
    #[error(transparent)]
    Invalid(#[from] ConfigError),
}

fn ros_name_ok(s: &str, absolute: bool) -> bool {
    let body = s.strip_prefix('/');
    if absolute && body.is_none() {
        return false;
    }
    let body = body.unwrap_or(s);
    !body.is_empty()
        && s.len() <= 200
        && !body.contains("//")
        && !body.ends_with('/')
        && body
            .split('/')
            .all(|t| t.bytes().next().is_some_and(|b| !b.is_ascii_digit()))
        && body
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'/')
}

fn frame_ok(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 200
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'/' || b == b'-')
}

impl RosConfig {
    /// The compiled-in defaults (`config/ros.toml` spells them out).
    #[must_use]
    pub fn defaults() -> Self {
        Self::default()
    }

    /// Parses and checks `text`.
    pub fn parse(text: &str) -> Result<Self, ConfigError> {
        let c: Self = reach_config::parse_toml(text)?;
        c.validate()?;
        Ok(c)
    }

    /// `--config FILE`, else `$REACH_ROS_CONFIG`, else [`SYSTEM_CONFIG`],
    /// else the defaults.
    pub fn load(flag: Option<&Path>) -> Result<(Self, Option<PathBuf>), LoadError> {
        let path = reach_config::config_source(flag, "REACH_ROS_CONFIG", SYSTEM_CONFIG);
        let Some(path) = path else {
            return Ok((Self::defaults(), None));
        };
        let text = std::fs::read_to_string(&path).map_err(|e| LoadError::Read(path.clone(), e))?;
        Ok((Self::parse(&text)?, Some(path)))
    }

    /// The ServiceMapping the config names.
    #[must_use]
    pub fn service_mapping(&self) -> ros2_client::ServiceMapping {
        match self.node.service_mapping.as_str() {
            "cyclone" => ros2_client::ServiceMapping::Cyclone,
            "basic" => ros2_client::ServiceMapping::Basic,
            _ => ros2_client::ServiceMapping::Enhanced,
        }
    }

    /// Checks every value.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let ns = &self.namespace;
        if ns.is_empty()
            || ns.len() > 64
            || !ns
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
        {
            return Err(ConfigError::new(
                "namespace",
                format!("`{ns}`: 1–64 of A–Z, a–z, 0–9, - and _"),
            ));
        }
        let n = &self.node;
        if !ros_name_ok(&n.name, false) || n.name.contains('/') {
            return Err(ConfigError::new(
                "node.name",
                format!(
                    "`{}`: a ROS node name (letters, digits, _; not starting with a digit)",
                    n.name
                ),
            ));
        }
        if n.ros_namespace != "/" && !ros_name_ok(&n.ros_namespace, true) {
            return Err(ConfigError::new(
                "node.ros_namespace",
                format!(
                    "`{}`: `/` or an absolute ROS name such as `/cell1`",
                    n.ros_namespace
                ),
            ));
        }
        // ROS 2 maps domain ids to UDP ports; 232 is the highest that fits.
        reach_config::count_in_range("node.domain_id", usize::from(n.domain_id), 0, 232)?;
        if !matches!(n.service_mapping.as_str(), "enhanced" | "cyclone" | "basic") {
            return Err(ConfigError::new(
                "node.service_mapping",
                format!(
                    "`{}`: `enhanced` (Fast DDS), `cyclone` (rmw_cyclonedds) or `basic`",
                    n.service_mapping
                ),
            ));
        }
        let t = &self.topics;
        for (key, v) in [
            ("topics.twist", &t.twist),
            ("topics.tf", &t.tf),
            ("topics.tf_static", &t.tf_static),
            ("topics.status", &t.status),
        ] {
            if !ros_name_ok(v, true) {
                return Err(ConfigError::new(
                    key,
                    format!(
                        "`{v}`: an absolute ROS topic name such as `/servo_node/delta_twist_cmds`"
                    ),
                ));
            }
        }
        let f = &self.frames;
        for (key, v) in [
            ("frames.base", &f.base),
            ("frames.end_effector", &f.end_effector),
            ("frames.camera", &f.camera),
            ("frames.command", &f.command),
        ] {
            if !frame_ok(v) {
                return Err(ConfigError::new(
                    key,
                    format!("`{v}`: a TF frame name (letters, digits, _, -, /)"),
                ));
            }
        }
        // The camera may be the end effector itself: reachd then applies
        // the mount (`[rig.hand_eye]`, a `reach calibrate` result) and
        // reach-ros reports and drives the flange.
        if f.base == f.camera {
            return Err(ConfigError::new(
                "frames.camera",
                "must differ from frames.base",
            ));
        }
        reach_config::count_in_range("qos.depth", self.qos.depth, 1, 1000)?;
        let tm = &self.timing;
        reach_config::in_range_open_low("timing.tf_max_age_s", tm.tf_max_age_s, 0.0, 10.0)?;
        reach_config::in_range_open_low(
            "timing.command_max_age_s",
            tm.command_max_age_s,
            0.0,
            1.0,
        )?;
        reach_config::in_range_open_low("timing.status_hz", tm.status_hz, 0.0, 1000.0)?;
        reach_config::in_range_open_low(
            "timing.control_timeout_s",
            tm.control_timeout_s,
            0.0,
            60.0,
        )?;
        let z = &self.zenoh;
        z.validate("zenoh")?;
        if self.node.middleware == Middleware::Zenoh
            && z.config_file.as_os_str().is_empty()
            && z.connect.is_empty()
            && z.listen.is_empty()
        {
            return Err(ConfigError::new(
                "zenoh.connect",
                "empty, and so is zenoh.listen: the session could reach no one",
            ));
        }
        if !ros_name_ok(&self.servo.node, true) {
            return Err(ConfigError::new(
                "servo.node",
                format!("`{}`: an absolute ROS node name", self.servo.node),
            ));
        }
        Ok(())
    }
}
