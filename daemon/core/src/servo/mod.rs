//! The servo core's one entry point: `Servo::step` (method.md §2–5).
//!
//! One call per stripe sample, paired with the robot state the sample was
//! taken at, as a pipeline of typed stages: measure (profiles → lines →
//! features, points; `measure`) → estimate (normal, σ, distance; `sigma`)
//! → mode (acquiring / servoing / converged; `mode`) → law (one type per
//! controller; `law`, with the adaptive law as a wrapper) → guard
//! (finite check, saturation) → bookkeeping. It is a pure function of its
//! inputs and its own state: no clock, no I/O, no allocation after
//! `Servo::new`. The daemon, the replay and the benchmarks all call exactly
//! this function, so a recording replays bit for bit.

mod config;
mod law;
mod measure;
mod mode;
mod sigma;

pub use config::{
    AcquireConfig, Gains, GoalConfig, IntrinsicsMode, OnConverged, RotationError, ServoConfig,
    SheetConfig, ToleranceConfig,
};

use crate::camera::Intrinsics;
use crate::control::{CameraTwist, ControllerKind, Interaction, LineFeatures, saturate};
use crate::geometry::ImageLine;
use crate::intrinsics::Verdict;
use crate::intrinsics::excitation::DesignInputs;
use crate::intrinsics::model::{Face, Pose};
use crate::normal::NormalEstimator;
use crate::profile::ProfileError;
use crate::sheet::LightSheet;
use ipc_types::{Counters, MAX_SHEETS, RobotState, ServoState, ServoStatus, StripeSample};
use law::{IbvsLaw, KalmanIbvsLaw, Law, LawInputs, Model, QuaternionLaw};
use measure::{Measurement, Measurer};
use mode::{Convergence, Mode, acquisition_twist};
use nalgebra::{UnitQuaternion, Vector3};
use reach_config::ConfigError;
use sigma::Sigma;

/// One step's input: the newest stripe sample and the robot state it was taken at.
#[derive(Debug, Clone, Copy)]
pub struct Inputs<'a> {
    /// The stripe sample.
    pub sample: &'a StripeSample,
    /// The robot's report for the same instant.
    pub robot: &'a RobotState,
}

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
        status.twist_in_camera.linear_m_s = self.twist.v.into();
        status.twist_in_camera.angular_rad_s = self.twist.w.into();
    }
}

/// The servo: every stage's state, sized at construction.
#[derive(Debug, Clone)]
pub struct Servo {
    measure: Measurer,
    sigma: Sigma,
    normal: NormalEstimator,
    has_prior: bool,
    law: Law,
    goal: LineFeatures,
    tau_goal: f64,
    goal_distance_m: f64,
    goal_interaction: Option<Interaction>,
    gains: (f64, f64),
    v_max: f64,
    w_max: f64,
    damping: f64,
    acquire: AcquireConfig,
    convergence: Convergence,
    mode: Mode,
    counters: Counters,
    report: Report,
    /// Servoing only when armed; disarmed it measures and commands halt.
    armed: bool,
    on_converged: OnConverged,
    /// Whether the face distance was measured on the latest sample (Teach).
    distance_fresh: bool,
    /// Intrinsics known (goals must then be explained by a face).
    estimated_intrinsics: bool,
    max_range_m: f64,
}

/// Builds the excitation design's inputs at the current pose (each sheet's
/// measured line covariance, the sample rate) and hands them, with each
/// sheet's inlier count, to `f`.
fn with_design_inputs<R>(
    (sheets, w_max): (&[LightSheet], f64),
    (intrinsics, face): (&Intrinsics, &Face),
    (orientation, robot, fits, sample_dt): (
        &UnitQuaternion<f64>,
        &RobotState,
        &[Option<crate::profile::LineFit>; MAX_SHEETS],
        f64,
    ),
    f: impl FnOnce(&DesignInputs<'_>, [usize; MAX_SHEETS]) -> R,
) -> R {
    let mut covariances = [nalgebra::Matrix2::identity(); MAX_SHEETS];
    for (c, fit) in covariances.iter_mut().zip(fits) {
        if let Some(fit) = fit {
            *c = fit.covariance;
        }
    }
    let start = Pose {
        orientation: *orientation,
        centre: Vector3::from(robot.camera_in_world.position_m),
    };
    let inputs = DesignInputs {
        intrinsics,
        face,
        start: &start,
        sheets,
        covariances: &covariances[..sheets.len()],
        sample_rate_hz: if sample_dt > 0.0 {
            1.0 / sample_dt
        } else {
            1000.0
        },
        w_max,
    };
    f(
        &inputs,
        core::array::from_fn(|s| fits[s].map_or(0, |fit| fit.inliers)),
    )
}

fn pixel_line(f: &[f64; 2]) -> ImageLine {
    ImageLine {
        theta: f[0],
        rho: f[1],
    }
}

impl Servo {
    /// Builds the servo; every buffer is allocated here. (Longer than the
    /// stages: it is the one place every stage is built, and the goal checks
    /// need them built.)
    pub fn new(config: &ServoConfig) -> Result<Self, ConfigError> {
        config.validate("servo")?;
        let intrinsics = Intrinsics::from_array(config.intrinsics);
        let mut sheets = [LightSheet {
            normal: Vector3::z(),
            z0: 1.0,
        }; MAX_SHEETS];
        for (i, s) in config.sheets.iter().enumerate() {
            sheets[i] = s.build(&format!("servo.sheets[{i}]"))?;
        }
        let sheet_count = config.sheets.len();
        let mut goal = LineFeatures::zeros();
        let mut goal_pixel = [pixel_line(&[0.0, 0.0]); MAX_SHEETS];
        let mut goal_normalised = goal_pixel;
        for (i, f) in config.goal.features.iter().enumerate() {
            goal[2 * i] = f[0];
            goal[2 * i + 1] = f[1];
            goal_pixel[i] = pixel_line(f);
            goal_normalised[i] =
                intrinsics
                    .line_to_normalised(&goal_pixel[i])
                    .ok_or_else(|| {
                        ConfigError::new(
                            format!("servo.goal.features[{i}]"),
                            "not a valid image line",
                        )
                    })?;
        }
        let prior = config.normal_prior_in_world.map(Vector3::from);
        let law = match config.controller {
            ControllerKind::Quaternion => Law::Quaternion(QuaternionLaw {
                rotation_error: config.rotation_error,
            }),
            ControllerKind::Ibvs => Law::Ibvs(IbvsLaw {
                variant: config.ibvs_variant,
            }),
            ControllerKind::IbvsKf => Law::IbvsKf(KalmanIbvsLaw::new(config.kf)),
        };
        let mut servo = Self {
            measure: Measurer::new(sheets, sheet_count, config.max_range_m, config.profile),
            sigma: Sigma::new(
                config.intrinsics_mode,
                intrinsics,
                config.intrinsics_bound_fraction,
                config.ekf,
                goal_pixel,
                goal_normalised,
                sheet_count,
            ),
            normal: NormalEstimator::new(config.normal, prior),
            has_prior: prior.is_some(),
            law,
            goal,
            tau_goal: config.goal.tau,
            goal_distance_m: config.goal.distance_m,
            goal_interaction: None,
            gains: (config.gains.translation_per_s, config.gains.rotation_per_s),
            v_max: config.v_max_m_s,
            w_max: config.w_max_rad_s,
            damping: config.damping,
            acquire: config.acquire,
            convergence: Convergence::new(config.tolerance),
            mode: Mode::Waiting,
            counters: Counters::default(),
            report: Report::default(),
            armed: config.start_armed,
            on_converged: config.on_converged,
            distance_fresh: false,
            estimated_intrinsics: config.intrinsics_mode != IntrinsicsMode::Known,
            max_range_m: config.max_range_m,
        };
        servo.report.sheets = sheet_count;
        servo.report.features_goal = goal;
        servo.report.tau_goal = config.goal.tau;
        servo.report.intrinsics = config.intrinsics;
        // With estimated intrinsics the nominal ones need not explain the
        // goal features; the goal normal is then found once σ̂ is known.
        let estimated = config.intrinsics_mode != IntrinsicsMode::Known;
        let unexplained = || {
            ConfigError::new(
                "servo.goal.features",
                "no face normal produces these goal features at this distance",
            )
        };
        if sheet_count >= 2 {
            // Two sheets fix the goal normal: the pair of roots that agree.
            match servo.goal_normal(None) {
                Some(n) => {
                    servo.goal_interaction = Some(servo.model().interaction(
                        &n,
                        servo.goal_distance_m,
                        servo.goal_distance_m,
                    ));
                }
                None if estimated => {}
                None => return Err(unexplained()),
            }
        } else if servo.goal_normal(Some(&Vector3::z())).is_none() && !estimated {
            return Err(unexplained());
        }
        Ok(servo)
    }

    /// Rejection counters and samples used.
    #[must_use]
    pub const fn counters(&self) -> &Counters {
        &self.counters
    }

    /// The last report.
    #[must_use]
    pub const fn report(&self) -> &Report {
        &self.report
    }

    /// Whether the servo is armed.
    #[must_use]
    pub const fn armed(&self) -> bool {
        self.armed
    }

    /// The self-calibration (`ekf` mode, once started) and the acquisition
    /// motion it designed with its start time: read-only, for diagnostics.
    #[must_use]
    pub fn self_calibration(
        &self,
    ) -> Option<(
        &crate::intrinsics::SelfCalibration,
        Option<crate::intrinsics::excitation::Flight>,
    )> {
        self.sigma
            .calibration
            .as_ref()
            .map(|c| (c, self.sigma.excitation))
    }

    /// The goal in use.
    #[must_use]
    pub fn goal(&self) -> ipc_types::Goal {
        let mut g = ipc_types::Goal {
            distance_m: self.goal_distance_m,
            tau: self.tau_goal,
            sheet_count: self.measure.sheet_count as u32,
            ..ipc_types::Goal::default()
        };
        for i in 0..2 * self.measure.sheet_count {
            g.features[i] = self.goal[i];
        }
        g
    }

    /// Disarms: the next step commands halt (state Disarmed).
    pub const fn disarm(&mut self) {
        self.armed = false;
    }

    /// Arms toward `goal` (`None`: the goal it holds). `sensor_ok` is the
    /// loop's judgement that samples are arriving and fresh. Refused with a
    /// [`ipc_types::refusal`] code, changing nothing: no sensor; goal out of
    /// range; armed already with another goal (arming again with the same
    /// goal is accepted).
    pub fn arm(&mut self, goal: Option<&ipc_types::Goal>, sensor_ok: bool) -> Result<(), u32> {
        use ipc_types::refusal;
        if !sensor_ok || self.counters.samples_used == 0 {
            return Err(refusal::NO_SENSOR);
        }
        let Some(goal) = goal else {
            self.start_servoing();
            return Ok(());
        };
        if self.armed {
            return if *goal == self.goal() {
                Ok(())
            } else {
                Err(refusal::ALREADY_ARMED)
            };
        }
        self.set_goal(goal)?;
        self.start_servoing();
        Ok(())
    }

    /// Takes the current stripe features and face distance as the goal
    /// (τ* = 1), as an operator does after jogging the robot to the pose
    /// they want. Only while disarmed.
    pub fn teach(&mut self, sensor_ok: bool) -> Result<(), u32> {
        use ipc_types::refusal;
        if !sensor_ok || self.counters.samples_used == 0 {
            return Err(refusal::NO_SENSOR);
        }
        if self.armed {
            return Err(refusal::ALREADY_ARMED);
        }
        if !self.distance_fresh {
            return Err(refusal::NOT_OBSERVED);
        }
        let mut goal = ipc_types::Goal {
            distance_m: self.report.distance_m,
            tau: 1.0,
            sheet_count: self.measure.sheet_count as u32,
            ..ipc_types::Goal::default()
        };
        for i in 0..2 * self.measure.sheet_count {
            goal.features[i] = self.report.features[i];
        }
        self.set_goal(&goal)
    }

    fn start_servoing(&mut self) {
        if !self.armed {
            self.armed = true;
            self.mode = Mode::Waiting;
            self.sigma.restart_unless_identified();
            self.convergence = Convergence::new(self.convergence.tolerance());
            self.law.interrupt();
        }
    }

    /// Replaces the goal after checking it (no allocation: the loop calls it).
    fn set_goal(&mut self, goal: &ipc_types::Goal) -> Result<(), u32> {
        use ipc_types::refusal;
        let sheets = self.measure.sheet_count;
        let finite = goal.features[..2 * sheets].iter().all(|f| f.is_finite());
        if goal.sheet_count as usize != sheets || !finite {
            return Err(refusal::BAD_REQUEST);
        }
        let in_range = goal.distance_m > 0.0
            && goal.distance_m <= self.max_range_m
            && goal.tau > 0.0
            && goal.tau <= 100.0;
        if !in_range {
            return Err(refusal::GOAL_OUT_OF_RANGE);
        }
        let mut pixel = [pixel_line(&[0.0, 0.0]); MAX_SHEETS];
        for (s, p) in pixel.iter_mut().enumerate().take(sheets) {
            *p = pixel_line(&[goal.features[2 * s], goal.features[2 * s + 1]]);
        }
        let saved = (self.sigma.clone_goal(), self.goal_distance_m);
        if !self.sigma.set_goal(&pixel) {
            return Err(refusal::GOAL_OUT_OF_RANGE);
        }
        self.goal_distance_m = goal.distance_m;
        // A face must explain the goal (two sheets fix its normal; one sheet
        // has two roots, either will do) unless the intrinsics are estimated.
        let hint = (sheets == 1).then(Vector3::z);
        let normal = self.goal_normal(hint.as_ref());
        if normal.is_none() && !self.estimated_intrinsics {
            let _ = self.sigma.set_goal(&saved.0);
            self.goal_distance_m = saved.1;
            return Err(refusal::GOAL_OUT_OF_RANGE);
        }
        for i in 0..2 * sheets {
            self.goal[i] = goal.features[i];
        }
        self.tau_goal = goal.tau;
        self.goal_interaction = match normal {
            Some(n) if sheets >= 2 => Some(self.model().interaction(
                &n,
                self.goal_distance_m,
                self.goal_distance_m,
            )),
            _ => None,
        };
        self.law.reset();
        self.report.features_goal = self.goal;
        self.report.tau_goal = self.tau_goal;
        Ok(())
    }

    /// The state a halt-free output would have now.
    #[must_use]
    pub const fn state(&self) -> ServoState {
        if !self.armed {
            return ServoState::Disarmed;
        }
        match self.mode {
            Mode::Waiting => ServoState::WaitingForSensor,
            Mode::Acquiring { .. } => ServoState::Acquiring,
            Mode::Servoing => ServoState::Servoing,
            Mode::Converged => ServoState::Converged,
            Mode::NotIdentifiable => ServoState::NotIdentifiable,
        }
    }

    fn model(&self) -> Model<'_> {
        Model {
            sheets: &self.measure.sheets[..self.measure.sheet_count],
            intrinsics: &self.sigma.intrinsics,
        }
    }

    /// The goal face normal in the camera frame implied by the goal features.
    /// With one sheet there are two roots; `hint` picks the nearer.
    fn goal_normal(&self, hint: Option<&Vector3<f64>>) -> Option<Vector3<f64>> {
        let (sheets, goal_lines) = (&self.measure.sheets, &self.sigma.goal_lines_normalised);
        let roots0 = sheets[0].normals_for_line(&goal_lines[0], self.goal_distance_m)?;
        if self.measure.sheet_count == 1 {
            let h = hint?;
            return roots0
                .into_iter()
                .min_by(|a, b| (a - h).norm().total_cmp(&(b - h).norm()));
        }
        let roots1 = sheets[1].normals_for_line(&goal_lines[1], self.goal_distance_m)?;
        let mut best: Option<(f64, Vector3<f64>)> = None;
        for a in &roots0 {
            for b in &roots1 {
                let d = (a - b).norm();
                if best.is_none_or(|(bd, _)| d < bd) {
                    best = Some((d, (a + b).normalize()));
                }
            }
        }
        best.filter(|(d, _)| *d < 0.05).map(|(_, n)| n)
    }

    fn reject(&mut self, why: Rejection) -> Output {
        why.count(&mut self.counters);
        Output::refused(why, self.report)
    }

    /// One control step for one stripe sample.
    pub fn step(&mut self, inputs: &Inputs<'_>) -> Output {
        match self.try_step(inputs) {
            Ok(out) => out,
            Err(why) => match self.recover_stripe(why, inputs) {
                Some(out) => {
                    why.count(&mut self.counters);
                    out
                }
                None => self.reject(why),
            },
        }
    }

    /// Self-calibration's own motion carried the stripe off the face: the
    /// sample is refused and counted as any other, but instead of halting
    /// where the stripe is lost the camera turns back to where acquisition
    /// started (a pure rotation at the rate limit, v = 0) and the motion
    /// halves. Only for a stripe the profile lost, only while the flight is
    /// on, only with a valid robot state.
    fn recover_stripe(&mut self, why: Rejection, inputs: &Inputs<'_>) -> Option<Output> {
        let flying = self.armed
            && self.sigma.mode == IntrinsicsMode::Ekf
            && matches!(self.mode, Mode::Acquiring { .. })
            && matches!(why, Rejection::Profile(_));
        if !flying {
            return None;
        }
        let orientation = self.measure.check(inputs.sample, inputs.robot).ok()?;
        let time_s = inputs.sample.header.sim_time_ns as f64 * 1e-9;
        let flight = self.sigma.excitation.as_mut()?;
        let mut twist = flight.recover(time_s, &orientation);
        saturate(&mut twist, self.v_max, self.w_max);
        self.law.interrupt();
        Some(Output {
            twist,
            halt: false,
            state: ServoState::Acquiring,
            rejection: Some(why),
            report: self.report,
        })
    }

    /// The pipeline, in method.md's order; each stage is one call.
    fn try_step(&mut self, inputs: &Inputs<'_>) -> Result<Output, Rejection> {
        let (sample, robot) = (inputs.sample, inputs.robot);
        // Measure.
        let orientation = self.measure.check(sample, robot)?;
        let fits = self.measure.fit_lines(sample)?;
        let time_ns = sample.header.sim_time_ns;
        let time_s = time_ns as f64 * 1e-9;
        let previous_time_ns = self.measure.last_time_ns;
        if self.sigma.mode == IntrinsicsMode::Ekf {
            let sheets = &self.measure.sheets[..self.measure.sheet_count];
            self.sigma.calibrate(sheets, &orientation, robot, &fits);
            self.report.intrinsics_std = self.sigma.std;
        }
        for (c, f) in self.report.line_covariance.iter_mut().zip(&fits) {
            *c = f.map_or(nalgebra::Matrix2::zeros(), |f| f.covariance);
        }
        let m = self.measure.measure(&fits, &self.sigma.intrinsics)?;
        self.measure.last_time_ns = Some(time_ns);
        self.counters.samples_used += 1;
        self.report.features = m.features;
        self.distance_fresh = false;

        // Estimate the normal; acquire while it is not observable.
        let sample_dt = previous_time_ns.map_or(0.0, |p| time_ns.saturating_sub(p) as f64 * 1e-9);
        let Some((normal_w, observability)) =
            self.estimate_normal(&m, &orientation, robot, time_s, &fits, sample_dt)
        else {
            if !self.armed {
                return Ok(self.disarmed_output());
            }
            if self.mode == Mode::NotIdentifiable {
                return Ok(self.not_identifiable_output());
            }
            return Ok(self.acquiring(time_s, &orientation, &fits));
        };
        let normal_c = orientation.inverse() * normal_w;
        let distance = self.measure.distance(&m, &normal_c)?;
        let tau = distance / self.goal_distance_m;
        self.report.tau = tau;
        self.report.distance_m = distance;
        self.report.normal_in_camera = normal_c;
        self.report.normal_in_world = normal_w;
        self.report.observability = observability;

        self.distance_fresh = true;
        if !self.armed {
            return Ok(self.disarmed_output());
        }

        // The law, then the adaptive law around it.
        self.ensure_goal_interaction(&normal_c);
        let sheets = self.measure.sheet_count;
        let x = LawInputs::at(
            Model {
                sheets: &self.measure.sheets[..sheets],
                intrinsics: &self.sigma.intrinsics,
            },
            &m,
            robot,
            (normal_c, distance, tau),
            self,
            time_ns,
        )?;
        let line_error = x.line_error;
        let out = self.law.twist(&x, sheets)?;
        let (mut twist, cond) = if self.sigma.mode == IntrinsicsMode::Paper {
            let dt = previous_time_ns.map_or(0.0, |p| time_ns.saturating_sub(p) as f64 * 1e-9);
            self.sigma
                .adapt(
                    &out.twist,
                    &out.error,
                    &out.j_v,
                    &out.j_w,
                    &m.lines_n,
                    self.gains.1,
                    self.damping,
                    dt,
                )
                .ok_or(Rejection::Adaptation)?
        } else {
            (out.twist, out.cond)
        };
        self.report.cond = cond;
        self.report.intrinsics = self.sigma.intrinsics.to_array();

        // Guard, then bookkeeping (method.md §8).
        if !twist.is_finite() {
            return Err(Rejection::Twist);
        }
        saturate(&mut twist, self.v_max, self.w_max);
        self.mode = self
            .convergence
            .update(self.mode, tau, self.tau_goal, &line_error, sheets);
        if self.mode == Mode::Converged && self.on_converged == OnConverged::Disarm {
            self.armed = false;
            return Ok(self.disarmed_output());
        }
        Ok(Output {
            twist,
            halt: false,
            state: self.state(),
            rejection: None,
            report: self.report,
        })
    }

    /// The face normal in the world and its observability, once usable
    /// (observed, observed before, or given as a prior; and, when
    /// self-calibrating, σ̂ accepted).
    fn estimate_normal(
        &mut self,
        m: &Measurement,
        orientation: &UnitQuaternion<f64>,
        robot: &RobotState,
        time_s: f64,
        fits: &[Option<crate::profile::LineFit>; MAX_SHEETS],
        sample_dt: f64,
    ) -> Option<(Vector3<f64>, f64)> {
        let towards_face = if m.has_point(0) {
            m.mean_points[0]
        } else {
            Vector3::z()
        };
        let sheets = self.measure.sheet_count;
        let estimate =
            self.normal
                .update(time_s, orientation, &m.directions[..sheets], &towards_face);
        self.report.observability = estimate.map_or(0.0, |e| e.observability);
        let e = estimate.filter(|e| e.observed || self.normal.ever_observed() || self.has_prior)?;
        if self.sigma.mode == IntrinsicsMode::Ekf && self.armed {
            // Self-calibration: seed it with the face seen through the nominal
            // intrinsics, design the motion, and keep acquiring until the
            // bound says σ is known (or that it cannot be).
            if self.sigma.calibration.is_none() {
                self.start_calibration(
                    m,
                    orientation,
                    robot,
                    &e.normal_in_world,
                    fits,
                    sample_dt,
                    time_s,
                );
            } else if self.sigma.wants_redesign(time_s) {
                self.redesign_excitation(orientation, robot, fits, sample_dt, time_s);
            }
            match self.sigma.judge(time_s) {
                Verdict::Collecting => return None,
                Verdict::NotIdentifiable => {
                    self.mode = Mode::NotIdentifiable;
                    return None;
                }
                Verdict::Identified => {
                    // σ̂ is known: the face the solver found replaces the
                    // directions reconstructed through the nominal σ.
                    if let Some(face) = self.sigma.take_face() {
                        self.normal.restart_from(&face.normal);
                        return Some((face.normal, e.observability));
                    }
                }
            }
        }
        Some((e.normal_in_world, e.observability))
    }

    /// The disarmed output: measured and reported, zero twist with halt.
    #[must_use]
    pub fn disarmed_output(&self) -> Output {
        Output {
            twist: CameraTwist::zero(),
            halt: true,
            state: ServoState::Disarmed,
            rejection: None,
            report: self.report,
        }
    }

    /// Self-calibration's start: the face through the nominal σ, and the
    /// acquisition motion designed from here.
    #[allow(clippy::too_many_arguments)]
    fn start_calibration(
        &mut self,
        m: &Measurement,
        orientation: &UnitQuaternion<f64>,
        robot: &RobotState,
        normal_w: &Vector3<f64>,
        fits: &[Option<crate::profile::LineFit>; MAX_SHEETS],
        sample_dt: f64,
        time_s: f64,
    ) {
        let n_c = orientation.inverse() * normal_w;
        let r = if m.has_point(0) {
            n_c.dot(&m.mean_points[0])
        } else {
            self.measure.sheets[0]
                .distance_from_line(&n_c, &m.lines_n[0])
                .unwrap_or(self.goal_distance_m)
        };
        let centre = Vector3::from(robot.camera_in_world.position_m);
        let face = Face {
            normal: *normal_w,
            offset: r.abs().max(1e-3) + normal_w.dot(&centre),
        };
        let nominal = *self.sigma.nominal();
        let n = self.measure.sheet_count;
        let sigma = &mut self.sigma;
        with_design_inputs(
            (&self.measure.sheets[..n], self.w_max),
            (&nominal, &face),
            (orientation, robot, fits, sample_dt),
            |inputs, inliers| sigma.start_calibration(face, inputs, time_s, inliers),
        );
    }

    /// The acquisition motion designed again from here, on the settled
    /// estimate of σ and the face.
    fn redesign_excitation(
        &mut self,
        orientation: &UnitQuaternion<f64>,
        robot: &RobotState,
        fits: &[Option<crate::profile::LineFit>; MAX_SHEETS],
        sample_dt: f64,
        time_s: f64,
    ) {
        let Some(cal) = self.sigma.calibration.as_ref() else {
            return;
        };
        let (k, face) = (cal.intrinsics(), cal.face());
        let n = self.measure.sheet_count;
        let sigma = &mut self.sigma;
        with_design_inputs(
            (&self.measure.sheets[..n], self.w_max),
            (&k, &face),
            (orientation, robot, fits, sample_dt),
            |inputs, inliers| sigma.redesign(inputs, time_s, inliers),
        );
    }

    /// Self-calibration gave up: zero twist with halt, state NotIdentifiable.
    fn not_identifiable_output(&mut self) -> Output {
        self.report.intrinsics = self.sigma.intrinsics.to_array();
        self.report.intrinsics_std = self.sigma.std;
        self.law.interrupt();
        Output {
            twist: CameraTwist::zero(),
            halt: true,
            state: ServoState::NotIdentifiable,
            rejection: None,
            report: self.report,
        }
    }

    /// The acquisition output: a roll until the normal is observed; while
    /// self-calibrating, the designed excitation.
    fn acquiring(
        &mut self,
        time_s: f64,
        orientation: &UnitQuaternion<f64>,
        fits: &[Option<crate::profile::LineFit>; MAX_SHEETS],
    ) -> Output {
        let since_s = self.mode.acquiring_since(time_s);
        self.mode = Mode::Acquiring { since_s };
        self.report.intrinsics = self.sigma.intrinsics.to_array();
        let inliers = core::array::from_fn(|s| fits[s].map(|f| f.inliers));
        let mut twist = match self.sigma.excitation.as_mut() {
            Some(flight) if self.sigma.mode == IntrinsicsMode::Ekf => {
                flight.twist(time_s, orientation, &inliers)
            }
            _ => acquisition_twist(&self.acquire, since_s, time_s, false),
        };
        saturate(&mut twist, self.v_max, self.w_max);
        self.law.interrupt();
        Output {
            twist,
            halt: false,
            state: ServoState::Acquiring,
            rejection: None,
            report: self.report,
        }
    }

    /// The interaction matrix at the goal, once (IBVS and its Kalman filter).
    fn ensure_goal_interaction(&mut self, normal_c: &Vector3<f64>) {
        if self.goal_interaction.is_none() {
            let n_goal = self.goal_normal(Some(normal_c)).unwrap_or(*normal_c);
            let l = self
                .model()
                .interaction(&n_goal, self.goal_distance_m, self.goal_distance_m);
            self.goal_interaction = Some(l);
        }
    }
}
