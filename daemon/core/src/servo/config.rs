//! The `[servo]` table of reachd's config (method.md §2–8 name what each
//! key sets): the head, the goal, the gains and limits, and the settings of
//! every stage. Each sub-config validates itself next to its type; a bad
//! value is reported with its full key and range.

use crate::camera::Intrinsics;
use crate::control::{ControllerKind, IbvsVariant, KfConfig};
use crate::normal::NormalConfig;
use crate::profile::ProfileConfig;
use crate::sheet::LightSheet;
use ipc_types::MAX_SHEETS;
use nalgebra::Vector3;
use reach_config::{ConfigError, count_in_range, in_range, in_range_open_low, positive_or_inf};

/// One light sheet of the head, by calibration or by plane: the keys
/// reach-config defines for reachd and the emulator alike.
pub use reach_config::SheetSpec as SheetConfig;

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
    /// Also hold the stripe's segment centred on the face along each line
    /// (from its end points; docs/moving.md), so that a face sliding
    /// sideways stays under the stripe.
    #[serde(default)]
    pub centre_on_face: bool,
    /// What centring drives (docs/moving.md, "Centring"): `"camera"` (the
    /// camera centre, straight to where it is when the lines cross on the
    /// face's centre) or `"crossing"` (the crossing itself, towards the
    /// centre, at every step).
    #[serde(default)]
    pub centring: Centring,
}

/// What `servo.goal.centre_on_face` drives (docs/moving.md, "Centring").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Centring {
    /// The camera centre, on a straight line relative to the face to where
    /// it will be once the crossing is on the centre, at λ_t (with the
    /// quaternion law's distance, a straight reach).
    #[default]
    Camera,
    /// The crossing, towards the centre at λ_t, whatever the law's own
    /// motion does to it (the first version; the IBVS baselines keep the
    /// stripe on the face with it: `reach-bench moving`).
    Crossing,
}

impl GoalConfig {
    /// Checks every key under `key`; `sheets` features are needed.
    pub fn validate(&self, key: &str, sheets: usize) -> Result<(), ConfigError> {
        in_range_open_low(&format!("{key}.distance_m"), self.distance_m, 0.0, 100.0)?;
        in_range_open_low(&format!("{key}.tau"), self.tau, 0.0, 100.0)?;
        if self.features.len() != sheets {
            return Err(ConfigError::new(
                format!("{key}.features"),
                format!(
                    "needs one [theta_rad, rho_px] per sheet: {} sheets, {} given",
                    sheets,
                    self.features.len()
                ),
            ));
        }
        for (i, f) in self.features.iter().enumerate() {
            in_range(
                &format!("{key}.features[{i}][0]"),
                f[0],
                -core::f64::consts::PI,
                core::f64::consts::PI,
            )?;
            in_range(&format!("{key}.features[{i}][1]"), f[1], 0.0, 1e6)?;
        }
        Ok(())
    }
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

impl Gains {
    /// Checks every key under `key`.
    pub fn validate(&self, key: &str) -> Result<(), ConfigError> {
        in_range_open_low(
            &format!("{key}.translation_per_s"),
            self.translation_per_s,
            0.0,
            1000.0,
        )?;
        in_range_open_low(
            &format!("{key}.rotation_per_s"),
            self.rotation_per_s,
            0.0,
            1000.0,
        )?;
        Ok(())
    }
}

/// The roll excitation while the normal is not yet observable (one sheet).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AcquireConfig {
    /// Roll amplitude about the optical axis, radians.
    pub amplitude_rad: f64,
    /// Roll frequency, Hz.
    pub rate_hz: f64,
}

impl AcquireConfig {
    /// Checks every key under `key` (e.g. `servo.acquire`).
    pub fn validate(&self, key: &str) -> Result<(), ConfigError> {
        in_range(
            &format!("{key}.amplitude_rad"),
            self.amplitude_rad,
            0.0,
            0.5,
        )?;
        in_range_open_low(&format!("{key}.rate_hz"), self.rate_hz, 0.0, 50.0)?;
        Ok(())
    }
}

impl Default for AcquireConfig {
    fn default() -> Self {
        Self {
            amplitude_rad: 5f64.to_radians(),
            rate_hz: 0.5,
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

impl ToleranceConfig {
    /// Checks every key under `key` (e.g. `servo.tolerance`).
    pub fn validate(&self, key: &str) -> Result<(), ConfigError> {
        in_range_open_low(&format!("{key}.tau_fraction"), self.tau_fraction, 0.0, 1.0)?;
        in_range_open_low(&format!("{key}.theta_rad"), self.theta_rad, 0.0, 1.0)?;
        in_range_open_low(&format!("{key}.rho_px"), self.rho_px, 0.0, 1e4)?;
        count_in_range(
            &format!("{key}.hold_samples"),
            self.hold_samples,
            1,
            1_000_000,
        )?;
        Ok(())
    }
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
    type Err = crate::control::UnknownName;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| crate::control::UnknownName {
                given: s.to_owned(),
                choices: "known, paper, ekf",
            })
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
    /// Servo from the first sample toward `goal` (a simulation, a cell
    /// whose every start is a reach); otherwise start Disarmed and wait for
    /// an operator's Arm on `{ns}/control`.
    #[serde(default)]
    pub start_armed: bool,
    /// What to do once converged: keep servoing on the goal, or disarm.
    #[serde(default)]
    pub on_converged: OnConverged,
    /// A moving face: its motion's estimate and the feed-forward.
    #[serde(default)]
    pub motion: MotionConfig,
}

/// Tracking a face that moves (`[servo.motion]`; docs/moving.md): the
/// filter that estimates the face's motion from the stripe, which every
/// step runs, and whether the laws feed that motion forward.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MotionConfig {
    /// Run the estimators of the face's motion (off: the servo as it was
    /// before them, and the status's `face_motion` stays zero; for
    /// measuring what they cost).
    pub estimate: bool,
    /// Add the face's estimated motion to every law's twist (translation
    /// along the normal, rotation), so that relative to the face the
    /// camera moves as the law asks for a face at rest.
    pub feedforward: bool,
    /// With `feedforward`: also the face's motion along its normal and its
    /// turning (false feeds forward only its sliding, leaving the distance
    /// law plain: for measuring that law's lag).
    pub feedforward_normal: bool,
    /// The filters' white-jerk density for the distance and the sliding,
    /// m/s^(5/2): how far from constant acceleration the face may move.
    pub jerk_m_s3: f64,
    /// The same for the normal's angles, rad/s^(5/2).
    pub angular_jerk_rad_s3: f64,
    /// χ²(3) gate on the filter's innovation.
    pub gate_chi2: f64,
    /// Implausible measurements in a row that start the filter again.
    pub reset_after: u32,
    /// Updates before the filter's rates are used (at the least: also not
    /// before each rate's deviation is within twice its steady one).
    pub settle_updates: u32,
    /// A gap in the face's measurements this long starts the filter again, s.
    pub max_gap_s: f64,
    /// One sample's face distance standard deviation, m.
    pub distance_std_m: f64,
    /// One sample's face normal standard deviation about each axis across
    /// it, rad.
    pub normal_std_rad: f64,
    /// The face is unreachable when the feed-forward alone needs more than
    /// this fraction of `v_max_m_s` or `w_max_rad_s`: the servo halts
    /// (`Unreachable`) rather than chase it at saturation.
    pub reach_margin: f64,
    /// The camera's image, pixels (`[0, 0]`: not given, and the face's
    /// sliding is then never estimated): a stripe's end this far inside
    /// it is where the face ends.
    pub image_size_px: [u32; 2],
    /// How far inside the image an end must be, pixels.
    pub edge_margin_px: f64,
    /// One sample's face segment midpoint deviation along its line, m.
    pub slide_std_m: f64,
    /// One sample's chord length deviation, m (the face's turning about
    /// its normal, docs/moving.md "The turn about the normal").
    pub chord_std_m: f64,
    /// With `feedforward` and `feedforward_normal`: the camera's dither
    /// about the face's normal that makes the face's turning about it
    /// observable, amplitude rad/s (0: no dither, and that turning is
    /// then neither estimated nor fed forward).
    pub spin_dither_rad_s: f64,
    /// Its frequency, Hz.
    pub spin_dither_hz: f64,
}

impl Default for MotionConfig {
    fn default() -> Self {
        let f = crate::face_motion::FaceMotionConfig::default();
        Self {
            estimate: true,
            feedforward: false,
            feedforward_normal: true,
            jerk_m_s3: f.jerk_m_s3,
            angular_jerk_rad_s3: f.angular_jerk_rad_s3,
            gate_chi2: f.gate_chi2,
            reset_after: f.reset_after,
            settle_updates: f.settle_updates,
            max_gap_s: f.max_gap_s,
            distance_std_m: 0.00005,
            normal_std_rad: 0.002,
            reach_margin: 0.9,
            image_size_px: [0, 0],
            edge_margin_px: 3.0,
            slide_std_m: 0.0003,
            chord_std_m: 0.0004,
            spin_dither_rad_s: 0.1,
            spin_dither_hz: 1.0,
        }
    }
}

impl MotionConfig {
    /// The filter's own settings.
    #[must_use]
    pub const fn filter(&self) -> crate::face_motion::FaceMotionConfig {
        crate::face_motion::FaceMotionConfig {
            jerk_m_s3: self.jerk_m_s3,
            angular_jerk_rad_s3: self.angular_jerk_rad_s3,
            gate_chi2: self.gate_chi2,
            reset_after: self.reset_after,
            settle_updates: self.settle_updates,
            max_gap_s: self.max_gap_s,
        }
    }

    /// The turning estimator's settings.
    #[must_use]
    pub fn spin(&self) -> crate::face_spin::SpinConfig {
        crate::face_spin::SpinConfig {
            chord_std_m: self.chord_std_m,
            max_gap_s: self.max_gap_s,
            ..crate::face_spin::SpinConfig::default()
        }
    }

    /// Whether the face's turning about its normal is estimated and fed
    /// forward (with the camera's dither that makes it observable).
    #[must_use]
    pub fn spins(&self) -> bool {
        self.estimate && self.feedforward && self.feedforward_normal && self.spin_dither_rad_s > 0.0
    }

    /// Checks every key under `key` (e.g. `servo.motion`).
    pub fn validate(&self, key: &str) -> Result<(), ConfigError> {
        let k = |name: &str| format!("{key}.{name}");
        in_range_open_low(&k("jerk_m_s3"), self.jerk_m_s3, 0.0, 1000.0)?;
        in_range_open_low(
            &k("angular_jerk_rad_s3"),
            self.angular_jerk_rad_s3,
            0.0,
            1000.0,
        )?;
        in_range_open_low(&k("gate_chi2"), self.gate_chi2, 0.0, 1e6)?;
        count_in_range(&k("reset_after"), self.reset_after as usize, 1, 1000)?;
        count_in_range(
            &k("settle_updates"),
            self.settle_updates as usize,
            1,
            1_000_000,
        )?;
        in_range_open_low(&k("max_gap_s"), self.max_gap_s, 0.0, 60.0)?;
        in_range_open_low(&k("distance_std_m"), self.distance_std_m, 0.0, 1.0)?;
        in_range_open_low(&k("normal_std_rad"), self.normal_std_rad, 0.0, 1.0)?;
        in_range_open_low(&k("reach_margin"), self.reach_margin, 0.0, 1.0)?;
        count_in_range(
            &k("image_size_px[0]"),
            self.image_size_px[0] as usize,
            0,
            65_536,
        )?;
        count_in_range(
            &k("image_size_px[1]"),
            self.image_size_px[1] as usize,
            0,
            65_536,
        )?;
        in_range(&k("edge_margin_px"), self.edge_margin_px, 0.0, 1000.0)?;
        in_range_open_low(&k("slide_std_m"), self.slide_std_m, 0.0, 1.0)?;
        in_range_open_low(&k("chord_std_m"), self.chord_std_m, 0.0, 1.0)?;
        in_range(&k("spin_dither_rad_s"), self.spin_dither_rad_s, 0.0, 1.0)?;
        in_range_open_low(&k("spin_dither_hz"), self.spin_dither_hz, 0.0, 100.0)?;
        Ok(())
    }
}

/// What the servo does once converged.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OnConverged {
    /// Keep servoing on the goal (holds the pose against disturbances).
    #[default]
    Hold,
    /// Disarm: halt and wait for the next Arm.
    Disarm,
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
                centre_on_face: false,
                centring: Centring::Camera,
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
            start_armed: false,
            on_converged: OnConverged::Hold,
            motion: MotionConfig::default(),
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
            LightSheet::from_spec(s, &format!("{prefix}.sheets[{i}]"))?;
        }
        self.goal.validate(&k("goal"), self.sheets.len())?;
        self.gains.validate(&k("gains"))?;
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
        self.acquire.validate(&k("acquire"))?;
        self.tolerance.validate(&k("tolerance"))?;
        self.profile.validate(&k("profile"))?;
        self.normal.validate(&k("normal"))?;
        self.kf.validate(&k("kf"))?;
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
        self.ekf.validate(&k("ekf"))?;
        self.motion.validate(&k("motion"))?;
        if !self.motion.estimate && (self.motion.feedforward || self.goal.centre_on_face) {
            return Err(ConfigError::new(
                k("motion.estimate"),
                "feedforward and goal.centre_on_face need the motion estimated",
            ));
        }
        Ok(())
    }
}
