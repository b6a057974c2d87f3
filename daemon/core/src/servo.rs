//! The servo core's one entry point: `Servo::step` (method.md §2–5).
//!
//! One call per stripe sample, paired with the robot state the sample was
//! taken at. The step validates the sample, extracts the grasping face's
//! stripe line per sheet, updates the face normal estimate, computes the
//! distance ratio and the chosen control law, and saturates the twist.
//! It is a pure function of its inputs and its own state: no clock, no I/O,
//! no allocation after `Servo::new`. The daemon, the replay and the
//! benchmarks all call exactly this function, so a recording replays bit
//! for bit.

use crate::camera::Intrinsics;
use crate::control::{
    CameraTwist, ControllerKind, FEATURES, FeatureVector, IbvsVariant, Interaction, KalmanJacobian,
    KfConfig, LineFeatures, LineJacobian, ibvs_law, interaction_matrix, quaternion_law, saturate,
};
use crate::geometry::{ImageLine, quaternion_from_wxyz, wrap_angle};
use crate::jacobian::stripe_jacobian;
use crate::normal::{NormalConfig, NormalEstimator};
use crate::profile::{ProfileConfig, ProfileError, ProfileProcessor};
use crate::sheet::LightSheet;
use ipc_types::{
    Counters, LAYOUT_VERSION, MAX_POINTS, MAX_SHEETS, RobotState, ServoState, ServoStatus,
    StripeSample,
};
use nalgebra::{Vector3, Vector6};
use reach_config::{ConfigError, count_in_range, in_range, in_range_open_low, positive_or_inf};

/// One light sheet of the head, by calibration or by plane.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct SheetConfig {
    /// Plane normal n_s in the camera frame (with `z0_m`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub normal: Option<[f64; 3]>,
    /// Plane offset z0, metres (with `normal`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub z0_m: Option<f64>,
    /// The paper's calibration (eq. 5): disparity angle α, radians.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub alpha_rad: Option<f64>,
    /// Tilt β, radians.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub beta_rad: Option<f64>,
    /// Baseline y0, metres.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub baseline_m: Option<f64>,
}

impl SheetConfig {
    /// The sheet `n_sᵀP = z0`.
    #[must_use]
    pub const fn plane(normal: [f64; 3], z0_m: f64) -> Self {
        Self {
            normal: Some(normal),
            z0_m: Some(z0_m),
            alpha_rad: None,
            beta_rad: None,
            baseline_m: None,
        }
    }

    /// Validates and builds the sheet; `key` is this entry's dotted key.
    pub fn build(&self, key: &str) -> Result<LightSheet, ConfigError> {
        let sheet = match (self.normal, self.z0_m, self.alpha_rad, self.baseline_m) {
            (Some(n), Some(z0), None, None) => LightSheet {
                normal: Vector3::from(n),
                z0,
            },
            (None, None, Some(alpha), Some(y0)) => {
                in_range_open_low(&format!("{key}.alpha_rad"), alpha, 0.0, 1.57)?;
                in_range_open_low(&format!("{key}.baseline_m"), y0, 0.0, 10.0)?;
                let beta = self.beta_rad.unwrap_or(0.0);
                in_range(&format!("{key}.beta_rad"), beta, -1.5, 1.5)?;
                LightSheet::from_calibration(alpha, beta, y0)
            }
            _ => {
                return Err(ConfigError::new(
                    key,
                    "give either `normal` and `z0_m`, or `alpha_rad`, `baseline_m` (and optionally `beta_rad`)",
                ));
            }
        };
        if !sheet.is_valid() {
            return Err(ConfigError::new(
                key,
                "the sheet needs a finite non-zero normal and z0_m > 0",
            ));
        }
        Ok(sheet)
    }
}

/// The goal as a user teaches it: desired stripe features and distance.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GoalConfig {
    /// Goal face distance r*, metres.
    pub distance_m: f64,
    /// τ*, normally 1.
    #[serde(default = "one")]
    pub tau: f64,
    /// (θ*, ρ*) per sheet, radians and pixels.
    pub features: Vec<[f64; 2]>,
}

const fn one() -> f64 {
    1.0
}

/// Gains, per second.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gains {
    /// λ_t (also IBVS's λ).
    pub translation_per_s: f64,
    /// λ_r.
    pub rotation_per_s: f64,
}

/// The roll excitation while the normal is not yet observable (one sheet).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AcquireConfig {
    /// Roll amplitude about the optical axis, radians.
    pub amplitude_rad: f64,
    /// Roll frequency, Hz.
    pub rate_hz: f64,
    /// Tilt amplitude about x and y while self-calibrating (`ekf`), radians.
    pub tilt_amplitude_rad: f64,
}

impl Default for AcquireConfig {
    fn default() -> Self {
        Self {
            amplitude_rad: 5f64.to_radians(),
            rate_hz: 0.5,
            tilt_amplitude_rad: 3f64.to_radians(),
        }
    }
}

/// When the daemon calls the task converged.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ToleranceConfig {
    /// |τ − τ*| below this fraction of |τ0 − τ*| (method.md §8).
    pub tau_fraction: f64,
    /// |θ − θ*| per sheet, radians.
    pub theta_rad: f64,
    /// |ρ − ρ*| per sheet, pixels.
    pub rho_px: f64,
    /// Consecutive samples inside the tolerance before Converged.
    pub hold_samples: usize,
}

impl Default for ToleranceConfig {
    fn default() -> Self {
        Self {
            tau_fraction: 0.02,
            theta_rad: 0.5f64.to_radians(),
            rho_px: 1.0,
            hold_samples: 50,
        }
    }
}

/// What the quaternion law's rotation servoes (method.md §5.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RotationError {
    /// The paper's literal law: ω = J_ω⁺(−λ_r (L − L*) − J_v v). While τ ≠ τ*
    /// part of L − L* is caused by the distance alone, and the law turns the
    /// camera to chase it; on a triangulating head (ρ is mostly range) this
    /// asks for large rotations and can lose the stripe.
    Paper,
    /// The same law on the range-compensated error: the model's distance-only
    /// offset L(n̂, r) − L(n̂, r*) is removed from L − L*, and J_ω is taken at
    /// r*; the translation term then cancels exactly. At τ = τ* it is the
    /// paper's law; before, rotation servoes only the orientation.
    RangeCompensated,
}

/// How the servo knows the camera intrinsics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum IntrinsicsMode {
    /// The configured intrinsics are the truth.
    Known,
    /// The paper's adaptive law (method.md §6.1): σ̂ integrated from the σ̇
    /// solved jointly with ω; quaternion controller only.
    Paper,
    /// Self-calibration of σ and the face in the world from the robot poses
    /// and the pixel lines (method.md §6.2; a sliding-window Gauss–Newton).
    Ekf,
}

impl IntrinsicsMode {
    /// Name as used on the command line and in reports.
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            Self::Known => "known",
            Self::Paper => "paper",
            Self::Ekf => "ekf",
        }
    }

    /// Every mode.
    pub const ALL: [Self; 3] = [Self::Known, Self::Paper, Self::Ekf];
}

impl core::str::FromStr for IntrinsicsMode {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| format!("`{s}` is not one of: known, paper, ekf"))
    }
}

/// Everything `Servo` needs; the `[servo]` table of reachd's config.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServoConfig {
    /// The control law.
    pub controller: ControllerKind,
    /// Where IBVS evaluates its interaction matrix.
    #[serde(default = "desired")]
    pub ibvs_variant: IbvsVariant,
    /// How intrinsics are obtained.
    #[serde(default = "known")]
    pub intrinsics_mode: IntrinsicsMode,
    /// The intrinsics (α_u, α_v, u0, v0) the servo is told, pixels.
    pub intrinsics: [f64; 4],
    /// The light sheets, in sensor order.
    pub sheets: Vec<SheetConfig>,
    /// The goal.
    pub goal: GoalConfig,
    /// Gains.
    pub gains: Gains,
    /// |v| limit, m/s (`inf`: none).
    pub v_max_m_s: f64,
    /// |ω| limit, rad/s (`inf`: none).
    pub w_max_rad_s: f64,
    /// What the quaternion law's rotation servoes.
    #[serde(default = "range_compensated")]
    pub rotation_error: RotationError,
    /// Relative damping μ of the pseudo-inverses.
    #[serde(default = "default_damping")]
    pub damping: f64,
    /// Stripe points farther than this are ignored, metres.
    #[serde(default = "default_range")]
    pub max_range_m: f64,
    /// Seed for the face normal in the world frame (e.g. the previous run's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub normal_prior_in_world: Option<[f64; 3]>,
    /// Roll excitation.
    #[serde(default)]
    pub acquire: AcquireConfig,
    /// Convergence tolerance.
    #[serde(default)]
    pub tolerance: ToleranceConfig,
    /// Profile processing.
    #[serde(default)]
    pub profile: ProfileConfig,
    /// Normal estimation.
    #[serde(default)]
    pub normal: NormalConfig,
    /// Kalman-filter Jacobian (ibvs-kf).
    #[serde(default)]
    pub kf: KfConfig,
    /// σ̂ stays within nominal × (1 ± this) (u0, v0: ± this × focal length).
    #[serde(default = "default_bounds")]
    pub intrinsics_bound_fraction: f64,
    /// Self-calibration (`intrinsics_mode = "ekf"`).
    #[serde(default)]
    pub ekf: crate::intrinsics::EkfConfig,
}

const fn default_bounds() -> f64 {
    0.5
}

const fn desired() -> IbvsVariant {
    IbvsVariant::Desired
}
const fn range_compensated() -> RotationError {
    RotationError::RangeCompensated
}
const fn known() -> IntrinsicsMode {
    IntrinsicsMode::Known
}
const fn default_damping() -> f64 {
    1e-4
}
const fn default_range() -> f64 {
    100.0
}

impl ServoConfig {
    /// method.md §7 `workcell`, given both sheets' goal features.
    #[must_use]
    pub fn workcell(goal_features: Vec<[f64; 2]>) -> Self {
        let sheets = [
            LightSheet::crossing_axis(0.05, 0.3, false),
            LightSheet::crossing_axis(0.05, 0.3, true),
        ]
        .iter()
        .take(goal_features.len())
        .map(|s| SheetConfig::plane(s.normal.into(), s.z0))
        .collect();
        Self {
            controller: ControllerKind::Quaternion,
            ibvs_variant: IbvsVariant::Desired,
            intrinsics_mode: IntrinsicsMode::Known,
            intrinsics: [600.0, 600.0, 320.0, 240.0],
            sheets,
            goal: GoalConfig {
                distance_m: 0.25,
                tau: 1.0,
                features: goal_features,
            },
            gains: Gains {
                translation_per_s: 0.5,
                rotation_per_s: 0.5,
            },
            v_max_m_s: 0.25,
            w_max_rad_s: 1.0,
            rotation_error: RotationError::RangeCompensated,
            damping: default_damping(),
            max_range_m: 5.0,
            normal_prior_in_world: None,
            acquire: AcquireConfig::default(),
            tolerance: ToleranceConfig::default(),
            profile: ProfileConfig::default(),
            normal: NormalConfig::default(),
            kf: KfConfig::default(),
            intrinsics_bound_fraction: default_bounds(),
            ekf: crate::intrinsics::EkfConfig::default(),
        }
    }

    /// Checks every key; the error names the first bad one (under `prefix`).
    pub fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        let k = |name: &str| format!("{prefix}.{name}");
        let intr = Intrinsics::from_array(self.intrinsics);
        in_range_open_low(&k("intrinsics[0]"), intr.alpha_u, 0.0, 1e6)?;
        in_range_open_low(&k("intrinsics[1]"), intr.alpha_v, 0.0, 1e6)?;
        in_range(&k("intrinsics[2]"), intr.u0, -1e6, 1e6)?;
        in_range(&k("intrinsics[3]"), intr.v0, -1e6, 1e6)?;
        count_in_range(&k("sheets (count)"), self.sheets.len(), 1, MAX_SHEETS)?;
        for (i, s) in self.sheets.iter().enumerate() {
            s.build(&format!("{prefix}.sheets[{i}]"))?;
        }
        in_range_open_low(&k("goal.distance_m"), self.goal.distance_m, 0.0, 100.0)?;
        in_range_open_low(&k("goal.tau"), self.goal.tau, 0.0, 100.0)?;
        if self.goal.features.len() != self.sheets.len() {
            return Err(ConfigError::new(
                k("goal.features"),
                format!(
                    "needs one [theta_rad, rho_px] per sheet: {} sheets, {} given",
                    self.sheets.len(),
                    self.goal.features.len()
                ),
            ));
        }
        for (i, f) in self.goal.features.iter().enumerate() {
            in_range(
                &k(&format!("goal.features[{i}][0]")),
                f[0],
                -core::f64::consts::PI,
                core::f64::consts::PI,
            )?;
            in_range(&k(&format!("goal.features[{i}][1]")), f[1], 0.0, 1e6)?;
        }
        in_range_open_low(
            &k("gains.translation_per_s"),
            self.gains.translation_per_s,
            0.0,
            1000.0,
        )?;
        in_range_open_low(
            &k("gains.rotation_per_s"),
            self.gains.rotation_per_s,
            0.0,
            1000.0,
        )?;
        positive_or_inf(&k("v_max_m_s"), self.v_max_m_s)?;
        positive_or_inf(&k("w_max_rad_s"), self.w_max_rad_s)?;
        in_range(&k("damping"), self.damping, 0.0, 1.0)?;
        in_range_open_low(&k("max_range_m"), self.max_range_m, 0.0, 1e4)?;
        if let Some(n) = self.normal_prior_in_world
            && !(n.iter().all(|c| c.is_finite()) && Vector3::from(n).norm() > 1e-9)
        {
            return Err(ConfigError::new(
                k("normal_prior_in_world"),
                "must be a finite non-zero vector",
            ));
        }
        in_range(
            &k("acquire.amplitude_rad"),
            self.acquire.amplitude_rad,
            0.0,
            0.5,
        )?;
        in_range_open_low(&k("acquire.rate_hz"), self.acquire.rate_hz, 0.0, 50.0)?;
        in_range(
            &k("acquire.tilt_amplitude_rad"),
            self.acquire.tilt_amplitude_rad,
            0.0,
            0.3,
        )?;
        in_range_open_low(
            &k("tolerance.tau_fraction"),
            self.tolerance.tau_fraction,
            0.0,
            1.0,
        )?;
        in_range_open_low(
            &k("tolerance.theta_rad"),
            self.tolerance.theta_rad,
            0.0,
            1.0,
        )?;
        in_range_open_low(&k("tolerance.rho_px"), self.tolerance.rho_px, 0.0, 1e4)?;
        count_in_range(
            &k("tolerance.hold_samples"),
            self.tolerance.hold_samples,
            1,
            1_000_000,
        )?;
        let p = &self.profile;
        in_range_open_low(
            &k("profile.split_threshold_px"),
            p.split_threshold_px,
            0.0,
            1e3,
        )?;
        in_range_open_low(
            &k("profile.inlier_threshold_px"),
            p.inlier_threshold_px,
            0.0,
            1e3,
        )?;
        in_range_open_low(
            &k("profile.outlier_threshold_px"),
            p.outlier_threshold_px,
            0.0,
            1e3,
        )?;
        count_in_range(
            &k("profile.min_segment_points"),
            p.min_segment_points,
            2,
            MAX_POINTS,
        )?;
        in_range_open_low(&k("profile.gate_theta_rad"), p.gate_theta_rad, 0.0, 4.0)?;
        in_range_open_low(&k("profile.gate_rho_px"), p.gate_rho_px, 0.0, 1e6)?;
        in_range(&k("profile.noise_floor_px"), p.noise_floor_px, 0.0, 100.0)?;
        in_range_open_low(
            &k("normal.forget_time_s"),
            self.normal.forget_time_s,
            0.0,
            1e6,
        )?;
        in_range_open_low(
            &k("normal.observability_threshold"),
            self.normal.observability_threshold,
            0.0,
            1.0,
        )?;
        let kf = &self.kf;
        in_range_open_low(&k("kf.initial_variance"), kf.initial_variance, 0.0, 1e12)?;
        in_range(&k("kf.process_variance"), kf.process_variance, 0.0, 1e12)?;
        in_range_open_low(&k("kf.theta_variance"), kf.theta_variance, 0.0, 1e12)?;
        in_range_open_low(&k("kf.rho_variance"), kf.rho_variance, 0.0, 1e12)?;
        in_range_open_low(&k("kf.tau_variance"), kf.tau_variance, 0.0, 1e12)?;
        in_range(&k("kf.min_motion"), kf.min_motion, 0.0, 1.0)?;
        in_range_open_low(
            &k("intrinsics_bound_fraction"),
            self.intrinsics_bound_fraction,
            0.0,
            0.95,
        )?;
        if self.intrinsics_mode == IntrinsicsMode::Paper
            && self.controller != ControllerKind::Quaternion
        {
            return Err(ConfigError::new(
                k("intrinsics_mode"),
                "`paper` (the adaptive law) exists for the quaternion controller only; use `known` or `ekf`",
            ));
        }
        let e = &self.ekf;
        in_range_open_low(&k("ekf.initial_fraction"), e.initial_fraction, 0.0, 1.0)?;
        in_range_open_low(&k("ekf.initial_angle_rad"), e.initial_angle_rad, 0.0, 3.0)?;
        in_range_open_low(
            &k("ekf.initial_offset_fraction"),
            e.initial_offset_fraction,
            0.0,
            10.0,
        )?;
        in_range_open_low(&k("ekf.min_theta_rad"), e.min_theta_rad, 0.0, 1.0)?;
        in_range_open_low(&k("ekf.min_rho_px"), e.min_rho_px, 0.0, 1e3)?;
        in_range_open_low(&k("ekf.gate_chi2"), e.gate_chi2, 0.0, 1e6)?;
        in_range_open_low(&k("ekf.keyframe_m"), e.keyframe_m, 0.0, 10.0)?;
        in_range_open_low(&k("ekf.keyframe_rad"), e.keyframe_rad, 0.0, 3.0)?;
        in_range_open_low(&k("ekf.converged_fraction"), e.converged_fraction, 0.0, 1.0)?;
        in_range(&k("ekf.max_acquire_s"), e.max_acquire_s, 0.0, 3600.0)?;
        count_in_range(
            &k("ekf.min_measurements"),
            e.min_measurements as usize,
            1,
            2 * crate::intrinsics::WINDOW,
        )?;
        count_in_range(&k("ekf.iterations"), e.iterations, 1, 20)?;
        Ok(())
    }
}

/// One step's input: the newest stripe sample and the robot state it was taken at.
#[derive(Debug, Clone, Copy)]
pub struct Inputs<'a> {
    /// The stripe sample.
    pub sample: &'a StripeSample,
    /// The robot's report for the same instant.
    pub robot: &'a RobotState,
}

/// Why a sample was refused. `Copy`: it reaches the hot path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Rejection {
    /// NaN/Inf in a point.
    #[error("non-finite point")]
    NonFinite,
    /// Too many points, or a sheet count that does not match the config.
    #[error("point or sheet count over capacity or not as configured")]
    Capacity,
    /// The sample's time is older than the last accepted one.
    #[error("timestamp went backwards")]
    Backwards,
    /// Written by another layout version.
    #[error("layout version mismatch")]
    Layout,
    /// The robot state is unusable (NaN, non-unit rotation).
    #[error("robot state invalid")]
    RobotState,
    /// The profile gave no usable line.
    #[error("profile: {0}")]
    Profile(ProfileError),
    /// The sample's seq or stamp did not advance: an old sample republished
    /// (judged by the loop, which owns the transport's seq and stamps).
    #[error("sample repeated (seq or stamp did not advance)")]
    Repeated,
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
    /// One-sigma of the intrinsics.
    pub intrinsics_std: [f64; 4],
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

#[derive(Debug, Clone, Copy, PartialEq)]
enum Mode {
    Waiting,
    Acquiring { since_s: f64 },
    Servoing,
    Converged,
}

/// The servo: state of every estimator and controller, sized at construction.
#[derive(Debug, Clone)]
pub struct Servo {
    controller: ControllerKind,
    ibvs_variant: IbvsVariant,
    rotation_error: RotationError,
    intrinsics_mode: IntrinsicsMode,
    intrinsics: Intrinsics,
    nominal: Intrinsics,
    bound: f64,
    calibration: Option<crate::intrinsics::IntrinsicsEkf>,
    calibration_done: bool,
    ekf_config: crate::intrinsics::EkfConfig,
    goal_pixel_lines: [ImageLine; MAX_SHEETS],
    sheets: [LightSheet; MAX_SHEETS],
    sheet_count: usize,
    goal: LineFeatures,
    goal_lines_normalised: [ImageLine; MAX_SHEETS],
    tau_goal: f64,
    goal_distance_m: f64,
    gains: (f64, f64),
    v_max: f64,
    w_max: f64,
    damping: f64,
    max_range_m: f64,
    has_prior: bool,
    acquire: AcquireConfig,
    tolerance: ToleranceConfig,
    kf_config: KfConfig,
    processors: [ProfileProcessor; MAX_SHEETS],
    normal: NormalEstimator,
    goal_interaction: Option<Interaction>,
    kf: Option<KalmanJacobian>,
    mode: Mode,
    last_time_ns: Option<u64>,
    previous: Option<(FeatureVector, u64)>,
    tau_start: Option<f64>,
    inside_tolerance: usize,
    counters: Counters,
    report: Report,
}

impl Servo {
    /// Builds the servo; every buffer is allocated here.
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
        let mut goal_lines_normalised = [ImageLine {
            theta: 0.0,
            rho: 0.0,
        }; MAX_SHEETS];
        for (i, f) in config.goal.features.iter().enumerate() {
            goal[2 * i] = f[0];
            goal[2 * i + 1] = f[1];
            goal_lines_normalised[i] = intrinsics
                .line_to_normalised(&ImageLine {
                    theta: f[0],
                    rho: f[1],
                })
                .ok_or_else(|| {
                    ConfigError::new(
                        format!("servo.goal.features[{i}]"),
                        "not a valid image line",
                    )
                })?;
        }
        let prior = config.normal_prior_in_world.map(Vector3::from);
        let mut servo = Self {
            controller: config.controller,
            ibvs_variant: config.ibvs_variant,
            rotation_error: config.rotation_error,
            intrinsics_mode: config.intrinsics_mode,
            intrinsics,
            nominal: intrinsics,
            bound: config.intrinsics_bound_fraction,
            calibration: None,
            calibration_done: false,
            ekf_config: config.ekf,
            goal_pixel_lines: core::array::from_fn(|i| {
                config.goal.features.get(i).map_or(
                    ImageLine {
                        theta: 0.0,
                        rho: 0.0,
                    },
                    |f| ImageLine {
                        theta: f[0],
                        rho: f[1],
                    },
                )
            }),
            sheets,
            sheet_count,
            goal,
            goal_lines_normalised,
            tau_goal: config.goal.tau,
            goal_distance_m: config.goal.distance_m,
            gains: (config.gains.translation_per_s, config.gains.rotation_per_s),
            v_max: config.v_max_m_s,
            w_max: config.w_max_rad_s,
            damping: config.damping,
            max_range_m: config.max_range_m,
            has_prior: prior.is_some(),
            acquire: config.acquire,
            tolerance: config.tolerance,
            kf_config: config.kf,
            processors: core::array::from_fn(|_| ProfileProcessor::new(config.profile)),
            normal: NormalEstimator::new(config.normal, prior),
            goal_interaction: None,
            kf: None,
            mode: Mode::Waiting,
            last_time_ns: None,
            previous: None,
            tau_start: None,
            inside_tolerance: 0,
            counters: Counters::default(),
            report: Report::default(),
        };
        servo.report.sheets = sheet_count;
        servo.report.features_goal = goal;
        servo.report.tau_goal = config.goal.tau;
        servo.report.intrinsics = config.intrinsics;
        // With estimated intrinsics the nominal ones need not explain the
        // goal features; the goal normal is then found once σ̂ is known.
        let estimated = config.intrinsics_mode != IntrinsicsMode::Known;
        if sheet_count >= 2 {
            // Two sheets fix the goal normal: the pair of roots that agree.
            match servo.goal_normal(None) {
                Some(n) => {
                    servo.goal_interaction = Some(servo.interaction_at(&n, servo.goal_distance_m));
                }
                None if estimated => {}
                None => {
                    return Err(ConfigError::new(
                        "servo.goal.features",
                        "no face normal produces these goal features at this distance",
                    ));
                }
            }
        } else if servo.goal_normal(Some(&Vector3::z())).is_none() && !estimated {
            return Err(ConfigError::new(
                "servo.goal.features",
                "no face normal produces these goal features at this distance",
            ));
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

    /// The state a halt-free output would have now.
    #[must_use]
    pub const fn state(&self) -> ServoState {
        match self.mode {
            Mode::Waiting => ServoState::WaitingForSensor,
            Mode::Acquiring { .. } => ServoState::Acquiring,
            Mode::Servoing => ServoState::Servoing,
            Mode::Converged => ServoState::Converged,
        }
    }

    /// The goal face normal in the camera frame implied by the goal features.
    /// With one sheet there are two roots; `hint` picks the nearer.
    fn goal_normal(&self, hint: Option<&Vector3<f64>>) -> Option<Vector3<f64>> {
        let roots0 = self.sheets[0]
            .normals_for_line(&self.goal_lines_normalised[0], self.goal_distance_m)?;
        if self.sheet_count == 1 {
            let h = hint?;
            return roots0
                .into_iter()
                .min_by(|a, b| (a - h).norm().total_cmp(&(b - h).norm()));
        }
        let roots1 = self.sheets[1]
            .normals_for_line(&self.goal_lines_normalised[1], self.goal_distance_m)?;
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

    /// Per sheet at face (n, r): J_v and J_ω stacked, and the model's pixel (θ, ρ).
    fn stacked_jacobians(
        &self,
        n: &Vector3<f64>,
        r: f64,
    ) -> Option<(LineJacobian, LineJacobian, LineFeatures)> {
        let (mut jv, mut jw, mut lines) = (
            LineJacobian::zeros(),
            LineJacobian::zeros(),
            LineFeatures::zeros(),
        );
        for s in 0..self.sheet_count {
            let j = stripe_jacobian(&self.sheets[s], n, r, Some(&self.intrinsics))?;
            jv.fixed_view_mut::<2, 3>(2 * s, 0).copy_from(&j.j_v);
            jw.fixed_view_mut::<2, 3>(2 * s, 0).copy_from(&j.j_w);
            lines[2 * s] = j.line.theta;
            lines[2 * s + 1] = j.line.rho;
        }
        Some((jv, jw, lines))
    }

    /// The paper's adaptive law (eq. 38–42): (ω, σ̇) = N⁺ (−λ_r e − J_v v)
    /// with N = (J_ω, μ); integrates σ̂ over `dt` within the plausible range.
    fn adapt(
        &mut self,
        twist: &CameraTwist,
        error: &LineFeatures,
        j_v: &LineJacobian,
        j_w: &LineJacobian,
        lines_n: &[ImageLine; MAX_SHEETS],
        dt: f64,
    ) -> Option<(CameraTwist, f64)> {
        let mut n = nalgebra::SMatrix::<f64, { 2 * MAX_SHEETS }, 7>::zeros();
        n.fixed_view_mut::<{ 2 * MAX_SHEETS }, 3>(0, 0)
            .copy_from(j_w);
        for s in 0..self.sheet_count {
            let (_, _, mu) =
                crate::intrinsics::pixel_line_jacobians(&self.intrinsics, &lines_n[s])?;
            n.fixed_view_mut::<2, 4>(2 * s, 3).copy_from(&mu);
        }
        let rhs = -error * self.gains.1 - j_v * twist.v;
        let (pinv, cond) =
            crate::linalg::damped_pinv(&n, (2 * self.sheet_count).min(7), self.damping);
        let solution = pinv * rhs;
        let w = Vector3::new(solution[0], solution[1], solution[2]);
        let mut sigma = self.intrinsics.to_array();
        for i in 0..4 {
            sigma[i] += solution[3 + i] * dt;
        }
        self.set_intrinsics(Intrinsics::from_array(sigma));
        Some((CameraTwist { v: twist.v, w }, cond))
    }

    /// Keeps σ̂ inside nominal × (1 ± bound) and refreshes what depends on it.
    fn set_intrinsics(&mut self, k: Intrinsics) {
        if !k.is_valid() {
            return;
        }
        let (n, b) = (&self.nominal, self.bound);
        let f = 0.5 * (n.alpha_u + n.alpha_v);
        self.intrinsics = Intrinsics {
            alpha_u: k
                .alpha_u
                .clamp(n.alpha_u * (1.0 - b), n.alpha_u * (1.0 + b)),
            alpha_v: k
                .alpha_v
                .clamp(n.alpha_v * (1.0 - b), n.alpha_v * (1.0 + b)),
            u0: k.u0.clamp(n.u0 - b * f, n.u0 + b * f),
            v0: k.v0.clamp(n.v0 - b * f, n.v0 + b * f),
        };
        for s in 0..self.sheet_count {
            if let Some(l) = self
                .intrinsics
                .line_to_normalised(&self.goal_pixel_lines[s])
            {
                self.goal_lines_normalised[s] = l;
            }
        }
    }

    /// Self-calibration on a keyframe: adds each sheet's pixel line, solves,
    /// and adopts the new σ̂.
    fn calibrate(
        &mut self,
        orientation: &nalgebra::UnitQuaternion<f64>,
        robot: &RobotState,
        fits: &[Option<crate::profile::LineFit>; MAX_SHEETS],
    ) {
        let centre = Vector3::from(robot.camera_in_world.position_m);
        let Some(cal) = self.calibration.as_mut() else {
            return;
        };
        if !cal.is_keyframe(orientation, &centre) {
            return;
        }
        for (s, fit) in fits.iter().enumerate().take(self.sheet_count) {
            if let Some(fit) = fit {
                let _ = cal.add(
                    &self.sheets[s],
                    (orientation, &centre),
                    &fit.line,
                    &fit.covariance,
                );
            }
        }
        // While acquiring, the loop has time to spare: iterate more.
        if self.calibration_done {
            cal.solve();
        } else {
            cal.solve_n(3 * self.ekf_config.iterations);
        }
        let k = cal.intrinsics();
        self.report.intrinsics_std = cal.intrinsics_std();
        self.set_intrinsics(k);
    }

    fn interaction_at(&self, n: &Vector3<f64>, r: f64) -> Interaction {
        self.stacked_jacobians(n, r)
            .map_or_else(Interaction::zeros, |(jv, jw, _)| {
                interaction_matrix(&jv, &jw, n, self.goal_distance_m)
            })
    }

    fn reject(&mut self, why: Rejection) -> Output {
        match why {
            Rejection::NonFinite => self.counters.rejected_non_finite += 1,
            Rejection::Capacity => self.counters.rejected_capacity += 1,
            Rejection::Backwards => self.counters.rejected_backwards += 1,
            Rejection::Layout => self.counters.rejected_layout += 1,
            Rejection::RobotState => self.counters.rejected_robot_state += 1,
            Rejection::Profile(_) => self.counters.rejected_profile += 1,
            Rejection::Repeated => self.counters.rejected_repeated += 1,
        }
        Output {
            twist: CameraTwist::zero(),
            halt: true,
            state: ServoState::Halted,
            rejection: Some(why),
            report: self.report,
        }
    }

    fn validate(&self, sample: &StripeSample, robot: &RobotState) -> Result<(), Rejection> {
        if sample.header.layout_version != LAYOUT_VERSION
            || robot.header.layout_version != LAYOUT_VERSION
        {
            return Err(Rejection::Layout);
        }
        if sample.sheet_count as usize != self.sheet_count {
            return Err(Rejection::Capacity);
        }
        for profile in &sample.sheets[..self.sheet_count] {
            let points = profile.points().ok_or(Rejection::Capacity)?;
            if !crate::profile::all_finite(points) {
                return Err(Rejection::NonFinite);
            }
        }
        if self
            .last_time_ns
            .is_some_and(|t| sample.header.sim_time_ns < t)
        {
            return Err(Rejection::Backwards);
        }
        let pose = &robot.camera_in_world;
        if quaternion_from_wxyz(&pose.orientation_wxyz).is_none()
            || !pose.position_m.iter().all(|c| c.is_finite())
        {
            return Err(Rejection::RobotState);
        }
        let t = &robot.twist_in_camera;
        if !t
            .linear_m_s
            .iter()
            .chain(&t.angular_rad_s)
            .all(|c| c.is_finite())
        {
            return Err(Rejection::RobotState);
        }
        Ok(())
    }

    /// One control step for one stripe sample.
    pub fn step(&mut self, inputs: &Inputs<'_>) -> Output {
        let (sample, robot) = (inputs.sample, inputs.robot);
        if let Err(why) = self.validate(sample, robot) {
            return self.reject(why);
        }
        let Some(orientation) = quaternion_from_wxyz(&robot.camera_in_world.orientation_wxyz)
        else {
            return self.reject(Rejection::RobotState);
        };
        let time_ns = sample.header.sim_time_ns;
        let time_s = time_ns as f64 * 1e-9;

        // Pixel lines per sheet.
        let mut fits = [None; MAX_SHEETS];
        for s in 0..self.sheet_count {
            let profile = &sample.sheets[s];
            let points = &profile.points[..profile.point_count as usize];
            match self.processors[s].process(points) {
                Ok(fit) => fits[s] = Some(fit),
                Err(e) => {
                    if e == ProfileError::TrackLost {
                        // The gate stays on a line that is gone: forget it, so
                        // the next valid profile is acquired afresh and
                        // Halted leaves by itself when the stripe returns.
                        self.processors[s].reset_tracking();
                    }
                    return self.reject(Rejection::Profile(e));
                }
            }
        }
        let previous_time_ns = self.last_time_ns;
        if self.intrinsics_mode == IntrinsicsMode::Ekf {
            self.calibrate(&orientation, robot, &fits);
        }

        // Features per sheet: the line in normalised coordinates, its 3D
        // direction, the mean stripe point.
        let mut features = LineFeatures::zeros();
        let mut lines_n = [ImageLine {
            theta: 0.0,
            rho: 0.0,
        }; MAX_SHEETS];
        let mut directions = [Vector3::zeros(); MAX_SHEETS];
        let mut mean_points = [Vector3::zeros(); MAX_SHEETS];
        for s in 0..self.sheet_count {
            let Some(fit) = fits[s] else {
                return self.reject(Rejection::Profile(ProfileError::Degenerate));
            };
            features[2 * s] = fit.line.theta;
            features[2 * s + 1] = fit.line.rho;
            let Some(line_n) = self.intrinsics.line_to_normalised(&fit.line) else {
                return self.reject(Rejection::Profile(ProfileError::Degenerate));
            };
            lines_n[s] = line_n;
            directions[s] = self.sheets[s].stripe_direction(&line_n);
            let (mut sum, mut count) = (Vector3::zeros(), 0usize);
            // pixel_to_normalised with the divisions taken once per sample.
            let k = &self.intrinsics;
            let (iu, iv) = (1.0 / k.alpha_u, 1.0 / k.alpha_v);
            for p in self.processors[s].tracked_points() {
                let (mx, my) = ((p.x - k.u0) * iu, (p.y - k.v0) * iv);
                if let Ok(point) = self.sheets[s].reverse_project(mx, my, self.max_range_m) {
                    sum += point;
                    count += 1;
                }
            }
            // No pixel reverse-projects only when the intrinsics in use are far
            // off on a grazing sheet; the distance then comes from the line.
            mean_points[s] = if count == 0 {
                Vector3::from_element(f64::NAN)
            } else {
                sum / count as f64
            };
        }
        let towards_face = if mean_points[0].iter().all(|c| c.is_finite()) {
            mean_points[0]
        } else {
            Vector3::z()
        };
        self.last_time_ns = Some(time_ns);
        self.counters.samples_used += 1;
        self.report.features = features;

        let estimate = self.normal.update(
            time_s,
            &orientation,
            &directions[..self.sheet_count],
            &towards_face,
        );
        let mut usable =
            estimate.filter(|e| e.observed || self.normal.ever_observed() || self.has_prior);
        if self.intrinsics_mode == IntrinsicsMode::Ekf
            && let Some(e) = usable
        {
            // Self-calibration: seed it with the face seen through the nominal
            // intrinsics, and keep acquiring until σ̂ has converged.
            if self.calibration.is_none() {
                let n_c = orientation.inverse() * e.normal_in_world;
                let r = if mean_points[0].iter().all(|c| c.is_finite()) {
                    n_c.dot(&mean_points[0])
                } else {
                    self.sheets[0]
                        .distance_from_line(&n_c, &lines_n[0])
                        .unwrap_or(self.goal_distance_m)
                };
                let centre = Vector3::from(robot.camera_in_world.position_m);
                let offset = r.abs().max(1e-3) + e.normal_in_world.dot(&centre);
                self.calibration = Some(crate::intrinsics::IntrinsicsEkf::new(
                    self.ekf_config,
                    &self.nominal,
                    &e.normal_in_world,
                    offset,
                ));
            }
            let since = match self.mode {
                Mode::Acquiring { since_s } => since_s,
                _ => time_s,
            };
            let converged = self
                .calibration
                .as_ref()
                .is_some_and(crate::intrinsics::IntrinsicsEkf::converged);
            if !self.calibration_done
                && !converged
                && time_s - since < self.ekf_config.max_acquire_s
            {
                usable = None;
            } else {
                self.calibration_done = true;
            }
        }
        let Some(estimate) = usable else {
            // The normal is not observable yet: roll about the optical axis.
            let since_s = match self.mode {
                Mode::Acquiring { since_s } => since_s,
                _ => time_s,
            };
            self.mode = Mode::Acquiring { since_s };
            self.report.observability = estimate.map_or(0.0, |e| e.observability);
            let omega = 2.0 * core::f64::consts::PI * self.acquire.rate_hz;
            let phase = omega * (time_s - since_s);
            let roll = self.acquire.amplitude_rad * omega * phase.cos();
            // Self-calibration needs more than a roll: add small tilts at
            // other frequencies so the stripe sweeps the face both ways.
            let (tilt_x, tilt_y) = if self.intrinsics_mode == IntrinsicsMode::Ekf {
                let a = self.acquire.tilt_amplitude_rad;
                (
                    a * 1.3 * omega * (1.3 * phase).sin(),
                    a * 0.7 * omega * (0.7 * phase).sin(),
                )
            } else {
                (0.0, 0.0)
            };
            self.report.intrinsics = self.intrinsics.to_array();
            let mut twist = CameraTwist {
                v: Vector3::zeros(),
                w: Vector3::new(tilt_x, tilt_y, roll),
            };
            saturate(&mut twist, self.v_max, self.w_max);
            self.previous = None;
            return Output {
                twist,
                halt: false,
                state: ServoState::Acquiring,
                rejection: None,
                report: self.report,
            };
        };

        let normal_w = estimate.normal_in_world;
        let normal_c = orientation.inverse() * normal_w;
        let mut distance = 0.0;
        for s in 0..self.sheet_count {
            distance += if mean_points[s].iter().all(|c| c.is_finite()) {
                normal_c.dot(&mean_points[s])
            } else {
                match self.sheets[s].distance_from_line(&normal_c, &lines_n[s]) {
                    Some(r) => r,
                    None => return self.reject(Rejection::Profile(ProfileError::TooFewPoints)),
                }
            };
        }
        distance /= self.sheet_count as f64;

        let tau = distance / self.goal_distance_m;
        self.report.tau = tau;
        self.report.distance_m = distance;
        self.report.normal_in_camera = normal_c;
        self.report.normal_in_world = normal_w;
        self.report.observability = estimate.observability;

        let mut line_error = features - self.goal;
        for s in 0..self.sheet_count {
            line_error[2 * s] = wrap_angle(line_error[2 * s]);
        }
        let mut error = FeatureVector::zeros();
        error
            .fixed_rows_mut::<{ 2 * MAX_SHEETS }>(0)
            .copy_from(&line_error);
        error[FEATURES - 1] = tau - self.tau_goal;
        let mut s_now = FeatureVector::zeros();
        s_now
            .fixed_rows_mut::<{ 2 * MAX_SHEETS }>(0)
            .copy_from(&features);
        s_now[FEATURES - 1] = tau;

        let Some((j_v, j_w, at_r)) = self.stacked_jacobians(&normal_c, distance) else {
            return self.reject(Rejection::Profile(ProfileError::Degenerate));
        };
        if self.goal_interaction.is_none() {
            let n_goal = self.goal_normal(Some(&normal_c)).unwrap_or(normal_c);
            self.goal_interaction = Some(self.interaction_at(&n_goal, self.goal_distance_m));
        }
        let goal_interaction = self.goal_interaction.unwrap_or_else(Interaction::zeros);
        let (mut twist, cond) = match self.controller {
            ControllerKind::Quaternion => {
                let (err, jv, jw) = match self.rotation_error {
                    RotationError::Paper => (line_error, j_v, j_w),
                    RotationError::RangeCompensated => {
                        let r_goal = self.goal_distance_m * self.tau_goal;
                        // One model evaluation at r* gives both the goal-distance
                        // features and J_ω there; the ones at r come from above.
                        let Some((_, jw_goal, at_goal)) = self.stacked_jacobians(&normal_c, r_goal)
                        else {
                            return self.reject(Rejection::Profile(ProfileError::Degenerate));
                        };
                        let mut err = line_error - (at_r - at_goal);
                        for s in 0..self.sheet_count {
                            err[2 * s] = wrap_angle(err[2 * s]);
                        }
                        (err, LineJacobian::zeros(), jw_goal)
                    }
                };
                let (twist, cond) = quaternion_law(
                    &normal_c,
                    tau,
                    self.tau_goal,
                    self.goal_distance_m,
                    &err,
                    &jv,
                    &jw,
                    self.gains,
                    self.sheet_count,
                    self.damping,
                );
                if self.intrinsics_mode == IntrinsicsMode::Paper {
                    let dt =
                        previous_time_ns.map_or(0.0, |p| time_ns.saturating_sub(p) as f64 * 1e-9);
                    match self.adapt(&twist, &err, &jv, &jw, &lines_n, dt) {
                        Some(adapted) => adapted,
                        None => return self.reject(Rejection::Profile(ProfileError::Degenerate)),
                    }
                } else {
                    (twist, cond)
                }
            }
            ControllerKind::Ibvs => {
                let l = match self.ibvs_variant {
                    IbvsVariant::Desired => goal_interaction,
                    IbvsVariant::Current => {
                        interaction_matrix(&j_v, &j_w, &normal_c, self.goal_distance_m)
                    }
                };
                ibvs_law(&l, &error, self.gains.0, self.sheet_count, self.damping)
            }
            ControllerKind::IbvsKf => {
                let kf = self
                    .kf
                    .get_or_insert_with(|| KalmanJacobian::new(self.kf_config, &goal_interaction));
                if let Some((previous, previous_ns)) = self.previous {
                    let dt = time_ns.saturating_sub(previous_ns) as f64 * 1e-9;
                    let t = &robot.twist_in_camera;
                    let dx = Vector6::new(
                        t.linear_m_s[0],
                        t.linear_m_s[1],
                        t.linear_m_s[2],
                        t.angular_rad_s[0],
                        t.angular_rad_s[1],
                        t.angular_rad_s[2],
                    ) * dt;
                    let mut ds = s_now - previous;
                    let mut active = [false; FEATURES];
                    for s in 0..self.sheet_count {
                        ds[2 * s] = wrap_angle(ds[2 * s]);
                        active[2 * s] = true;
                        active[2 * s + 1] = true;
                    }
                    active[FEATURES - 1] = true;
                    kf.update(&ds, &dx, &active);
                }
                ibvs_law(
                    kf.jacobian(),
                    &error,
                    self.gains.0,
                    self.sheet_count,
                    self.damping,
                )
            }
        };
        self.previous = Some((s_now, time_ns));
        self.report.cond = cond;
        self.report.intrinsics = self.intrinsics.to_array();
        if !twist.is_finite() {
            return self.reject(Rejection::Profile(ProfileError::Degenerate));
        }
        saturate(&mut twist, self.v_max, self.w_max);

        // Convergence bookkeeping (method.md §8), after the law.
        let tau_start = *self.tau_start.get_or_insert(tau);
        let tau_tol = self.tolerance.tau_fraction * (tau_start - self.tau_goal).abs().max(1e-9);
        let mut inside = (tau - self.tau_goal).abs() <= tau_tol;
        let mut outside_twice = (tau - self.tau_goal).abs() > 2.0 * tau_tol;
        for s in 0..self.sheet_count {
            let (dt, dr) = (line_error[2 * s].abs(), line_error[2 * s + 1].abs());
            inside &= dt <= self.tolerance.theta_rad && dr <= self.tolerance.rho_px;
            outside_twice |=
                dt > 2.0 * self.tolerance.theta_rad || dr > 2.0 * self.tolerance.rho_px;
        }
        self.inside_tolerance = if inside { self.inside_tolerance + 1 } else { 0 };
        self.mode = match self.mode {
            Mode::Converged if !outside_twice => Mode::Converged,
            _ if self.inside_tolerance >= self.tolerance.hold_samples => Mode::Converged,
            _ => Mode::Servoing,
        };
        Output {
            twist,
            halt: false,
            state: self.state(),
            rejection: None,
            report: self.report,
        }
    }
}
