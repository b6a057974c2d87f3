//! Stage 6, the twist: the law (method.md §5): one type per controller, each owning
//! its own state: the paper's quaternion law (translation along the
//! estimated normal, rotation on the line error), classical IBVS on
//! (θ, ρ, τ), and IBVS with a Kalman-filter interaction matrix.

use super::config::RotationError;
use super::measure::{Checked, Measurement};
use super::output::FaceReady;
use super::{Goal, Rejection};
use crate::camera::Intrinsics;
use crate::control::{
    CameraTwist, FEATURES, FeatureVector, IbvsVariant, Interaction, KalmanJacobian, KfConfig,
    LineFeatures, LineJacobian, ibvs_law, interaction_matrix, quaternion_law,
};
use crate::geometry::wrap_angle;
use crate::jacobian::stripe_jacobian;
use crate::sheet::LightSheet;
use ipc_types::MAX_SHEETS;
use nalgebra::{Vector3, Vector6};

/// The stripe model at the intrinsics in use (method.md §4).
#[derive(Debug, Clone, Copy)]
pub(super) struct Model<'a> {
    pub sheets: &'a [LightSheet],
    pub intrinsics: &'a Intrinsics,
}

impl Model<'_> {
    /// Per sheet at face (n, r): J_v and J_ω stacked, and the model's pixel (θ, ρ).
    pub fn stacked(
        &self,
        n: &Vector3<f64>,
        r: f64,
    ) -> Option<(LineJacobian, LineJacobian, LineFeatures)> {
        let (mut jv, mut jw, mut lines) = (
            LineJacobian::zeros(),
            LineJacobian::zeros(),
            LineFeatures::zeros(),
        );
        for (s, sheet) in self.sheets.iter().enumerate() {
            let j = stripe_jacobian(sheet, n, r, Some(self.intrinsics))?;
            jv.fixed_view_mut::<2, 3>(2 * s, 0).copy_from(&j.j_v);
            jw.fixed_view_mut::<2, 3>(2 * s, 0).copy_from(&j.j_w);
            lines[2 * s] = j.line.theta;
            lines[2 * s + 1] = j.line.rho;
        }
        Some((jv, jw, lines))
    }

    /// The interaction matrix at face (n, r), τ normalised by r*.
    pub fn interaction(&self, n: &Vector3<f64>, r: f64, goal_distance_m: f64) -> Interaction {
        self.stacked(n, r)
            .map_or_else(Interaction::zeros, |(jv, jw, _)| {
                interaction_matrix(&jv, &jw, n, goal_distance_m)
            })
    }
}

/// The laws' gains, per second, and the relative damping μ of their
/// pseudo-inverses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct LawGains {
    /// λ_t (also IBVS's λ).
    pub translation: f64,
    /// λ_r.
    pub rotation: f64,
    pub damping: f64,
}

/// What every law sees in one step.
#[derive(Debug, Clone, Copy)]
pub(super) struct LawInputs<'a> {
    pub model: Model<'a>,
    /// n̂ in the camera frame.
    pub normal_c: Vector3<f64>,
    pub tau: f64,
    pub tau_goal: f64,
    pub goal_distance_m: f64,
    /// L − L* (θ wrapped) and the full error (L − L*, τ − τ*).
    pub line_error: LineFeatures,
    pub error: FeatureVector,
    /// The features now (L, τ), for the Kalman filter.
    pub s_now: FeatureVector,
    /// J_v, J_ω and the model's features at (n̂, r).
    pub j_v: LineJacobian,
    pub j_w: LineJacobian,
    pub at_r: LineFeatures,
    /// The interaction matrix at the goal.
    pub goal_interaction: Interaction,
    /// The robot's measured camera twist (v, ω).
    pub robot_twist: Vector6<f64>,
    pub time_ns: u64,
    pub gains: (f64, f64),
    pub damping: f64,
}

impl<'a> LawInputs<'a> {
    /// Errors, features and Jacobians at the face the face stage found
    /// (method.md §4–5).
    pub fn at(
        model: Model<'a>,
        m: &Measurement,
        checked: &Checked<'_>,
        face: &FaceReady,
        (goal, gains): (&Goal, &LawGains),
    ) -> Result<Self, Rejection> {
        let sheets = model.sheets.len();
        let mut line_error = m.features - goal.features;
        for s in 0..sheets {
            line_error[2 * s] = wrap_angle(line_error[2 * s]);
        }
        let mut error = FeatureVector::zeros();
        error
            .fixed_rows_mut::<{ 2 * MAX_SHEETS }>(0)
            .copy_from(&line_error);
        error[FEATURES - 1] = face.tau - goal.tau;
        let mut s_now = FeatureVector::zeros();
        s_now
            .fixed_rows_mut::<{ 2 * MAX_SHEETS }>(0)
            .copy_from(&m.features);
        s_now[FEATURES - 1] = face.tau;
        let (j_v, j_w, at_r) = model
            .stacked(&face.normal_c, face.distance_m)
            .ok_or(Rejection::Jacobian)?;
        let t = &checked.robot.twist_in_camera;
        Ok(Self {
            model,
            normal_c: face.normal_c,
            tau: face.tau,
            tau_goal: goal.tau,
            goal_distance_m: goal.distance_m,
            line_error,
            error,
            s_now,
            j_v,
            j_w,
            at_r,
            goal_interaction: goal.interaction.unwrap_or_else(Interaction::zeros),
            robot_twist: Vector6::from(t.to_array()),
            time_ns: checked.time_ns,
            gains: (gains.translation, gains.rotation),
            damping: gains.damping,
        })
    }
}

/// What a law returns: the twist, the condition number of what it inverted,
/// and the rotation error and Jacobians it used (for the adaptive law).
#[derive(Debug, Clone, Copy)]
pub(super) struct LawOutput {
    pub twist: CameraTwist,
    pub cond: f64,
    pub error: LineFeatures,
    pub j_v: LineJacobian,
    pub j_w: LineJacobian,
}

impl LawOutput {
    /// An IBVS law's output: `interaction` inverted on the feature error,
    /// with the line error and Jacobians of the inputs.
    fn ibvs(interaction: &Interaction, x: &LawInputs<'_>, sheets: usize) -> Self {
        let (twist, cond) = ibvs_law(interaction, &x.error, x.gains.0, sheets, x.damping);
        Self {
            twist,
            cond,
            error: x.line_error,
            j_v: x.j_v,
            j_w: x.j_w,
        }
    }
}

/// The paper's quaternion law.
#[derive(Debug, Clone, Copy)]
pub(super) struct QuaternionLaw {
    pub rotation_error: RotationError,
}

impl QuaternionLaw {
    fn twist(self, x: &LawInputs<'_>, sheets: usize) -> Result<LawOutput, Rejection> {
        let (error, j_v, j_w) = match self.rotation_error {
            RotationError::Paper => (x.line_error, x.j_v, x.j_w),
            RotationError::RangeCompensated => {
                let r_goal = x.goal_distance_m * x.tau_goal;
                // One model evaluation at r* gives both the goal-distance
                // features and J_ω there; the ones at r come from the inputs.
                let (_, jw_goal, at_goal) = x
                    .model
                    .stacked(&x.normal_c, r_goal)
                    .ok_or(Rejection::Jacobian)?;
                let mut error = x.line_error - (x.at_r - at_goal);
                for s in 0..sheets {
                    error[2 * s] = wrap_angle(error[2 * s]);
                }
                (error, LineJacobian::zeros(), jw_goal)
            }
        };
        let (twist, cond) = quaternion_law(
            &x.normal_c,
            x.tau,
            x.tau_goal,
            x.goal_distance_m,
            &error,
            &j_v,
            &j_w,
            x.gains,
            sheets,
            x.damping,
        );
        Ok(LawOutput {
            twist,
            cond,
            error,
            j_v,
            j_w,
        })
    }
}

/// IBVS on (θ, ρ, τ) with the goal's or the current interaction matrix.
#[derive(Debug, Clone, Copy)]
pub(super) struct IbvsLaw {
    pub variant: IbvsVariant,
}

impl IbvsLaw {
    fn twist(self, x: &LawInputs<'_>, sheets: usize) -> LawOutput {
        let l = match self.variant {
            IbvsVariant::Desired => x.goal_interaction,
            IbvsVariant::Current => {
                interaction_matrix(&x.j_v, &x.j_w, &x.normal_c, x.goal_distance_m)
            }
        };
        LawOutput::ibvs(&l, x, sheets)
    }
}

/// IBVS with the interaction matrix estimated by a Kalman filter from the
/// feature changes and the robot's measured motion.
#[derive(Debug, Clone)]
pub(super) struct KalmanIbvsLaw {
    config: KfConfig,
    filter: Option<KalmanJacobian>,
    /// The features and time of the previous servo step.
    previous: Option<(FeatureVector, u64)>,
}

impl KalmanIbvsLaw {
    pub const fn new(config: KfConfig) -> Self {
        Self {
            config,
            filter: None,
            previous: None,
        }
    }

    fn twist(&mut self, x: &LawInputs<'_>, sheets: usize) -> LawOutput {
        let kf = self
            .filter
            .get_or_insert_with(|| KalmanJacobian::new(self.config, &x.goal_interaction));
        if let Some((previous, previous_ns)) = self.previous {
            let dt = x.time_ns.saturating_sub(previous_ns) as f64 * 1e-9;
            let mut ds = x.s_now - previous;
            let mut active = [false; FEATURES];
            for s in 0..sheets {
                ds[2 * s] = wrap_angle(ds[2 * s]);
                active[2 * s] = true;
                active[2 * s + 1] = true;
            }
            active[FEATURES - 1] = true;
            kf.update(&ds, &(x.robot_twist * dt), dt, &active);
        }
        self.previous = Some((x.s_now, x.time_ns));
        LawOutput::ibvs(kf.jacobian(), x, sheets)
    }
}

/// The configured law.
// One servo holds one law for its lifetime, inline: a box would only add an
// indirection to the hot path.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub(super) enum Law {
    Quaternion(QuaternionLaw),
    Ibvs(IbvsLaw),
    IbvsKf(KalmanIbvsLaw),
}

impl Law {
    /// The twist for this step.
    pub fn twist(&mut self, x: &LawInputs<'_>, sheets: usize) -> Result<LawOutput, Rejection> {
        match self {
            Self::Quaternion(q) => q.twist(x, sheets),
            Self::Ibvs(l) => Ok(l.twist(x, sheets)),
            Self::IbvsKf(l) => Ok(l.twist(x, sheets)),
        }
    }

    /// Forget everything learnt for the old goal (a new goal).
    pub fn reset(&mut self) {
        if let Self::IbvsKf(l) = self {
            l.filter = None;
            l.previous = None;
        }
    }

    /// Forget what depends on consecutive servo steps (after acquiring).
    pub const fn interrupt(&mut self) {
        if let Self::IbvsKf(l) = self {
            l.previous = None;
        }
    }
}
