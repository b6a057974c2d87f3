//! Every message that crosses a process boundary in reach (architecture.md,
//! "Services").
//!
//! The types are plain data: `#[repr(C)]`, `Copy`, fixed arrays and numbers
//! only, so that iceoryx2 can place them in shared memory and any process
//! built from the same layout reads them without decoding. Each type name
//! carries [`LAYOUT_VERSION`]; a process built against another layout fails to
//! open the service with a type mismatch instead of misreading bytes. The
//! header also carries the version so a consumer can reject (and count) a
//! sample whose layout it does not understand.
#![no_std]
// The ZeroCopySend derive emits `unsafe impl`; it is the one unsafe item here
// and iceoryx2's contract for it is met by construction (repr(C), no pointers).
#![allow(unsafe_code)]

pub mod frame;

use iceoryx2_bb_derive_macros::ZeroCopySend;
// The derive macro names the trait by its bare identifier.
#[allow(unused_imports)]
use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;

/// Version of the binary layout of every type in this crate. Bump it with any
/// change of a field, and change the `type_name` strings with it.
pub const LAYOUT_VERSION: u32 = 9;

/// Capacity of one sheet's profile: one peak per image row or column.
pub const MAX_POINTS: usize = 1024;

/// Unit of the width in [`StripePoint::flags`], pixels.
pub const POINT_WIDTH_UNIT_PX: f32 = 1.0 / 256.0;

/// Light sheets one sample can carry (a cross-hair head has two).
pub const MAX_SHEETS: usize = 2;

/// Default namespace of every service name.
pub const DEFAULT_NAMESPACE: &str = "reach";

/// Leaf names of the services; the full name is `{namespace}/{leaf}`.
pub mod service {
    /// `StripeSample`, reach-sim → reachd, reach-rec.
    pub const STRIPE: &str = "stripe";
    /// `RobotState`, reach-sim → reachd, reach-rec.
    pub const ROBOT_STATE: &str = "robot_state";
    /// `TwistCommand`, reachd → reach-sim, reach-rec.
    pub const COMMAND: &str = "command";
    /// `ServoStatus`, reachd → reach-rec.
    pub const STATUS: &str = "status";
    /// `SimTruth`, reach-sim → reach-rec, tests.
    pub const TRUTH: &str = "truth";
    /// All publish-subscribe leaves, in a fixed order.
    pub const ALL: [&str; 5] = [STRIPE, ROBOT_STATE, COMMAND, STATUS, TRUTH];
    /// Event, reach-sim → reachd: notified after each `STRIPE` publish
    /// (reachd waits on it with `trigger = "sample"`).
    pub const SAMPLE_READY: &str = "sample_ready";
    /// Event, reachd → reach-sim: notified after each `COMMAND` publish, so
    /// the robot side takes a command the moment it exists.
    pub const COMMAND_READY: &str = "command_ready";
    /// Event, reachd's relay thread → reach-bridge: notified after each
    /// `STATUS` publish, so a forwarder wakes once a tick instead of polling.
    pub const STATUS_READY: &str = "status_ready";
    /// Request-response, operator (`reach ctl`, `reach demo`) → reachd:
    /// [`crate::ControlRequest`] answered by [`crate::ControlResponse`].
    pub const CONTROL: &str = "control";
    /// `ControlRecord`, reachd's relay thread → reach-rec: every control
    /// request the loop applied, with its answer and the tick it was applied
    /// at (what replay needs to apply it again).
    pub const CONTROL_LOG: &str = "control_log";
}

/// Longest service name [`service_name`] builds.
pub const MAX_SERVICE_NAME: usize = 128;

/// A namespace or leaf that cannot form a service name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ServiceNameError {
    /// The namespace is empty.
    EmptyNamespace,
    /// `{namespace}/{leaf}` exceeds [`MAX_SERVICE_NAME`] bytes.
    TooLong,
}

impl core::fmt::Display for ServiceNameError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::EmptyNamespace => f.write_str("the namespace is empty"),
            Self::TooLong => write!(f, "service name longer than {MAX_SERVICE_NAME} bytes"),
        }
    }
}

/// Builds `{namespace}/{leaf}` into `buf` without allocating.
pub fn service_name<'a>(
    namespace: &str,
    leaf: &str,
    buf: &'a mut [u8; MAX_SERVICE_NAME],
) -> Result<&'a str, ServiceNameError> {
    if namespace.is_empty() {
        return Err(ServiceNameError::EmptyNamespace);
    }
    let len = namespace.len() + 1 + leaf.len();
    if len > MAX_SERVICE_NAME {
        return Err(ServiceNameError::TooLong);
    }
    buf[..namespace.len()].copy_from_slice(namespace.as_bytes());
    buf[namespace.len()] = b'/';
    buf[namespace.len() + 1..len].copy_from_slice(leaf.as_bytes());
    // Both parts are &str and '/' is ASCII, so the bytes are valid UTF-8.
    core::str::from_utf8(&buf[..len]).map_err(|_| ServiceNameError::TooLong)
}

/// Starts every payload.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("reach.Header.v9")]
pub struct Header {
    /// Per-stream sequence number, +1 per message.
    pub seq: u64,
    /// CLOCK_MONOTONIC when the message was made, comparable across processes.
    pub stamp_ns: u64,
    /// Simulated (or sensor) time the content refers to.
    pub sim_time_ns: u64,
    /// [`LAYOUT_VERSION`] of the writer.
    pub layout_version: u32,
    /// Explicit padding, always zero.
    pub reserved: u32,
}

impl Header {
    /// A header of the current layout.
    #[must_use]
    pub const fn new(seq: u64, stamp_ns: u64, sim_time_ns: u64) -> Self {
        Self {
            seq,
            stamp_ns,
            sim_time_ns,
            layout_version: LAYOUT_VERSION,
            reserved: 0,
        }
    }
}

/// One laser peak in the image.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("reach.StripePoint.v9")]
pub struct StripePoint {
    /// Column, pixels (sub-pixel). f32 as laser heads report peaks: its
    /// resolution (below 1e-4 px across a 2k image) is far under peak noise.
    pub u: f32,
    /// Row, pixels (sub-pixel).
    pub v: f32,
    /// Peak intensity, 0..1; 0 marks a row without a valid peak.
    pub intensity: f32,
    /// Sensor flags: reach-cam puts the line's width (its Gaussian σ
    /// across the scan line) here in units of [`POINT_WIDTH_UNIT_PX`];
    /// reach-sim's peaks leave it zero. reachd does not read it.
    pub flags: u32,
}

/// The profile of one light sheet.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("reach.SheetProfile.v9")]
pub struct SheetProfile {
    /// Index of the light sheet in the sensor's calibration.
    pub sheet_id: u32,
    /// Valid entries at the front of `points`.
    pub point_count: u32,
    /// The peaks; only `..point_count` are meaningful.
    pub points: [StripePoint; MAX_POINTS],
}

// Default is the zeroed profile; the array is built in place by the caller
// (shared memory or a Box), large on the stack by design.
#[allow(clippy::large_stack_arrays)]
impl Default for SheetProfile {
    fn default() -> Self {
        Self {
            sheet_id: 0,
            point_count: 0,
            points: [StripePoint::default(); MAX_POINTS],
        }
    }
}

impl SheetProfile {
    /// The meaningful points, or `None` when `point_count` exceeds the capacity.
    #[must_use]
    pub fn points(&self) -> Option<&[StripePoint]> {
        self.points.get(..self.point_count as usize)
    }
}

/// One camera frame of the laser head: a profile per light sheet.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("reach.StripeSample.v9")]
pub struct StripeSample {
    /// seq = frame number; stamp and sim time of the exposure.
    pub header: Header,
    /// Sheets present at the front of `sheets`.
    pub sheet_count: u32,
    /// Explicit padding, zero.
    pub reserved: u32,
    /// One profile per sheet.
    pub sheets: [SheetProfile; MAX_SHEETS],
}

#[allow(clippy::large_stack_arrays)]
impl Default for StripeSample {
    fn default() -> Self {
        Self {
            header: Header::default(),
            sheet_count: 0,
            reserved: 0,
            sheets: [SheetProfile::default(); MAX_SHEETS],
        }
    }
}

/// A rigid pose: unit quaternion (w, x, y, z) and position, metres.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("reach.Pose.v9")]
pub struct Pose {
    /// Rotation, scalar first.
    pub orientation_wxyz: [f64; 4],
    /// Translation, metres.
    pub position_m: [f64; 3],
}

impl Default for Pose {
    fn default() -> Self {
        Self {
            orientation_wxyz: [1.0, 0.0, 0.0, 0.0],
            position_m: [0.0; 3],
        }
    }
}

/// A twist: linear velocity (m/s) and angular velocity (rad/s).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("reach.Twist.v9")]
pub struct Twist {
    /// Velocity of the frame origin, m/s.
    pub linear_m_s: [f64; 3],
    /// Angular velocity, rad/s.
    pub angular_rad_s: [f64; 3],
}

impl Twist {
    /// (v, ω) as six numbers, linear first.
    #[must_use]
    pub const fn to_array(&self) -> [f64; 6] {
        let (v, w) = (self.linear_m_s, self.angular_rad_s);
        [v[0], v[1], v[2], w[0], w[1], w[2]]
    }
}

/// What the robot reports each control period.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("reach.RobotState.v9")]
pub struct RobotState {
    /// seq per message; sim time of the reading.
    pub header: Header,
    /// T_WC: the camera frame in the world, as the robot's kinematics reports it.
    pub camera_in_world: Pose,
    /// The camera twist the robot is executing, in the camera frame.
    pub twist_in_camera: Twist,
    /// seq of the last command the robot applied (0: none yet).
    pub applied_command_seq: u64,
}

/// [`TwistCommand::flags`]: the twist is a valid control output.
pub const COMMAND_VALID: u32 = 1;
/// [`TwistCommand::flags`]: stop; the twist is zero.
pub const COMMAND_HALT: u32 = 2;
/// [`TwistCommand::flags`]: a safety rule (stale input, deadline misses)
/// replaced the servo's output in this command.
pub const COMMAND_SAFETY_OVERRIDE: u32 = 4;

/// The daemon's output each tick.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("reach.TwistCommand.v9")]
pub struct TwistCommand {
    /// seq per command; stamp when published.
    pub header: Header,
    /// seq of the `StripeSample` this command answers (0: none yet).
    pub source_seq: u64,
    /// stamp_ns of that sample.
    pub source_stamp_ns: u64,
    /// seq of the `RobotState` paired with that sample (for replay).
    pub source_robot_seq: u64,
    /// The camera twist to execute, camera frame.
    pub twist_in_camera: Twist,
    /// [`COMMAND_VALID`] | [`COMMAND_HALT`].
    pub flags: u32,
    /// The daemon's state when it made this command ([`ServoState`] as u32).
    pub state: u32,
}

impl TwistCommand {
    /// Whether the halt flag is set.
    #[must_use]
    pub const fn is_halt(&self) -> bool {
        self.flags & COMMAND_HALT != 0
    }
}

/// The daemon's state machine (architecture.md, reachd).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[repr(u32)]
pub enum ServoState {
    /// Ports being created.
    #[default]
    Starting = 0,
    /// No usable sample yet.
    WaitingForSensor = 1,
    /// One sheet: rolling to make the face normal observable.
    Acquiring = 2,
    /// Closing the loop.
    Servoing = 3,
    /// Errors inside tolerance; holding.
    Converged = 4,
    /// Stale or invalid input: zero twist with halt until good input returns.
    Halted = 5,
    /// Unsafe to continue.
    Fault = 6,
    /// Not armed: measuring and reporting, commanding zero twist with halt
    /// until an operator arms it with a goal.
    Disarmed = 7,
    /// Self-calibration could not identify the intrinsics from the motion
    /// the rig allows (the Cramér–Rao bound did not reach the tolerance):
    /// zero twist with halt, never a servo on a guess. `intrinsics_std`
    /// holds the bound reached; arming again retries.
    NotIdentifiable = 8,
    /// The face moves faster than the robot may follow: the feed-forward
    /// alone would need more than the twist limits allow
    /// (`servo.motion.reach_margin`), so the servo halts and says so rather
    /// than chase it at saturation (docs/moving.md).
    Unreachable = 9,
}

impl ServoState {
    /// Decodes the wire value; unknown values read as `Fault`.
    #[must_use]
    pub const fn from_u32(value: u32) -> Self {
        match value {
            0 => Self::Starting,
            1 => Self::WaitingForSensor,
            2 => Self::Acquiring,
            3 => Self::Servoing,
            4 => Self::Converged,
            5 => Self::Halted,
            7 => Self::Disarmed,
            8 => Self::NotIdentifiable,
            9 => Self::Unreachable,
            _ => Self::Fault,
        }
    }

    /// Human name, as used in logs, `STATUS=` and recordings.
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            Self::Starting => "Starting",
            Self::WaitingForSensor => "WaitingForSensor",
            Self::Acquiring => "Acquiring",
            Self::Servoing => "Servoing",
            Self::Converged => "Converged",
            Self::Halted => "Halted",
            Self::Fault => "Fault",
            Self::Disarmed => "Disarmed",
            Self::NotIdentifiable => "NotIdentifiable",
            Self::Unreachable => "Unreachable",
        }
    }
}

/// Safety counters of the daemon, monotonic over its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[cfg_attr(feature = "wire", derive(serde::Serialize, schemars::JsonSchema))]
#[repr(C)]
#[type_name("reach.Counters.v9")]
pub struct Counters {
    /// Loop iterations.
    pub ticks: u64,
    /// Samples used by the servo.
    pub samples_used: u64,
    /// Samples rejected for NaN/Inf coordinates.
    pub rejected_non_finite: u64,
    /// Samples rejected for a point count over capacity.
    pub rejected_capacity: u64,
    /// Samples rejected for a timestamp going backwards.
    pub rejected_backwards: u64,
    /// Samples rejected for a layout version mismatch.
    pub rejected_layout: u64,
    /// Samples rejected by the profile processing (too few points, or
    /// points that do not form a line).
    pub rejected_profile: u64,
    /// Ticks on which input was stale.
    pub stale_ticks: u64,
    /// Ticks whose wake-up was later than the period.
    pub deadline_misses: u64,
    /// Transitions into Halted.
    pub halts: u64,
    /// Status or command messages that could not be published.
    pub publish_failures: u64,
    /// Robot states rejected (NaN, non-unit quaternion, backwards time).
    pub rejected_robot_state: u64,
    /// Stripe samples ignored because their seq or stamp did not advance (a
    /// frozen sensor or driver republishing an old sample); they do not
    /// count as fresh input, so a frozen sensor goes stale and halts.
    pub rejected_repeated: u64,
    /// Allocations made by the loop thread since the loop started that
    /// reached the system heap (0 in a healthy daemon).
    pub loop_heap_allocations: u64,
    /// Allocations made by the loop thread since the loop started that the
    /// loop allocator's static pool served (iceoryx2's per-loan `Rc`: one a
    /// tick, the command's). Proves the counter above is watching the right
    /// thread.
    pub loop_pool_allocations: u64,
    /// Samples with a sheet count other than the configured head's.
    pub rejected_sheet_count: u64,
    /// Samples whose stripe left the tracking gate (the track is reset and
    /// re-acquired on the next valid profile).
    pub rejected_track_lost: u64,
    /// Samples whose fitted line has no image under the intrinsics in use.
    pub rejected_line: u64,
    /// Samples that gave no face distance.
    pub rejected_distance: u64,
    /// Samples at which the stripe Jacobian was degenerate.
    pub rejected_jacobian: u64,
    /// Samples at which the adaptive law could not be solved.
    pub rejected_adaptation: u64,
    /// Samples for which the law produced a non-finite twist.
    pub rejected_twist: u64,
    /// Ticks whose own work (receiving, the step, publishing, and any
    /// iceoryx2 connection set-up for a peer that joined), measured in the
    /// loop thread's CPU time, took longer than a period: the deadline misses
    /// the loop itself can cause. A deadline miss without an overrun is the
    /// scheduler running something else (waking the loop late or preempting
    /// it).
    pub overruns: u64,
    /// Ticks in which the loop thread allocated more than the command's loan:
    /// iceoryx2 setting up (or tearing down) a connection on the loop's own
    /// ports (a robot, recorder or viewer subscribing to `command`, a sensor
    /// publishing). Subscribers of `status` and control clients are the
    /// relay thread's and never count here.
    pub connection_ticks: u64,
    /// Samples reachd could not pair with a robot pose (`[pairing] mode =
    /// "interpolate"`: no two states bracket the sample's stamp within
    /// `max_gap_s`, or none at or after it came within `max_wait_s`); not
    /// stepped on.
    pub unpaired_samples: u64,
}

impl Counters {
    /// All rejected stripe samples.
    #[must_use]
    pub const fn rejected_samples(&self) -> u64 {
        self.rejected_non_finite
            + self.rejected_capacity
            + self.rejected_sheet_count
            + self.rejected_backwards
            + self.rejected_layout
            + self.rejected_robot_state
            + self.rejected_profile
            + self.rejected_track_lost
            + self.rejected_line
            + self.rejected_distance
            + self.rejected_jacobian
            + self.rejected_adaptation
            + self.rejected_twist
            + self.rejected_repeated
    }
}

/// Features per sample: (θ, ρ) per sheet.
pub const MAX_FEATURES: usize = 2 * MAX_SHEETS;

/// The daemon's status each tick.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("reach.ServoStatus.v9")]
pub struct ServoStatus {
    /// seq per status; sim_time of the sample used.
    pub header: Header,
    /// [`ServoState`] as u32.
    pub state: u32,
    /// Sheets in `features`.
    pub sheet_count: u32,
    /// Measured (θ, ρ) per sheet, pixels and radians.
    pub features: [f64; MAX_FEATURES],
    /// Goal (θ*, ρ*) per sheet.
    pub features_goal: [f64; MAX_FEATURES],
    /// Distance ratio τ = r / r*.
    pub tau: f64,
    /// τ*.
    pub tau_goal: f64,
    /// Estimated face distance r, metres.
    pub distance_m: f64,
    /// Estimated face normal, camera frame.
    pub normal_in_camera: [f64; 3],
    /// Estimated face normal, world frame.
    pub normal_in_world: [f64; 3],
    /// λ₂/λ₃ of the direction scatter: how well the normal is observed.
    pub observability: f64,
    /// Intrinsics in use (α_u, α_v, u0, v0).
    pub intrinsics: [f64; 4],
    /// One-sigma uncertainty of each intrinsic (0 when known).
    pub intrinsics_std: [f64; 4],
    /// Condition number of the control Jacobian.
    pub cond: f64,
    /// The twist published with this status.
    pub twist_in_camera: Twist,
    /// The loop's timing: this step's, and the previous tick's work.
    pub timing: LoopTiming,
    /// Safety counters.
    pub counters: Counters,
    /// The face's motion as the servo estimates it (docs/moving.md).
    pub face_motion: FaceMotionStatus,
}

/// The face's motion, estimated from the stripe (`reach_core::face_motion`;
/// docs/moving.md), and what the servo fed forward from it.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[cfg_attr(feature = "wire", derive(serde::Serialize, schemars::JsonSchema))]
#[repr(C)]
#[type_name("reach.FaceMotionStatus.v9")]
pub struct FaceMotionStatus {
    /// 1 once the filter has settled and its rates are reported, else 0.
    pub settled: u32,
    /// Bit s set when the face's sliding along sheet s's line is estimated
    /// (both of the stripe's ends on the face's edges recently).
    pub sliding_observable: u32,
    /// The face's velocity along its normal at the camera centre
    /// (`n_Wᵀ V(c)`: what the camera must match to keep its distance), m/s.
    pub normal_velocity_m_s: f64,
    /// Its standard deviation, m/s.
    pub normal_velocity_std_m_s: f64,
    /// The face normal's angular velocity, world frame, rad/s.
    pub angular_velocity_rad_s: [f64; 3],
    /// The standard deviation of its two components across the normal, rad/s.
    pub angular_velocity_std_rad_s: [f64; 2],
    /// The face's turning about its own normal (world frame, the normal
    /// pointing away from the camera), from the chords' lengths under the
    /// camera's dither, rad/s; 0 when not observed (`spin_std_rad_s` 0).
    pub spin_rad_s: f64,
    /// Its standard deviation, rad/s (0: not observed).
    pub spin_std_rad_s: f64,
    /// The feed-forward added to the law's twist this step, camera frame:
    /// linear, m/s (zero without `servo.motion.feedforward`).
    pub feedforward_v_m_s: [f64; 3],
    /// And angular, rad/s.
    pub feedforward_w_rad_s: [f64; 3],
    /// The face's velocity along each sheet's line (world frame), m/s.
    pub sliding_rate_m_s: [f64; MAX_SHEETS],
    /// Its standard deviation, m/s.
    pub sliding_rate_std_m_s: [f64; MAX_SHEETS],
    /// How far the face segment's centre lies ahead of the lines' crossing
    /// along each line, m (what `servo.goal.centre_on_face` drives to 0).
    pub centre_offset_m: [f64; MAX_SHEETS],
    /// The centring term added this step, camera frame, m/s.
    pub centring_v_m_s: [f64; 3],
    /// Measurements the filters' gates rejected.
    pub rejected: u64,
    /// Times the filter started again after implausible jumps.
    pub resets: u64,
    /// Steps halted as `Unreachable`.
    pub unreachable_steps: u64,
}

/// The loop's timing as each status reports it (the same bytes, in the
/// same order, as when these were fields of [`ServoStatus`] itself).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[cfg_attr(feature = "wire", derive(serde::Serialize, schemars::JsonSchema))]
#[repr(C)]
#[type_name("reach.LoopTiming.v9")]
pub struct LoopTiming {
    /// Time spent in `Servo::step`, ns.
    pub step_ns: u64,
    /// Lateness of this tick's wake-up, ns.
    pub late_ns: i64,
    /// The previous tick's wall time from wake-up to its last publish
    /// (status included), ns: its work plus any preemption.
    pub work_ns: u64,
    /// The previous tick's work in the loop thread's CPU time, ns.
    pub work_cpu_ns: u64,
    /// The longest tick's work in CPU time since the loop started, ns.
    pub max_work_cpu_ns: u64,
    /// The longest CPU work of a tick that set up a connection
    /// (`counters.connection_ticks`), ns.
    pub max_connection_work_cpu_ns: u64,
}

/// A goal as the control service carries it (the `[servo.goal]` of
/// reachd.toml): distance r*, τ* and (θ*, ρ*) per sheet.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("reach.Goal.v9")]
pub struct Goal {
    /// Goal face distance r*, metres.
    pub distance_m: f64,
    /// τ* (1 for "at r*").
    pub tau: f64,
    /// Sheets in `features`.
    pub sheet_count: u32,
    /// Explicit padding, zero.
    pub reserved: u32,
    /// (θ*, ρ*) per sheet, radians and pixels.
    pub features: [f64; MAX_FEATURES],
}

/// What an operator asks of reachd.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum ControlKind {
    /// Arm with [`ControlRequest::goal`] (or, with `use_current_goal`, the
    /// goal reachd holds: configured or taught).
    Arm = 1,
    /// Disarm: halt at once.
    Disarm = 2,
    /// Take the current stripe features and distance as the goal.
    Teach = 3,
    /// Only the status.
    GetStatus = 4,
    /// Move the camera to a pose in the robot's base frame, by the robot's
    /// own kinematics, not the stripe (`reach calibrate`'s motion): the
    /// pose is carried in the request's goal fields, see [`MoveTarget`].
    /// Only while disarmed; a Disarm ends it.
    MoveTo = 5,
}

/// [`ControlKind::MoveTo`]'s target: the camera's pose in the robot's base
/// frame. It rides in [`ControlRequest::goal`] (six numbers, no new
/// layout): `features[0..3]` the position (m), `features[3]`, `distance_m`
/// and `tau` the orientation as a rotation vector (rad); `sheet_count` 0.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MoveTarget {
    /// Camera centre, base frame, metres.
    pub position_m: [f64; 3],
    /// R_WC as a rotation vector (axis × angle), radians.
    pub rotation_vector_rad: [f64; 3],
}

impl MoveTarget {
    /// The request that asks for this target.
    #[must_use]
    pub fn request(&self) -> ControlRequest {
        let [x, y, z] = self.position_m;
        let [a, b, c] = self.rotation_vector_rad;
        ControlRequest {
            layout_version: LAYOUT_VERSION,
            kind: ControlKind::MoveTo as u32,
            use_current_goal: 0,
            reserved: 0,
            goal: Goal {
                distance_m: b,
                tau: c,
                sheet_count: 0,
                reserved: 0,
                features: [x, y, z, a],
            },
        }
    }

    /// The target a MoveTo request carries (`None`: another kind, or a
    /// number that is not finite).
    #[must_use]
    pub fn of(request: &ControlRequest) -> Option<Self> {
        let g = &request.goal;
        let t = Self {
            position_m: [g.features[0], g.features[1], g.features[2]],
            rotation_vector_rad: [g.features[3], g.distance_m, g.tau],
        };
        let finite = t
            .position_m
            .iter()
            .chain(&t.rotation_vector_rad)
            .all(|v| v.is_finite());
        (request.kind == ControlKind::MoveTo as u32 && finite).then_some(t)
    }
}

impl ControlKind {
    /// Decodes the wire value.
    #[must_use]
    pub const fn from_u32(value: u32) -> Option<Self> {
        match value {
            1 => Some(Self::Arm),
            2 => Some(Self::Disarm),
            3 => Some(Self::Teach),
            4 => Some(Self::GetStatus),
            5 => Some(Self::MoveTo),
            _ => None,
        }
    }
}

/// A request on `{ns}/control`.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("reach.ControlRequest.v9")]
pub struct ControlRequest {
    /// [`LAYOUT_VERSION`] of the sender.
    pub layout_version: u32,
    /// [`ControlKind`] as u32.
    pub kind: u32,
    /// Arm: 1 to arm with the goal reachd holds, ignoring `goal`.
    pub use_current_goal: u32,
    /// Explicit padding, zero.
    pub reserved: u32,
    /// Arm: the goal.
    pub goal: Goal,
}

/// Why a request was refused (0: accepted).
pub mod refusal {
    /// Accepted.
    pub const NONE: u32 = 0;
    /// No usable stripe sample recently: nothing to servo on or teach from.
    pub const NO_SENSOR: u32 = 1;
    /// The goal is out of range or no face produces its features.
    pub const GOAL_OUT_OF_RANGE: u32 = 2;
    /// Armed with another goal: disarm first.
    pub const ALREADY_ARMED: u32 = 3;
    /// Unknown kind, another layout version, or malformed fields.
    pub const BAD_REQUEST: u32 = 4;
    /// Teach needs the face distance, which is not observed yet.
    pub const NOT_OBSERVED: u32 = 5;

    /// A human sentence for a code.
    #[must_use]
    pub const fn text(code: u32) -> &'static str {
        match code {
            NONE => "accepted",
            NO_SENSOR => "no sensor: no usable stripe sample",
            GOAL_OUT_OF_RANGE => {
                "goal out of range: no face produces these features at this distance"
            }
            ALREADY_ARMED => "already armed with another goal; disarm first",
            NOT_OBSERVED => {
                "the face distance is not observed yet (one sheet: arm once to acquire, or teach with two sheets)"
            }
            _ => "bad request",
        }
    }
}

/// The answer to every [`ControlRequest`].
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("reach.ControlResponse.v9")]
pub struct ControlResponse {
    /// [`LAYOUT_VERSION`] of the daemon.
    pub layout_version: u32,
    /// 1 accepted, 0 refused.
    pub accepted: u32,
    /// A [`refusal`] code.
    pub refusal: u32,
    /// 1 when armed after the request.
    pub armed: u32,
    /// The goal reachd holds after the request.
    pub goal: Goal,
    /// The latest status.
    pub status: ServoStatus,
}

/// One control request as reachd's loop applied it (`{ns}/control_log`):
/// the request, the answer, and the loop's inputs to it, so that a replay
/// applies it at the same tick and must give the same answer.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("reach.ControlRecord.v9")]
pub struct ControlRecord {
    /// seq per record; stamp when applied; sim time of the last sample stepped.
    pub header: Header,
    /// The loop tick it was applied at, from 1: the seq of the
    /// [`TwistCommand`] that tick published. A tick applies its requests
    /// after receiving and before stepping on its sample.
    pub tick: u64,
    /// 1 when the loop judged the sensor live as it applied the request (a
    /// recent usable sample and a robot state): Arm's and Teach's input.
    pub sensor_live: u32,
    /// Explicit padding, zero.
    pub reserved: u32,
    /// The request as received.
    pub request: ControlRequest,
    /// The answer sent.
    pub response: ControlResponse,
}

/// Ground truth from the simulator; never read by the daemon.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("reach.SimTruth.v9")]
pub struct SimTruth {
    /// seq = the frame number of the matching `StripeSample`.
    pub header: Header,
    /// True T_WC.
    pub camera_in_world: Pose,
    /// The goal camera pose T_WC*. It is fixed to the object: the world
    /// is the goal camera frame at t = 0, so for a moving object
    /// (`[object.motion]`) this is also the object's displacement since.
    pub goal_in_world: Pose,
    /// The camera pose at the start of the run.
    pub start_in_world: Pose,
    /// Grasping face normal in the camera frame (away from the camera).
    pub normal_in_camera: [f64; 3],
    /// Grasping face distance from the camera centre, metres.
    pub distance_m: f64,
    /// True τ = r / r*.
    pub tau: f64,
    /// Sheets in `features`.
    pub sheet_count: u32,
    /// Index of the grasping face in the scene.
    pub face_id: u32,
    /// True pixel (θ, ρ) per sheet, from the model.
    pub features: [f64; MAX_FEATURES],
    /// Goal pixel (θ*, ρ*) per sheet.
    pub features_goal: [f64; MAX_FEATURES],
    /// The object's velocity, world frame: that of its point at the goal
    /// camera centre, and its angular velocity (zero for an object at rest).
    pub object_velocity: Twist,
    /// Where the sheets' lines cross on the grasping face (one sheet: its
    /// line's point nearest the optical axis) less the face's centre,
    /// within the face's plane, world frame, m; NaN when a line misses it.
    pub centre_offset_m: [f64; 3],
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn service_names_are_namespaced() {
        let mut buf = [0u8; MAX_SERVICE_NAME];
        assert_eq!(
            service_name("reach", service::STRIPE, &mut buf),
            Ok("reach/stripe")
        );
        assert_eq!(
            service_name("", service::STRIPE, &mut buf),
            Err(ServiceNameError::EmptyNamespace)
        );
        let long = core::str::from_utf8(&[b'a'; MAX_SERVICE_NAME]).unwrap();
        assert_eq!(
            service_name(long, service::STRIPE, &mut buf),
            Err(ServiceNameError::TooLong)
        );
    }

    #[test]
    fn every_type_name_carries_the_layout_version() {
        let suffix = [b'.', b'v', b'0' + LAYOUT_VERSION as u8];
        // SAFETY-free: type_name is an `unsafe fn` only by trait signature.
        let names = unsafe {
            [
                Header::type_name(),
                StripeSample::type_name(),
                RobotState::type_name(),
                TwistCommand::type_name(),
                ServoStatus::type_name(),
                SimTruth::type_name(),
                FaceMotionStatus::type_name(),
                Goal::type_name(),
                ControlRequest::type_name(),
                ControlResponse::type_name(),
                ControlRecord::type_name(),
                frame::Frame::type_name(),
                frame::FrameInfo::type_name(),
                frame::CamStatus::type_name(),
                frame::CamCounters::type_name(),
                frame::LineTruth::type_name(),
                frame::FrameTruth::type_name(),
            ]
        };
        for name in names {
            assert!(
                name.as_bytes().ends_with(&suffix),
                "{name} lacks the layout version"
            );
            assert!(name.starts_with("reach."), "{name}");
        }
    }

    #[test]
    fn state_round_trips_through_u32() {
        for s in [
            ServoState::Starting,
            ServoState::WaitingForSensor,
            ServoState::Acquiring,
            ServoState::Servoing,
            ServoState::Converged,
            ServoState::Halted,
            ServoState::Fault,
            ServoState::Disarmed,
            ServoState::NotIdentifiable,
        ] {
            assert_eq!(ServoState::from_u32(s as u32), s);
        }
        assert_eq!(ServoState::from_u32(99), ServoState::Fault);
    }
}
