//! The servo core's one entry point: `Servo::step` (method.md §2–5).
//!
//! One call per stripe sample, paired with the robot state the sample was
//! taken at, as a pipeline of typed stages, each taking the previous one's
//! value and returning its own: the checked sample (`measure::Checked`) →
//! the lines (`measure::Lines`) → the σ view (the intrinsics in use; `sigma`)
//! → the features (`measure::Measurement`) → the face (`FaceStage`: ready,
//! acquiring, or not identifiable) → the twist (one law per controller,
//! `law`, through σ's estimator) → the guarded twist (`goal::Limits`). The
//! report is built once, at the end, from what the stages produced. It is a
//! pure function of its inputs and its own state: no clock, no I/O, no
//! allocation after `Servo::new`. The daemon, the replay and the benchmarks
//! all call exactly this function, so a recording replays bit for bit.

mod config;
mod goal;
mod law;
mod measure;
mod mode;
mod output;
mod sigma;
mod track;

pub use config::{
    AcquireConfig, Centring, Gains, GoalConfig, IntrinsicsMode, MotionConfig, OnConverged,
    RotationError, ServoConfig, SheetConfig, ToleranceConfig,
};
pub use output::{Output, Refusal, Rejection, Report};

use crate::camera::Intrinsics;
use crate::control::{ControllerKind, LineFeatures};
use crate::normal::NormalEstimator;
use crate::sheet::LightSheet;
use goal::{Goal, Limits, pixel_line};
use ipc_types::{Counters, MAX_SHEETS, RobotState, ServoState, StripeSample};
use law::{IbvsLaw, KalmanIbvsLaw, Law, LawGains, LawInputs, QuaternionLaw};
use measure::{Checked, Lines, Measurement, Measurer};
use mode::{Convergence, Mode, acquisition_twist};
use nalgebra::Vector3;
use output::{Command, FaceReady, Trace};
use reach_config::ConfigError;
use sigma::{Gate, Seen, Sigma};

/// One step's input: the newest stripe sample and the robot state it was taken at.
#[derive(Debug, Clone, Copy)]
pub struct Inputs<'a> {
    /// The stripe sample.
    pub sample: &'a StripeSample,
    /// The robot's report for the same instant.
    pub robot: &'a RobotState,
}

/// Stage 5, the face: found (with its distance), or still to be acquired,
/// or not to be servoed on because σ cannot be identified.
#[derive(Debug, Clone, Copy, PartialEq)]
enum FaceStage {
    Ready(FaceReady),
    Acquiring,
    NotIdentifiable,
}

/// Stage 6's value: the law's twist through σ's estimator.
#[derive(Debug, Clone, Copy)]
struct Steering {
    twist: crate::control::CameraTwist,
    cond: f64,
    /// L − L* (θ wrapped), for the convergence test.
    line_error: LineFeatures,
}

/// The servo: every stage's state, sized at construction.
#[derive(Debug, Clone)]
pub struct Servo {
    measure: Measurer,
    sigma: Sigma,
    normal: NormalEstimator,
    has_prior: bool,
    law: Law,
    goal: Goal,
    gains: LawGains,
    limits: Limits,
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
    /// `MoveTo`'s target camera pose (R_WC, centre), while it runs.
    move_target: Option<(nalgebra::UnitQuaternion<f64>, Vector3<f64>)>,
    /// The face's motion (docs/moving.md) and what it adds to the laws.
    tracker: track::Tracker,
}

/// The configured head's sheets (the rest unused).
fn build_sheets(config: &ServoConfig) -> Result<[LightSheet; MAX_SHEETS], ConfigError> {
    let mut sheets = [LightSheet {
        normal: Vector3::z(),
        z0: 1.0,
    }; MAX_SHEETS];
    for (i, s) in config.sheets.iter().enumerate() {
        sheets[i] = LightSheet::from_spec(s, &format!("servo.sheets[{i}]"))?;
    }
    Ok(sheets)
}

/// σ's stage from the config: the goal lines in pixels and under the
/// nominal intrinsics, which must represent them.
fn build_sigma(config: &ServoConfig) -> Result<Sigma, ConfigError> {
    let intrinsics = Intrinsics::from_array(config.intrinsics);
    let mut goal_pixel = [pixel_line(&[0.0, 0.0]); MAX_SHEETS];
    let mut goal_normalised = goal_pixel;
    for (i, f) in config.goal.features.iter().enumerate() {
        goal_pixel[i] = pixel_line(f);
        goal_normalised[i] = intrinsics
            .line_to_normalised(&goal_pixel[i])
            .ok_or_else(|| {
                ConfigError::new(
                    format!("servo.goal.features[{i}]"),
                    "not a valid image line",
                )
            })?;
    }
    Ok(Sigma::new(
        config.intrinsics_mode,
        intrinsics,
        config.intrinsics_bound_fraction,
        config.ekf,
        goal_pixel,
        goal_normalised,
        config.sheets.len(),
    ))
}

fn build_law(config: &ServoConfig) -> Law {
    match config.controller {
        ControllerKind::Quaternion => Law::Quaternion(QuaternionLaw {
            rotation_error: config.rotation_error,
        }),
        ControllerKind::Ibvs => Law::Ibvs(IbvsLaw {
            variant: config.ibvs_variant,
        }),
        ControllerKind::IbvsKf => Law::IbvsKf(KalmanIbvsLaw::new(config.kf)),
    }
}

impl Servo {
    /// Builds the servo; every buffer is allocated here.
    pub fn new(config: &ServoConfig) -> Result<Self, ConfigError> {
        config.validate("servo")?;
        let sheet_count = config.sheets.len();
        let mut goal = Goal {
            features: LineFeatures::zeros(),
            tau: config.goal.tau,
            distance_m: config.goal.distance_m,
            interaction: None,
        };
        for (i, f) in config.goal.features.iter().enumerate() {
            goal.features[2 * i] = f[0];
            goal.features[2 * i + 1] = f[1];
        }
        let prior = config.normal_prior_in_world.map(Vector3::from);
        let sheets = build_sheets(config)?;
        let mut servo = Self {
            measure: Measurer::new(sheets, sheet_count, config.max_range_m, config.profile),
            sigma: build_sigma(config)?,
            normal: NormalEstimator::new(config.normal, prior),
            has_prior: prior.is_some(),
            law: build_law(config),
            goal,
            gains: LawGains {
                translation: config.gains.translation_per_s,
                rotation: config.gains.rotation_per_s,
                damping: config.damping,
            },
            limits: Limits {
                v_max: config.v_max_m_s,
                w_max: config.w_max_rad_s,
            },
            acquire: config.acquire,
            convergence: Convergence::new(config.tolerance),
            mode: Mode::Waiting,
            counters: Counters::default(),
            report: Report {
                sheets: sheet_count,
                features_goal: goal.features,
                tau_goal: config.goal.tau,
                intrinsics: config.intrinsics,
                ..Report::default()
            },
            armed: config.start_armed,
            on_converged: config.on_converged,
            distance_fresh: false,
            move_target: None,
            tracker: track::Tracker::new(
                config.motion,
                config.goal.centre_on_face,
                config.goal.centring,
                config.gains.translation_per_s,
            ),
        };
        servo.explain_goal()?;
        Ok(servo)
    }

    /// The goal features must come from a face: two sheets fix the goal
    /// normal (the pair of roots that agree), one sheet needs a root. With
    /// estimated intrinsics the nominal ones need not explain them; the goal
    /// normal is then found once σ̂ is known.
    fn explain_goal(&mut self) -> Result<(), ConfigError> {
        let explained = if self.measure.sheet_count >= 2 {
            let n = self.goal_normal(None);
            if let Some(n) = n {
                self.goal.interaction = Some(self.goal_interaction_at(&n));
            }
            n.is_some()
        } else {
            self.goal_normal(Some(&Vector3::z())).is_some()
        };
        if explained || self.sigma.estimated() {
            Ok(())
        } else {
            Err(ConfigError::new(
                "servo.goal.features",
                "no face normal produces these goal features at this distance",
            ))
        }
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
        self.sigma.self_calibration()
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

    /// The disarmed output: measured and reported, zero twist with halt.
    #[must_use]
    pub fn disarmed_output(&self) -> Output {
        Output::of(Command::Halt(ServoState::Disarmed), None, &self.report)
    }

    /// One control step for one stripe sample.
    pub fn step(&mut self, inputs: &Inputs<'_>) -> Output {
        let mut trace = Trace::default();
        let result = self.pipeline(inputs, &mut trace);
        self.report = self.report.after(&trace);
        match result {
            Ok(command) => Output::of(command, None, &self.report),
            Err(why) => {
                why.count(&mut self.counters);
                match self.recover_stripe(why, inputs) {
                    Some(command) => Output::of(command, Some(why), &self.report),
                    None => Output::refused(why, self.report),
                }
            }
        }
    }

    /// Self-calibration's own motion carried the stripe off the face: the
    /// sample is refused and counted as any other, but instead of halting
    /// where the stripe is lost the camera turns back to where acquisition
    /// started (a pure rotation at the rate limit, v = 0) and the motion
    /// halves. Only for a stripe the profile lost, only while the flight is
    /// on, only with a valid robot state.
    fn recover_stripe(&mut self, why: Rejection, inputs: &Inputs<'_>) -> Option<Command> {
        let flying = self.armed
            && self.sigma.flies()
            && matches!(self.mode, Mode::Acquiring { .. })
            && matches!(why, Rejection::Profile(_));
        if !flying {
            return None;
        }
        let c = self.measure.check(inputs.sample, inputs.robot).ok()?;
        let twist = self.sigma.recover(c.time_s, &c.orientation)?;
        self.law.interrupt();
        Some(Command::Move(
            self.limits.saturated(twist),
            ServoState::Acquiring,
        ))
    }

    /// The stages in method.md's order, each one call on the previous
    /// stage's value; `trace` records what each produced for the report.
    fn pipeline(&mut self, inputs: &Inputs<'_>, trace: &mut Trace) -> Result<Command, Rejection> {
        let checked = self.measure.check(inputs.sample, inputs.robot)?;
        if let Some(target) = self.move_target {
            // A MoveTo goes by the robot's pose alone: a stripe off the
            // surface does not stop it (a stale sample still does, in the loop).
            self.measure.accept(&checked);
            return Ok(self.moving(&checked, &target));
        }
        let lines = self.measure.fit_lines(&checked)?;
        trace.line_covariance = Some(core::array::from_fn(|s| {
            lines.fits[s].map_or_else(nalgebra::Matrix2::zeros, |f| f.covariance)
        }));
        let intrinsics = self.sigma.observe(&checked, &lines, self.measure.head());
        trace.std = Some(self.sigma.std);
        let features = self.measure.measure(&lines, &intrinsics)?;
        self.measure.accept(&checked);
        self.counters.samples_used += 1;
        trace.features = Some(features.features);
        self.distance_fresh = false;
        let face = match self.face(&checked, &lines, &features, trace)? {
            FaceStage::Ready(face) => face,
            _ if !self.armed => return Ok(Command::Halt(ServoState::Disarmed)),
            FaceStage::NotIdentifiable => return Ok(self.not_identifiable(trace)),
            FaceStage::Acquiring if self.mode == Mode::NotIdentifiable => {
                return Ok(self.not_identifiable(trace));
            }
            FaceStage::Acquiring => return Ok(self.acquiring(&checked, &lines, trace)),
        };
        trace.face = Some(face);
        self.distance_fresh = true;
        let goal_crossing = self.goal_crossing(&face.normal_c);
        let tracking = self.tracker.step(
            &checked,
            &face,
            &features,
            self.measure.head(),
            goal_crossing.as_ref(),
        );
        trace.motion = Some(tracking.status);
        if !self.armed {
            return Ok(Command::Halt(ServoState::Disarmed));
        }
        let mut twist = self.twist(&checked, &features, &face, tracking.feedforward.as_ref())?;
        trace.cond = Some(twist.cond);
        trace.intrinsics = Some(self.sigma.intrinsics.to_array());
        if let Some(ff) = tracking.feedforward {
            let (v_max, w_max) = (self.limits.v_max, self.limits.w_max);
            if let Some(status) = self.tracker.outruns(&ff, v_max, w_max) {
                // Halt and say so, never chase the face at saturation.
                trace.motion = Some(status);
                self.law.interrupt();
                return Ok(Command::Halt(ServoState::Unreachable));
            }
            twist.twist.v += ff.v;
            twist.twist.w += ff.w;
        }
        twist.twist.v += tracking.centring_m_s;
        if let Some(x) = tracking.centred_point {
            // What was set is X's velocity along the face (docs/moving.md,
            // "Centring"): the camera centre moves at that less ω × X, its
            // part along the face (the distance law sets the normal part).
            // Centring the camera centre sets only the sliding fed forward
            // at X, and ω is then the face's turning; centring the
            // crossing sets X's whole velocity, and ω is the step's.
            let w = match (tracking.centring, tracking.feedforward) {
                (Centring::Crossing, _) => twist.twist.w,
                (Centring::Camera, Some(ff)) => ff.w,
                (Centring::Camera, None) => Vector3::zeros(),
            };
            let n = face.normal_c.normalize();
            let wx = w.cross(&x);
            twist.twist.v -= wx - n * n.dot(&wx);
        }
        twist.twist.w += tracking.dither_w;
        let guarded = self.limits.guard(twist.twist)?;
        let sheets = self.measure.sheet_count;
        self.mode = self.convergence.update(
            self.mode,
            face.tau,
            self.goal.tau,
            &twist.line_error,
            sheets,
        );
        if self.mode == Mode::Converged && self.on_converged == OnConverged::Disarm {
            self.armed = false;
            return Ok(Command::Halt(ServoState::Disarmed));
        }
        Ok(Command::Move(guarded, self.state()))
    }

    /// Stage 5: the face normal in the world (observed, observed before, or
    /// given as a prior; and, when self-calibrating, σ̂ accepted) with its
    /// distance along it.
    fn face(
        &mut self,
        checked: &Checked<'_>,
        lines: &Lines,
        m: &Measurement,
        trace: &mut Trace,
    ) -> Result<FaceStage, Rejection> {
        let towards_face = if m.has_point(0) {
            m.mean_points[0]
        } else {
            Vector3::z()
        };
        let sheets = self.measure.sheet_count;
        let estimate = self.normal.update(
            checked.time_s,
            &checked.orientation,
            &m.directions[..sheets],
            &towards_face,
        );
        trace.observability = Some(estimate.map_or(0.0, |e| e.observability));
        let usable = |e: &crate::normal::NormalEstimate| {
            e.observed || self.normal.ever_observed() || self.has_prior
        };
        let Some(e) = estimate.filter(usable) else {
            return Ok(FaceStage::Acquiring);
        };
        let mut normal_w = e.normal_in_world;
        // A normal held over (not observed now) is not the scatter's.
        let mut age_s = if e.observed { e.mean_age_s } else { 0.0 };
        if self.armed {
            let seen = Seen {
                checked,
                lines,
                features: m,
                sheets: self.measure.head(),
                w_max: self.limits.w_max,
                goal_distance_m: self.goal.distance_m,
            };
            match self.sigma.gate(&seen, &e.normal_in_world) {
                Gate::Open => {}
                Gate::Identified(face) => {
                    // σ̂ is known: the face the solver found replaces the
                    // directions reconstructed through the nominal σ.
                    self.normal.restart_from(&face.normal);
                    normal_w = face.normal;
                    age_s = 0.0;
                }
                Gate::Wait => return Ok(FaceStage::Acquiring),
                Gate::NotIdentifiable => return Ok(FaceStage::NotIdentifiable),
            }
        }
        let seen_normal_w = normal_w;
        // On a turning face the scatter lags by its mean age (zero just
        // after a restart): turned on by the tracked rotation.
        let (normal_w, age_s) = self.tracker.seen_now(&normal_w, age_s);
        let normal_c = checked.orientation.inverse() * normal_w;
        let distance_m = self.measure.distance(m, &normal_c)?;
        Ok(FaceStage::Ready(FaceReady {
            normal_w,
            seen_normal_w,
            seen_age_s: age_s,
            normal_c,
            distance_m,
            tau: distance_m / self.goal.distance_m,
            observability: e.observability,
        }))
    }

    /// Stage 6: the law, then σ's estimator around it (the adaptive law).
    fn twist(
        &mut self,
        checked: &Checked<'_>,
        m: &Measurement,
        face: &FaceReady,
        face_twist: Option<&crate::control::CameraTwist>,
    ) -> Result<Steering, Rejection> {
        self.ensure_goal_interaction(&face.normal_c);
        let model = law::Model {
            sheets: self.measure.head(),
            intrinsics: &self.sigma.intrinsics,
        };
        let mut x = LawInputs::at(model, m, checked, face, (&self.goal, &self.gains))?;
        if let Some(f) = face_twist {
            // The features change with the camera's motion relative to the
            // face: what a law that learns from them (ibvs-kf) must see.
            x.robot_twist -= nalgebra::Vector6::new(f.v.x, f.v.y, f.v.z, f.w.x, f.w.y, f.w.z);
        }
        let out = self.law.twist(&x, self.measure.sheet_count)?;
        let line_error = x.line_error;
        let g = &self.gains;
        let (twist, cond) = self
            .sigma
            .adapt(&out, &m.lines_n, (g.rotation, g.damping, checked.dt_s))
            .ok_or(Rejection::Adaptation)?;
        Ok(Steering {
            twist,
            cond,
            line_error,
        })
    }

    /// Self-calibration gave up: zero twist with halt, state NotIdentifiable.
    fn not_identifiable(&mut self, trace: &mut Trace) -> Command {
        self.mode = Mode::NotIdentifiable;
        trace.intrinsics = Some(self.sigma.intrinsics.to_array());
        trace.std = Some(self.sigma.std);
        self.law.interrupt();
        Command::Halt(ServoState::NotIdentifiable)
    }

    /// The acquisition output: a roll until the normal is observed; while
    /// self-calibrating, the designed excitation.
    fn acquiring(&mut self, checked: &Checked<'_>, lines: &Lines, trace: &mut Trace) -> Command {
        let since_s = self.mode.acquiring_since(checked.time_s);
        self.mode = Mode::Acquiring { since_s };
        trace.intrinsics = Some(self.sigma.intrinsics.to_array());
        let twist = self
            .sigma
            .acquisition_twist(checked, lines)
            .unwrap_or_else(|| acquisition_twist(&self.acquire, since_s, checked.time_s));
        self.law.interrupt();
        Command::Move(self.limits.saturated(twist), ServoState::Acquiring)
    }
}

#[cfg(test)]
mod tests;
