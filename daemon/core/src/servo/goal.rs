//! The goal and the limits, in their own types, and the operator's requests
//! that change them: arm (toward a goal), teach (the current view as the
//! goal), disarm. A refused request changes nothing.

use super::law::Model;
use super::mode::{Convergence, Mode};
use super::{Refusal, Rejection, Servo};
use crate::control::{CameraTwist, Interaction, LineFeatures, saturate};
use crate::geometry::ImageLine;
use ipc_types::{MAX_SHEETS, ServoState};
use nalgebra::Vector3;

/// Where the servo is told to go: the goal features, τ* and r*, and the
/// interaction matrix there (IBVS), once a face explains the features.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Goal {
    /// (θ*, ρ*) per sheet, pixels.
    pub features: LineFeatures,
    /// τ*.
    pub tau: f64,
    /// r*, metres.
    pub distance_m: f64,
    /// The interaction matrix at the goal.
    pub interaction: Option<Interaction>,
}

/// The twist limits and the guard on the law's output (method.md §8).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Limits {
    /// |v| limit, m/s.
    pub v_max: f64,
    /// |ω| limit, rad/s.
    pub w_max: f64,
}

impl Limits {
    /// The twist scaled, as a whole, inside the limits.
    pub fn saturated(&self, mut twist: CameraTwist) -> CameraTwist {
        saturate(&mut twist, self.v_max, self.w_max);
        twist
    }

    /// Stage 7, the guarded twist: finite, then saturated.
    pub fn guard(&self, twist: CameraTwist) -> Result<CameraTwist, Rejection> {
        if twist.is_finite() {
            Ok(self.saturated(twist))
        } else {
            Err(Rejection::Twist)
        }
    }
}

/// A pixel line from a configured (θ, ρ).
/// MoveTo's gain, per second: a pose error decays as `e^(−2t)` (inside
/// the velocity limits), 0.1 mm from 5 cm in about 3 s.
pub const MOVE_GAIN_PER_S: f64 = 2.0;

pub(super) const fn pixel_line(f: &[f64; 2]) -> ImageLine {
    ImageLine {
        theta: f[0],
        rho: f[1],
    }
}

impl Servo {
    /// The goal in use.
    #[must_use]
    pub fn goal(&self) -> ipc_types::Goal {
        let mut g = ipc_types::Goal {
            distance_m: self.goal.distance_m,
            tau: self.goal.tau,
            sheet_count: self.measure.sheet_count as u32,
            ..ipc_types::Goal::default()
        };
        for i in 0..2 * self.measure.sheet_count {
            g.features[i] = self.goal.features[i];
        }
        g
    }

    /// Disarms: the next step commands halt (state Disarmed); ends a MoveTo.
    pub const fn disarm(&mut self) {
        self.armed = false;
        self.move_target = None;
    }

    /// Starts a MoveTo: the camera driven to `target` (base frame) by the
    /// robot's pose alone, each step `v = λ R_WCᵀ (c* − c)`,
    /// `ω = λ log(R_WCᵀ R*)` with λ = [`MOVE_GAIN_PER_S`] (camera frame,
    /// saturated at the configured limits), a straight line
    /// for the centre and a geodesic for the orientation; `Converged`
    /// within 0.1 mm and 0.01°. Only while disarmed (refused armed, or
    /// without a live sensor: the loop still halts on stale input).
    pub fn move_to(
        &mut self,
        target: &ipc_types::MoveTarget,
        sensor_ok: bool,
    ) -> Result<(), Refusal> {
        if !sensor_ok || self.counters.samples_used == 0 {
            return Err(Refusal::NoSensor);
        }
        if self.armed && self.move_target.is_none() {
            return Err(Refusal::AlreadyArmed);
        }
        self.move_target = Some((
            nalgebra::UnitQuaternion::from_scaled_axis(Vector3::from(target.rotation_vector_rad)),
            Vector3::from(target.position_m),
        ));
        self.armed = true;
        self.mode = Mode::Servoing;
        self.law.interrupt();
        Ok(())
    }

    /// One MoveTo step (see [`Self::move_to`]).
    pub(super) fn moving(
        &mut self,
        checked: &super::measure::Checked<'_>,
        target: &(nalgebra::UnitQuaternion<f64>, Vector3<f64>),
    ) -> super::output::Command {
        let pose = checked.pose();
        let inv = pose.orientation.inverse();
        let dp = inv * (target.1 - pose.centre);
        let dr = (inv * target.0).scaled_axis();
        let twist = CameraTwist {
            v: dp * MOVE_GAIN_PER_S,
            w: dr * MOVE_GAIN_PER_S,
        };
        let arrived = dp.norm() < 1e-4 && dr.norm() < 0.01f64.to_radians();
        self.mode = if arrived {
            Mode::Converged
        } else {
            Mode::Servoing
        };
        let state = if arrived {
            ServoState::Converged
        } else {
            ServoState::Servoing
        };
        super::output::Command::Move(self.limits.saturated(twist), state)
    }

    /// Arms toward `goal` (`None`: the goal it holds). `sensor_ok` is the
    /// loop's judgement that samples are arriving and fresh. Refused,
    /// changing nothing: no sensor; goal out of range; armed already with
    /// another goal (arming again with the same goal is accepted).
    pub fn arm(&mut self, goal: Option<&ipc_types::Goal>, sensor_ok: bool) -> Result<(), Refusal> {
        if !sensor_ok || self.counters.samples_used == 0 {
            return Err(Refusal::NoSensor);
        }
        let Some(goal) = goal else {
            self.start_servoing();
            return Ok(());
        };
        if self.armed {
            return if *goal == self.goal() {
                Ok(())
            } else {
                Err(Refusal::AlreadyArmed)
            };
        }
        self.set_goal(goal)?;
        self.start_servoing();
        Ok(())
    }

    /// Takes the current stripe features and face distance as the goal
    /// (τ* = 1), as an operator does after jogging the robot to the pose
    /// they want. Only while disarmed.
    pub fn teach(&mut self, sensor_ok: bool) -> Result<(), Refusal> {
        if !sensor_ok || self.counters.samples_used == 0 {
            return Err(Refusal::NoSensor);
        }
        if self.armed {
            return Err(Refusal::AlreadyArmed);
        }
        if !self.distance_fresh {
            return Err(Refusal::NotObserved);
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
    fn set_goal(&mut self, goal: &ipc_types::Goal) -> Result<(), Refusal> {
        let sheets = self.measure.sheet_count;
        let finite = goal.features[..2 * sheets].iter().all(|f| f.is_finite());
        if goal.sheet_count as usize != sheets || !finite {
            return Err(Refusal::BadRequest);
        }
        let in_range = goal.distance_m > 0.0
            && goal.distance_m <= self.measure.max_range_m()
            && goal.tau > 0.0
            && goal.tau <= 100.0;
        if !in_range {
            return Err(Refusal::GoalOutOfRange);
        }
        let mut pixel = [pixel_line(&[0.0, 0.0]); MAX_SHEETS];
        for (s, p) in pixel.iter_mut().enumerate().take(sheets) {
            *p = pixel_line(&[goal.features[2 * s], goal.features[2 * s + 1]]);
        }
        let saved = (self.sigma.clone_goal(), self.goal.distance_m);
        if !self.sigma.set_goal(&pixel) {
            return Err(Refusal::GoalOutOfRange);
        }
        self.goal.distance_m = goal.distance_m;
        // A face must explain the goal (two sheets fix its normal; one sheet
        // has two roots, either will do) unless the intrinsics are estimated.
        let hint = (sheets == 1).then(Vector3::z);
        let normal = self.goal_normal(hint.as_ref());
        if normal.is_none() && !self.sigma.estimated() {
            let _ = self.sigma.set_goal(&saved.0);
            self.goal.distance_m = saved.1;
            return Err(Refusal::GoalOutOfRange);
        }
        for i in 0..2 * sheets {
            self.goal.features[i] = goal.features[i];
        }
        self.goal.tau = goal.tau;
        self.goal.interaction = match normal {
            Some(n) if sheets >= 2 => Some(self.goal_interaction_at(&n)),
            _ => None,
        };
        self.law.reset();
        self.report.features_goal = self.goal.features;
        self.report.tau_goal = self.goal.tau;
        Ok(())
    }

    pub(super) fn model(&self) -> Model<'_> {
        Model {
            sheets: self.measure.head(),
            intrinsics: &self.sigma.intrinsics,
        }
    }

    /// The interaction matrix at the goal distance on a face of normal `n`.
    pub(super) fn goal_interaction_at(&self, n: &Vector3<f64>) -> Interaction {
        let r = self.goal.distance_m;
        self.model().interaction(n, r, r)
    }

    /// The goal face normal in the camera frame implied by the goal features.
    /// With one sheet there are two roots; `hint` picks the nearer.
    pub(super) fn goal_normal(&self, hint: Option<&Vector3<f64>>) -> Option<Vector3<f64>> {
        let (sheets, goal_lines) = (self.measure.head(), &self.sigma.goal_lines_normalised);
        let roots0 = sheets[0].normals_for_line(&goal_lines[0], self.goal.distance_m)?;
        if sheets.len() == 1 {
            let h = hint?;
            return roots0
                .into_iter()
                .min_by(|a, b| (a - h).norm().total_cmp(&(b - h).norm()));
        }
        let roots1 = sheets[1].normals_for_line(&goal_lines[1], self.goal.distance_m)?;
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

    /// Where the sheets' lines will cross at the goal, relative to the
    /// camera centre there, turned into the current camera's orientation
    /// (camera frame): the goal face's crossing `X*` turned by the rotation
    /// that takes the goal normal `n*` to the current one `normal_c` (the
    /// laws turn the camera about axes across the normal, never about it).
    /// Without a goal normal (intrinsics not yet estimated) `n* = normal_c`.
    pub(super) fn goal_crossing(&self, normal_c: &Vector3<f64>) -> Option<Vector3<f64>> {
        if !self.tracker.centres_camera() {
            return None;
        }
        let n = normal_c.try_normalize(1e-9)?;
        let n_goal = self.goal_normal(Some(&n)).unwrap_or(n);
        let x =
            super::track::crossing_on_plane(self.measure.head(), &n_goal, self.goal.distance_m)?;
        Some(nalgebra::UnitQuaternion::rotation_between(&n_goal, &n)? * x)
    }

    /// The interaction matrix at the goal, once (IBVS and its Kalman filter).
    pub(super) fn ensure_goal_interaction(&mut self, normal_c: &Vector3<f64>) {
        if self.goal.interaction.is_none() {
            let n_goal = self.goal_normal(Some(normal_c)).unwrap_or(*normal_c);
            self.goal.interaction = Some(self.goal_interaction_at(&n_goal));
        }
    }
}
