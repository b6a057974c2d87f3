//! The control laws (method.md §5): the paper's quaternion law, classical
//! IBVS (DESIRED and CURRENT interaction matrix) and IBVS with a
//! Kalman-filtered Jacobian; whole-twist saturation.
//!
//! Feature vectors are fixed-size with room for every sheet: s = (θ₁, ρ₁,
//! θ₂, ρ₂, τ) in pixels/radians; with one sheet the second pair is zero in
//! s, s* and every Jacobian row, so it contributes nothing.

use crate::linalg::damped_pinv;
use ipc_types::MAX_SHEETS;
use nalgebra::{SMatrix, SVector, Vector3, Vector6};
use reach_config::{ConfigError, in_range, in_range_open_low};

/// Features: (θ, ρ) per sheet, then τ.
pub const FEATURES: usize = 2 * MAX_SHEETS + 1;
/// s.
pub type FeatureVector = SVector<f64, FEATURES>;
/// ∂s/∂(v, ω).
pub type Interaction = SMatrix<f64, FEATURES, 6>;
/// (θ, ρ) per sheet.
pub type LineFeatures = SVector<f64, { 2 * MAX_SHEETS }>;
/// ∂(θ, ρ)/∂v or ∂(θ, ρ)/∂ω stacked per sheet.
pub type LineJacobian = SMatrix<f64, { 2 * MAX_SHEETS }, 3>;

/// Which law computes the twist.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ControllerKind {
    /// The paper's law: translation along the estimated normal.
    Quaternion,
    /// Classical IBVS on (θ, ρ, τ).
    Ibvs,
    /// IBVS with a Kalman-filter estimate of the interaction matrix.
    IbvsKf,
}

impl ControllerKind {
    /// Name as used on the command line and in reports.
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            Self::Quaternion => "quaternion",
            Self::Ibvs => "ibvs",
            Self::IbvsKf => "ibvs-kf",
        }
    }

    /// Every controller, in the order reports list them.
    pub const ALL: [Self; 3] = [Self::Quaternion, Self::Ibvs, Self::IbvsKf];
}

/// A name that is not one of a choice's (a controller, an intrinsics mode).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{given}` is not one of: {choices}")]
pub struct UnknownName {
    /// The name given.
    pub given: String,
    /// The names accepted.
    pub choices: &'static str,
}

impl core::str::FromStr for ControllerKind {
    type Err = UnknownName;

    fn from_str(s: &str) -> Result<Self, UnknownName> {
        Self::ALL
            .into_iter()
            .find(|c| c.name() == s)
            .ok_or_else(|| UnknownName {
                given: s.to_owned(),
                choices: "quaternion, ibvs, ibvs-kf",
            })
    }
}

/// Where IBVS evaluates its interaction matrix.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum IbvsVariant {
    /// Once, at the goal (ViSP's DESIRED).
    Desired,
    /// Each tick, at the current estimate.
    Current,
}

/// A camera twist.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CameraTwist {
    /// Linear velocity of the camera centre, camera frame, m/s.
    pub v: Vector3<f64>,
    /// Angular velocity, camera frame, rad/s.
    pub w: Vector3<f64>,
}

impl CameraTwist {
    /// The zero twist.
    #[must_use]
    pub fn zero() -> Self {
        Self {
            v: Vector3::zeros(),
            w: Vector3::zeros(),
        }
    }

    /// Whether every component is finite.
    #[must_use]
    pub fn is_finite(&self) -> bool {
        self.v.iter().chain(self.w.iter()).all(|c| c.is_finite())
    }

    /// From a stacked (v, ω).
    #[must_use]
    pub fn from_stacked(x: &Vector6<f64>) -> Self {
        Self {
            v: Vector3::new(x[0], x[1], x[2]),
            w: Vector3::new(x[3], x[4], x[5]),
        }
    }
}

/// Scales the whole twist so |v| ≤ v_max and |ω| ≤ ω_max; never per axis,
/// which would bend the direction of motion. Returns the scale applied.
pub fn saturate(twist: &mut CameraTwist, v_max: f64, w_max: f64) -> f64 {
    let mut scale: f64 = 1.0;
    let (nv, nw) = (twist.v.norm(), twist.w.norm());
    if nv > v_max {
        scale = scale.min(v_max / nv);
    }
    if nw > w_max {
        scale = scale.min(w_max / nw);
    }
    if scale < 1.0 {
        twist.v *= scale;
        twist.w *= scale;
    }
    scale
}

/// The paper's law (eq. 30–35): v = λ_t r* (τ − τ*) n / |n|²,
/// ω = J_ω⁺ (−λ_r (L − L*) − J_v v). Returns the twist and cond(J_ω).
#[must_use]
pub fn quaternion_law(
    normal: &Vector3<f64>,
    tau: f64,
    tau_goal: f64,
    goal_distance_m: f64,
    line_error: &LineFeatures,
    j_v: &LineJacobian,
    j_w: &LineJacobian,
    gains: (f64, f64),
    sheets: usize,
    damping: f64,
) -> (CameraTwist, f64) {
    let (lambda_t, lambda_r) = gains;
    let v = normal * (lambda_t * goal_distance_m * (tau - tau_goal) / normal.norm_squared());
    let rhs = -line_error * lambda_r - j_v * v;
    let (pinv, cond) = damped_pinv(j_w, (2 * sheets).min(3), damping);
    (CameraTwist { v, w: pinv * rhs }, cond)
}

/// IBVS: twist = −λ L⁺ (s − s*). Returns the twist and cond(L).
#[must_use]
pub fn ibvs_law(
    interaction: &Interaction,
    error: &FeatureVector,
    gain: f64,
    sheets: usize,
    damping: f64,
) -> (CameraTwist, f64) {
    let (pinv, cond) = damped_pinv(interaction, (2 * sheets + 1).min(6), damping);
    (CameraTwist::from_stacked(&(pinv * error * -gain)), cond)
}

/// Stacks [[J_v, J_ω], [∂τ/∂v, 0]].
#[must_use]
pub fn interaction_matrix(
    j_v: &LineJacobian,
    j_w: &LineJacobian,
    normal: &Vector3<f64>,
    goal_distance_m: f64,
) -> Interaction {
    let mut l = Interaction::zeros();
    l.fixed_view_mut::<{ 2 * MAX_SHEETS }, 3>(0, 0)
        .copy_from(j_v);
    l.fixed_view_mut::<{ 2 * MAX_SHEETS }, 3>(0, 3)
        .copy_from(j_w);
    let jt = crate::jacobian::tau_jacobian(normal, goal_distance_m);
    l.fixed_view_mut::<1, 3>(FEATURES - 1, 0).copy_from(&jt);
    l
}

/// Noise model of the Kalman-filter Jacobian estimator. The rows of the
/// interaction matrix differ in scale by orders of magnitude (ρ rows in
/// px/m, θ rows in rad/m, the τ row near 1/r*), so the state noise is given
/// relative to each row's size at the goal, ‖L*_i‖²; the measurement noise is
/// the feature's own, in its units. The random walk is per second, so the
/// filter behaves the same at any loop rate.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KfConfig {
    /// Initial variance of every Jacobian entry, relative to ‖L*_i‖².
    pub initial_variance: f64,
    /// Random-walk variance per second of every entry, relative to
    /// ‖L*_i‖² (Q = q Δt ‖L*_i‖² I).
    pub process_variance_per_s: f64,
    /// Measurement variance of Δθ, rad².
    pub theta_variance: f64,
    /// Measurement variance of Δρ, px².
    pub rho_variance: f64,
    /// Measurement variance of Δτ.
    pub tau_variance: f64,
    /// Updates are skipped when |Δx| is below this (no information).
    pub min_motion: f64,
}

impl KfConfig {
    /// Checks every key under `key` (e.g. `servo.kfconfig`).
    pub fn validate(&self, key: &str) -> Result<(), ConfigError> {
        let kf = self;
        in_range_open_low(
            &format!("{key}.initial_variance"),
            kf.initial_variance,
            0.0,
            1e12,
        )?;
        in_range(
            &format!("{key}.process_variance_per_s"),
            kf.process_variance_per_s,
            0.0,
            1e12,
        )?;
        in_range_open_low(
            &format!("{key}.theta_variance"),
            kf.theta_variance,
            0.0,
            1e12,
        )?;
        in_range_open_low(&format!("{key}.rho_variance"), kf.rho_variance, 0.0, 1e12)?;
        in_range_open_low(&format!("{key}.tau_variance"), kf.tau_variance, 0.0, 1e12)?;
        in_range(&format!("{key}.min_motion"), kf.min_motion, 0.0, 1.0)?;
        Ok(())
    }
}

impl Default for KfConfig {
    fn default() -> Self {
        Self {
            // Chosen by `reach-bench compare --tune` on tuning seeds never
            // evaluated (bench/results/tuning.md); only P0/R and Q/R matter.
            initial_variance: 0.1,
            process_variance_per_s: 0.1,
            theta_variance: 1e-4,
            rho_variance: 1.0,
            tau_variance: 1e-4,
            min_motion: 1e-9,
        }
    }
}

/// The Kalman-filter Jacobian (Zhou et al. 2019; Qian & Su 2002).
///
/// The state is vec(Ĵ) row-stacked; the measurement Δs = (I ⊗ Δxᵀ) vec(Ĵ) + ν.
/// With a block-diagonal initial covariance, Q and diagonal R the filter
/// stays block-diagonal, so it is run exactly as one 6-state filter per
/// feature row: the same estimate as the full filter at a fraction of the cost.
#[derive(Debug, Clone)]
pub struct KalmanJacobian {
    config: KfConfig,
    rows: SMatrix<f64, FEATURES, 6>,
    covariances: [SMatrix<f64, 6, 6>; FEATURES],
    /// ‖L*_i‖² per row: the unit of the state noise.
    scale: [f64; FEATURES],
}

impl KalmanJacobian {
    /// Starts from `initial` (the goal interaction matrix).
    #[must_use]
    pub fn new(config: KfConfig, initial: &Interaction) -> Self {
        let mut scale = [0.0; FEATURES];
        for (i, s) in scale.iter_mut().enumerate() {
            // A zero row (an unused sheet) keeps a tiny, finite unit.
            *s = initial.row(i).norm_squared().max(1e-12);
        }
        Self {
            config,
            rows: *initial,
            covariances: core::array::from_fn(|i| {
                SMatrix::<f64, 6, 6>::identity() * (config.initial_variance * scale[i])
            }),
            scale,
        }
    }

    /// The current estimate Ĵ.
    #[must_use]
    pub const fn jacobian(&self) -> &Interaction {
        &self.rows
    }

    /// One predict/update with the feature change `ds` over the camera
    /// displacement `dx` (twist × Δt) taken in `dt_s` seconds. `active`
    /// masks the feature rows in use.
    pub fn update(
        &mut self,
        ds: &FeatureVector,
        dx: &Vector6<f64>,
        dt_s: f64,
        active: &[bool; FEATURES],
    ) {
        if dx.norm().partial_cmp(&self.config.min_motion) != Some(core::cmp::Ordering::Greater)
            || !ds.iter().all(|c| c.is_finite())
            || !(dt_s.is_finite() && dt_s >= 0.0)
        {
            return;
        }
        let c = &self.config;
        for i in 0..FEATURES {
            if !active[i] {
                continue;
            }
            let r = if i == FEATURES - 1 {
                c.tau_variance
            } else if i % 2 == 0 {
                c.theta_variance
            } else {
                c.rho_variance
            };
            let q = c.process_variance_per_s * dt_s * self.scale[i];
            let p = self.covariances[i] + SMatrix::<f64, 6, 6>::identity() * q;
            let pdx = p * dx;
            let s = dx.dot(&pdx) + r;
            let gain = pdx / s;
            let predicted = self.rows.row(i).transpose().dot(dx);
            let innovation = ds[i] - predicted;
            let row = self.rows.row(i).transpose() + gain * innovation;
            self.rows.set_row(i, &row.transpose());
            let updated = p - gain * pdx.transpose();
            // Keep the covariance symmetric against round-off.
            self.covariances[i] = (updated + updated.transpose()) * 0.5;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn saturation_scales_the_whole_twist() {
        let mut t = CameraTwist {
            v: Vector3::new(0.3, 0.4, 0.0),
            w: Vector3::new(0.0, 0.0, 0.5),
        };
        let s = saturate(&mut t, 0.25, 1.0);
        assert!((s - 0.5).abs() < 1e-12);
        assert!((t.v.norm() - 0.25).abs() < 1e-12);
        // Direction kept.
        assert!((t.v.normalize() - Vector3::new(0.6, 0.8, 0.0)).norm() < 1e-12);
        assert!((t.w.z - 0.25).abs() < 1e-12);
        let mut t = CameraTwist {
            v: Vector3::new(0.0, 0.0, 1.0),
            w: Vector3::new(4.0, 0.0, 0.0),
        };
        saturate(&mut t, 0.25, 1.0);
        assert!((t.w.norm() - 1.0).abs() < 1e-12 && (t.v.norm() - 0.25).abs() < 1e-12);
    }

    #[test]
    fn quaternion_translation_is_along_the_normal_and_drives_tau_exponentially() {
        let n = Vector3::new(0.2, -0.1, 1.0).normalize();
        let (twist, _) = quaternion_law(
            &n,
            3.0,
            1.0,
            0.25,
            &LineFeatures::zeros(),
            &LineJacobian::zeros(),
            &LineJacobian::zeros(),
            (0.5, 0.5),
            1,
            1e-6,
        );
        assert!(twist.v.cross(&n).norm() < 1e-12);
        // τ̇ = −nᵀv / r* = −λ (τ − τ*).
        let tau_dot = -n.dot(&twist.v) / 0.25;
        assert!((tau_dot + 0.5 * 2.0).abs() < 1e-12);
    }

    #[test]
    fn kalman_jacobian_converges_to_a_constant_jacobian_whatever_the_row_scale() {
        // Rows 10⁴ apart in size (θ-like, ρ-like, τ-like), started 40 % off:
        // relative state noise makes every row learn alike.
        let mut truth = Interaction::zeros();
        for (i, scale) in [(0, 0.05), (1, 400.0), (4, 4.0)] {
            for j in 0..6 {
                truth[(i, j)] = (((i * 5 + j * 3) % 7) as f64 * 0.3 - 0.9) * scale;
            }
        }
        let mut kf = KalmanJacobian::new(
            KfConfig {
                process_variance_per_s: 0.0,
                theta_variance: 1e-12,
                rho_variance: 1e-12,
                tau_variance: 1e-12,
                ..KfConfig::default()
            },
            &(truth * 0.6),
        );
        let active = [true, true, false, false, true];
        let mut seed = 1u64;
        for _ in 0..200 {
            let mut dx = Vector6::zeros();
            for k in 0..6 {
                seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
                dx[k] = ((seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 0.2;
            }
            let ds = truth * dx;
            kf.update(&ds, &dx, 1e-3, &active);
        }
        for i in [0, 1, 4] {
            let err = (kf.jacobian().row(i) - truth.row(i)).norm() / truth.row(i).norm();
            assert!(err < 1e-3, "row {i} relative error {err}");
        }
    }

    #[test]
    fn kalman_process_noise_is_per_second() {
        // The same 10 ms without information at 1 kHz and at 100 Hz grows
        // the covariance alike, so results do not depend on the loop rate.
        let initial = Interaction::from_element(1.0);
        let config = KfConfig {
            initial_variance: 1e-6,
            process_variance_per_s: 1.0,
            ..KfConfig::default()
        };
        let mut grown = [0.0; 2];
        for (g, (n, dt)) in grown.iter_mut().zip([(10, 1e-3), (1, 1e-2)]) {
            let mut kf = KalmanJacobian::new(config, &initial);
            let dx = Vector6::new(1e-6, 0.0, 0.0, 0.0, 0.0, 0.0);
            for _ in 0..n {
                // A measurement with enormous noise: prediction only.
                kf.config.rho_variance = 1e30;
                kf.config.theta_variance = 1e30;
                kf.config.tau_variance = 1e30;
                kf.update(&(initial * dx), &dx, dt, &[true; FEATURES]);
            }
            *g = kf.covariances[1][(1, 1)];
        }
        assert!((grown[0] - grown[1]).abs() < 1e-9 * grown[1], "{grown:?}");
        assert!((grown[0] - (1e-6 + 1e-2) * 6.0).abs() < 1e-6, "{grown:?}");
    }
}
