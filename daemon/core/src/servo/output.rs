//! What a step hands back: the rejection causes, the servo's report, the
//! output, and the refusals of an operator's request.

use crate::control::{CameraTwist, LineFeatures};
use crate::profile::ProfileError;
use ipc_types::{Counters, FaceMotionStatus, MAX_SHEETS, ServoState, ServoStatus, refusal};
use nalgebra::Vector3;

/// Why a sample was refused: one variant, and one counter, per cause.
/// `Copy`: it reaches the hot path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Rejection {
    /// NaN/Inf in a point.
    #[error("non-finite point")]
    NonFinite,
    /// More points than a profile holds.
    #[error("point count over capacity")]
    Capacity,
    /// A sheet count other than the configured head's.
    #[error("sheet count not as configured")]
    SheetCount,
    /// The sample's time is older than the last accepted one.
    #[error("timestamp went backwards")]
    Backwards,
    /// Written by another layout version (judged by the loop: a transport matter).
    #[error("layout version mismatch")]
    Layout,
    /// The robot state is unusable (NaN, non-unit rotation).
    #[error("robot state invalid")]
    RobotState,
    /// The profile gave no usable line.
    #[error("profile: {0}")]
    Profile(ProfileError),
    /// A fitted line has no image in normalised coordinates under the
    /// intrinsics in use.
    #[error("stripe line not representable under the intrinsics in use")]
    Line,
    /// Neither the stripe points nor the line give a face distance.
    #[error("no face distance from the stripe")]
    Distance,
    /// The stripe model (Jacobian) cannot be evaluated at the estimate.
    #[error("degenerate stripe Jacobian")]
    Jacobian,
    /// The adaptive law could not be solved.
    #[error("adaptive law failed")]
    Adaptation,
    /// The law produced a non-finite twist.
    #[error("non-finite twist")]
    Twist,
    /// The sample's seq or stamp did not advance: an old sample republished
    /// (judged by the loop, which owns the transport's seq and stamps).
    #[error("sample repeated (seq or stamp did not advance)")]
    Repeated,
}

impl Rejection {
    /// Counts one rejection under its own cause.
    pub const fn count(self, c: &mut Counters) {
        let n = match self {
            Self::NonFinite => &mut c.rejected_non_finite,
            Self::Capacity => &mut c.rejected_capacity,
            Self::SheetCount => &mut c.rejected_sheet_count,
            Self::Backwards => &mut c.rejected_backwards,
            Self::Layout => &mut c.rejected_layout,
            Self::RobotState => &mut c.rejected_robot_state,
            Self::Profile(ProfileError::TrackLost) => &mut c.rejected_track_lost,
            Self::Profile(_) => &mut c.rejected_profile,
            Self::Line => &mut c.rejected_line,
            Self::Distance => &mut c.rejected_distance,
            Self::Jacobian => &mut c.rejected_jacobian,
            Self::Adaptation => &mut c.rejected_adaptation,
            Self::Twist => &mut c.rejected_twist,
            Self::Repeated => &mut c.rejected_repeated,
        };
        *n += 1;
    }
}

/// Why an operator's request (arm, teach) was refused; nothing changed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Refusal {
    /// No usable stripe sample recently: nothing to servo on or teach from.
    #[error("{}", refusal::text(refusal::NO_SENSOR))]
    NoSensor,
    /// The goal is out of range or no face produces its features.
    #[error("{}", refusal::text(refusal::GOAL_OUT_OF_RANGE))]
    GoalOutOfRange,
    /// Armed with another goal: disarm first.
    #[error("{}", refusal::text(refusal::ALREADY_ARMED))]
    AlreadyArmed,
    /// Malformed fields (a sheet count other than the head's, NaN).
    #[error("{}", refusal::text(refusal::BAD_REQUEST))]
    BadRequest,
    /// Teach needs the face distance, which is not observed yet.
    #[error("{}", refusal::text(refusal::NOT_OBSERVED))]
    NotObserved,
}

impl Refusal {
    /// The [`ipc_types::refusal`] code on the wire.
    #[must_use]
    pub const fn code(self) -> u32 {
        match self {
            Self::NoSensor => refusal::NO_SENSOR,
            Self::GoalOutOfRange => refusal::GOAL_OUT_OF_RANGE,
            Self::AlreadyArmed => refusal::ALREADY_ARMED,
            Self::BadRequest => refusal::BAD_REQUEST,
            Self::NotObserved => refusal::NOT_OBSERVED,
        }
    }
}

/// What the servo knows after a step (for the status stream).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Report {
    /// Sheets in use.
    pub sheets: usize,
    /// Measured pixel (θ, ρ) per sheet.
    pub features: LineFeatures,
    /// Goal (θ*, ρ*) per sheet.
    pub features_goal: LineFeatures,
    /// τ.
    pub tau: f64,
    /// τ*.
    pub tau_goal: f64,
    /// r, metres.
    pub distance_m: f64,
    /// Normal estimate, camera frame.
    pub normal_in_camera: Vector3<f64>,
    /// Normal estimate, world frame.
    pub normal_in_world: Vector3<f64>,
    /// λ₂/λ₃.
    pub observability: f64,
    /// cond of the Jacobian inverted this step.
    pub cond: f64,
    /// Intrinsics in use.
    pub intrinsics: [f64; 4],
    /// One-sigma of the intrinsics (self-calibration: its Cramér–Rao bound).
    pub intrinsics_std: [f64; 4],
    /// Each sheet's fitted (θ, ρ) covariance, pixels.
    pub line_covariance: [nalgebra::Matrix2<f64>; MAX_SHEETS],
    /// The face's estimated motion and the feed-forward.
    pub motion: FaceMotionStatus,
}

/// The face as the face stage found it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct FaceReady {
    /// The face's normal now, world frame: the estimator's, turned on by
    /// the face's estimated rotation over the estimator's lag when the
    /// rotation is tracked (docs/moving.md, "The normal's lag").
    pub normal_w: Vector3<f64>,
    /// The estimator's own normal (where the face was its mean age ago):
    /// what the face-motion filter measures.
    pub seen_normal_w: Vector3<f64>,
    /// That age, seconds.
    pub seen_age_s: f64,
    pub normal_c: Vector3<f64>,
    pub distance_m: f64,
    pub tau: f64,
    pub observability: f64,
}

/// What the stages of one step produced, as far as they got: the report is
/// built from it once, at the end of the step; what a stage did not reach
/// keeps the previous step's value.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Trace {
    /// Each sheet's fitted line covariance (zero where none).
    pub line_covariance: Option<[nalgebra::Matrix2<f64>; MAX_SHEETS]>,
    /// One-sigma of σ̂ as the σ stage left it.
    pub std: Option<[f64; 4]>,
    /// σ̂ as the law (or the acquisition) used it.
    pub intrinsics: Option<[f64; 4]>,
    pub features: Option<LineFeatures>,
    pub observability: Option<f64>,
    pub face: Option<FaceReady>,
    pub cond: Option<f64>,
    pub motion: Option<FaceMotionStatus>,
}

impl Report {
    /// This report updated with what the stages of a step produced.
    pub(super) fn after(mut self, t: &Trace) -> Self {
        if let Some(c) = t.line_covariance {
            self.line_covariance = c;
        }
        if let Some(std) = t.std {
            self.intrinsics_std = std;
        }
        if let Some(k) = t.intrinsics {
            self.intrinsics = k;
        }
        if let Some(f) = t.features {
            self.features = f;
        }
        if let Some(o) = t.observability {
            self.observability = o;
        }
        if let Some(f) = t.face {
            self.tau = f.tau;
            self.distance_m = f.distance_m;
            self.normal_in_camera = f.normal_c;
            self.normal_in_world = f.normal_w;
            self.observability = f.observability;
        }
        if let Some(c) = t.cond {
            self.cond = c;
        }
        if let Some(m) = t.motion {
            self.motion = m;
        }
        self
    }
}

/// What a step commands, before the report is attached.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Command {
    /// Zero twist, held at rest, in this state.
    Halt(ServoState),
    /// This twist, in this state.
    Move(CameraTwist, ServoState),
}

/// One step's result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Output {
    /// The twist to command (zero when halted).
    pub twist: CameraTwist,
    /// Stop: the twist is zero and must be held at rest.
    pub halt: bool,
    /// The state after this step.
    pub state: ServoState,
    /// Set when the sample was refused.
    pub rejection: Option<Rejection>,
    /// The servo's view after this step.
    pub report: Report,
}

impl Output {
    /// A refusal: zero twist, halt, Halted, with the servo's last report.
    #[must_use]
    pub fn refused(why: Rejection, report: Report) -> Self {
        Self {
            twist: CameraTwist::zero(),
            halt: true,
            state: ServoState::Halted,
            rejection: Some(why),
            report,
        }
    }

    /// The output of a command, with the step's report.
    pub(super) fn of(command: Command, rejection: Option<Rejection>, report: &Report) -> Self {
        let (twist, halt, state) = match command {
            Command::Halt(state) => (CameraTwist::zero(), true, state),
            Command::Move(twist, state) => (twist, false, state),
        };
        Self {
            twist,
            halt,
            state,
            rejection,
            report: *report,
        }
    }

    /// Copies the servo's part of the status (not counters or timing).
    pub fn write_status(&self, status: &mut ServoStatus) {
        let r = &self.report;
        status.state = self.state as u32;
        status.sheet_count = r.sheets as u32;
        status.features.copy_from_slice(r.features.as_slice());
        status
            .features_goal
            .copy_from_slice(r.features_goal.as_slice());
        status.tau = r.tau;
        status.tau_goal = r.tau_goal;
        status.distance_m = r.distance_m;
        status.normal_in_camera = r.normal_in_camera.into();
        status.normal_in_world = r.normal_in_world.into();
        status.observability = r.observability;
        status.intrinsics = r.intrinsics;
        status.intrinsics_std = r.intrinsics_std;
        status.cond = r.cond;
        status.face_motion = r.motion;
        status.twist_in_camera.linear_m_s = self.twist.v.into();
        status.twist_in_camera.angular_rad_s = self.twist.w.into();
    }
}
