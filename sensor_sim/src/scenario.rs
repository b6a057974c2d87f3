//! Scenario files (method.md §7): the scene, the head, the start and goal,
//! the noise and the robot, as TOML in `config/scenarios/`, plus a seeded
//! generator of workcell-like cases. Every key is validated; the error
//! names the key and the allowed range.
//!
//! The world frame is the goal camera frame: the goal pose is the identity,
//! the grasping face is `n*ᵀX = r*`, and the start camera centre lies on the
//! face normal through the goal centre at τ0 · r* from the face, rotated by
//! `start.angle_rad` about `start.axis` (an axis of the goal camera frame).

use crate::head::{Camera, Sheet, SheetSpec, build_sheet, fit_line};
use crate::rng::Rng;
use crate::robot::RobotConfig;
use crate::scene::Renderer;
use crate::scene::{Face, NoiseConfig, box_faces};
use nalgebra::{Unit, UnitQuaternion, Vector3};
use reach_config::{
    ConfigError, HandEyeSpec, count_in_range, in_range, in_range_open_low, positive_or_inf,
};

fn quat(wxyz: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        wxyz[0], wxyz[1], wxyz[2], wxyz[3],
    ))
}

/// The camera.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// Image width and height, pixels.
    pub image_size: [u32; 2],
    /// True intrinsics (α_u, α_v, u0, v0): what renders the image.
    pub intrinsics: [f64; 4],
    /// The initial guess the daemon starts from when intrinsics are estimated
    /// (`paper`, `ekf`); with `known` it is told `intrinsics`.
    pub nominal_intrinsics: [f64; 4],
    /// `[camera.laser]`: the line as camera frames show it (`--camera shm`;
    /// defaults when absent).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub laser: Option<crate::camera::LaserImage>,
    /// `[camera.sensor]`: the image sensor (`--camera shm`; defaults when absent).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensor: Option<crate::camera::SensorConfig>,
}

/// The object.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectConfig {
    /// `box` (a box whose front face is the grasping face) or `plane` (unbounded).
    pub kind: String,
    /// Edge of the grasping face, metres (box).
    #[serde(default = "default_face")]
    pub face_size_m: f64,
    /// Depth of the box, metres.
    #[serde(default = "default_depth")]
    pub depth_m: f64,
    /// `[object.motion]`: how the object moves (absent: it stands still).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub motion: Option<MotionConfig>,
}

/// `[object.motion]`: the object's rigid motion in the world (issue 26,
/// docs/moving.md, "The emulator's moving object"). Every point X of the
/// object moves to `R(t) (X − pivot) + pivot + velocity · s(t)` with
/// `R(t) = exp([angular_velocity · s(t)]×)`: a translation along
/// `velocity_m_s` and a rotation about the axis through `pivot_m`, both
/// scaled by one profile's travel `s(t) = ∫ f`, f the speed's fraction of
/// its full value:
///
/// - `constant`: f = 1 from `start_s` on;
/// - `ramp`: f rises linearly from 0 to 1 over `ramp_s`, then stays 1;
/// - `stop_and_go`: f = 1 for the first half of each `period_s`, 0 for the
///   second (velocity steps);
/// - `sinusoid`: f = sin(2π (t − start) / period_s): the object sways about
///   where it started.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MotionConfig {
    /// Full linear velocity, world frame, m/s.
    pub velocity_m_s: [f64; 3],
    /// Full angular velocity, world frame, rad/s.
    pub angular_velocity_rad_s: [f64; 3],
    /// The point the rotation is about, world frame, metres.
    pub pivot_m: [f64; 3],
    /// `constant`, `ramp`, `stop_and_go` or `sinusoid`.
    pub profile: String,
    /// When the motion starts, sim seconds.
    pub start_s: f64,
    /// `ramp`: the time to full speed, seconds.
    pub ramp_s: f64,
    /// `stop_and_go` and `sinusoid`: the period, seconds.
    pub period_s: f64,
}

impl Default for MotionConfig {
    fn default() -> Self {
        Self {
            velocity_m_s: [0.0; 3],
            angular_velocity_rad_s: [0.0; 3],
            pivot_m: [0.0; 3],
            profile: "constant".into(),
            start_s: 0.0,
            ramp_s: 1.0,
            period_s: 4.0,
        }
    }
}

impl MotionConfig {
    /// The profile's travel s(t) = ∫₀ᵗ f: seconds at full speed.
    #[must_use]
    pub fn travel(&self, t_s: f64) -> f64 {
        let t = (t_s - self.start_s).max(0.0);
        match self.profile.as_str() {
            "ramp" => {
                if t < self.ramp_s {
                    0.5 * t * t / self.ramp_s
                } else {
                    t - 0.5 * self.ramp_s
                }
            }
            "stop_and_go" => {
                let p = self.period_s;
                let whole = (t / p).floor();
                whole * 0.5 * p + (t - whole * p).min(0.5 * p)
            }
            "sinusoid" => {
                let p = self.period_s;
                p / std::f64::consts::TAU * (1.0 - (std::f64::consts::TAU * t / p).cos())
            }
            _ => t,
        }
    }

    /// The speed's fraction f(t) of its full value (the travel's rate).
    #[must_use]
    pub fn rate(&self, t_s: f64) -> f64 {
        let t = t_s - self.start_s;
        if t < 0.0 {
            return 0.0;
        }
        match self.profile.as_str() {
            "ramp" => (t / self.ramp_s).min(1.0),
            "stop_and_go" => {
                let p = self.period_s;
                if t - (t / p).floor() * p < 0.5 * p {
                    1.0
                } else {
                    0.0
                }
            }
            "sinusoid" => (std::f64::consts::TAU * t / self.period_s).sin(),
            _ => 1.0,
        }
    }

    /// The object's displacement at `t_s`: X ↦ R X + p.
    #[must_use]
    pub fn displacement(&self, t_s: f64) -> (UnitQuaternion<f64>, Vector3<f64>) {
        let s = self.travel(t_s);
        let r = UnitQuaternion::from_scaled_axis(Vector3::from(self.angular_velocity_rad_s) * s);
        let pivot = Vector3::from(self.pivot_m);
        (r, pivot - r * pivot + Vector3::from(self.velocity_m_s) * s)
    }

    /// Checks every key (under `object.motion`).
    ///
    /// # Errors
    /// The first bad key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let k = |name: &str| format!("object.motion.{name}");
        for i in 0..3 {
            in_range(
                &format!("{}[{i}]", k("velocity_m_s")),
                self.velocity_m_s[i],
                -2.0,
                2.0,
            )?;
            in_range(
                &format!("{}[{i}]", k("angular_velocity_rad_s")),
                self.angular_velocity_rad_s[i],
                -2.0,
                2.0,
            )?;
            in_range(
                &format!("{}[{i}]", k("pivot_m")),
                self.pivot_m[i],
                -100.0,
                100.0,
            )?;
        }
        if !matches!(
            self.profile.as_str(),
            "constant" | "ramp" | "stop_and_go" | "sinusoid"
        ) {
            return Err(ConfigError::new(
                k("profile"),
                format!(
                    "`{}` is not one of: constant, ramp, stop_and_go, sinusoid",
                    self.profile
                ),
            ));
        }
        in_range(&k("start_s"), self.start_s, 0.0, 3600.0)?;
        in_range_open_low(&k("ramp_s"), self.ramp_s, 0.0, 3600.0)?;
        in_range_open_low(&k("period_s"), self.period_s, 0.0, 3600.0)?;
        Ok(())
    }
}

const fn default_face() -> f64 {
    0.4
}
const fn default_depth() -> f64 {
    0.2
}

/// The goal.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioGoal {
    /// r*, metres.
    pub distance_m: f64,
    /// Face normal in the goal camera frame (normalised on load).
    pub normal_in_goal: [f64; 3],
}

/// The start.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioStart {
    /// τ0.
    pub tau: f64,
    /// Rotation axis from the goal orientation, goal camera frame.
    pub axis: [f64; 3],
    /// Rotation angle, radians.
    pub angle_rad: f64,
}

/// The gains the launcher hands to the daemon, per second.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlGains {
    /// λ_t (also IBVS's λ).
    pub translation_per_s: f64,
    /// λ_r.
    pub rotation_per_s: f64,
}

/// The control settings the launcher hands to the daemon for this scenario.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioControl {
    /// Control rate, Hz (one sample per tick in lockstep).
    pub rate_hz: f64,
    /// λ_t and λ_r.
    pub gains: ControlGains,
    /// |v| limit of the daemon, m/s.
    pub v_max_m_s: f64,
    /// |ω| limit of the daemon, rad/s.
    pub w_max_rad_s: f64,
    /// Convergence tolerance on ρ, pixels.
    #[serde(default = "default_rho_tol")]
    pub tolerance_rho_px: f64,
    /// Convergence tolerance on θ, radians.
    #[serde(default = "default_theta_tol")]
    pub tolerance_theta_rad: f64,
    /// Profile split threshold, pixels (small images need small thresholds).
    #[serde(default = "default_split")]
    pub split_threshold_px: f64,
    /// Inlier threshold, pixels.
    #[serde(default = "default_inlier")]
    pub inlier_threshold_px: f64,
    /// Tracking gate on ρ, pixels.
    #[serde(default = "default_gate_rho")]
    pub gate_rho_px: f64,
    /// Self-calibration ends once every intrinsic's Cramér–Rao bound is
    /// below this fraction of its value (the rig's tolerance on σ).
    #[serde(default = "default_intrinsics_tolerance")]
    pub intrinsics_tolerance_fraction: f64,
    /// ... or is declared not identifiable after this long, seconds.
    #[serde(default = "default_acquire_max")]
    pub acquire_max_s: f64,
    /// Largest tilt of the designed acquisition motion, radians (what the
    /// face's extent around the stripe allows).
    #[serde(default = "default_excitation_tilt")]
    pub excitation_max_tilt_rad: f64,
    /// How far the stripe may sweep across the face during it, as a
    /// fraction of its distance (the face's extent around the stripe).
    #[serde(default = "default_excitation_shift")]
    pub excitation_max_shift_fraction: f64,
    /// Feed the face's estimated motion forward (reachd's
    /// `servo.motion.feedforward`; docs/moving.md): for a moving object.
    #[serde(default)]
    pub feedforward: bool,
    /// Hold the stripe centred on the face (reachd's
    /// `servo.goal.centre_on_face`).
    #[serde(default)]
    pub centre_on_face: bool,
    /// The normal estimator's memory, seconds (reachd's
    /// `servo.normal.forget_time_s`): short for a face that turns.
    #[serde(default = "default_normal_forget")]
    pub normal_forget_time_s: f64,
}

const fn default_normal_forget() -> f64 {
    5.0
}

const fn default_excitation_shift() -> f64 {
    0.3
}

const fn default_intrinsics_tolerance() -> f64 {
    1e-3
}
const fn default_acquire_max() -> f64 {
    20.0
}
fn default_excitation_tilt() -> f64 {
    8f64.to_radians()
}

const fn default_rho_tol() -> f64 {
    1.0
}
fn default_theta_tol() -> f64 {
    0.5f64.to_radians()
}
const fn default_split() -> f64 {
    2.0
}
const fn default_inlier() -> f64 {
    1.0
}
const fn default_gate_rho() -> f64 {
    40.0
}

/// A whole scenario.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Name used in reports.
    pub name: String,
    /// Simulated time limit, seconds.
    pub duration_s: f64,
    /// Seed of the noise.
    #[serde(default)]
    pub seed: u64,
    /// The camera.
    pub camera: CameraConfig,
    /// The light sheets.
    pub sheets: Vec<SheetSpec>,
    /// The object.
    pub object: ObjectConfig,
    /// The goal.
    pub goal: ScenarioGoal,
    /// The start.
    pub start: ScenarioStart,
    /// Peak noise.
    #[serde(default)]
    pub noise: NoiseConfig,
    /// Robot behaviour.
    #[serde(default)]
    pub robot: RobotConfig,
    /// What the daemon is configured with.
    pub control: ScenarioControl,
    /// `[rig]`: the mount, nominal and true.
    #[serde(default, skip_serializing_if = "RigConfig::is_default")]
    pub rig: RigConfig,
}

impl RigConfig {
    /// Whether the table says nothing.
    #[must_use]
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }
}

/// `[rig]`: how the camera rides on the robot, as the user's config says
/// (`hand_eye`), and how the emulated rig really is (`[rig.truth]`).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigConfig {
    /// The nominal camera in the flange frame (the identity when absent:
    /// the robot reports the camera itself).
    #[serde(default, skip_serializing_if = "HandEyeSpec::is_identity")]
    pub hand_eye: HandEyeSpec,
    /// The true rig's offsets from the nominal one (none: the nominal rig
    /// is exact).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub truth: Option<RigTruth>,
}

/// `[rig.truth]`: what the emulated rig really is, as offsets from the
/// nominal values the daemon is told. The true intrinsics are
/// `camera.intrinsics` (the nominal ones `camera.nominal_intrinsics`).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigTruth {
    /// Per sheet, the rotation (vector, radians, camera frame) that takes
    /// the nominal sheet's normal to the true one, about the camera centre.
    #[serde(default)]
    pub sheet_rotation_rad: Vec<[f64; 3]>,
    /// Per sheet, the true `z0_m` as a fraction off the nominal
    /// (`z0_true = z0 (1 + f)`).
    #[serde(default)]
    pub sheet_z0_fraction: Vec<f64>,
    /// The true hand–eye rotation, as a rotation vector (radians) applied
    /// after the nominal: `R_true = R_nominal · exp(δ)`.
    #[serde(default)]
    pub hand_eye_rotation_rad: [f64; 3],
    /// The true camera centre in the flange frame less the nominal, metres.
    #[serde(default)]
    pub hand_eye_translation_m: [f64; 3],
}

/// The built scene of a scenario.
#[derive(Debug, Clone)]
pub struct World {
    /// Faces; index 0 is the grasping face.
    pub faces: Vec<Face>,
    /// Light sheets (camera frame).
    pub sheets: Vec<Sheet>,
    /// Grasping face normal in the world (away from the goal camera).
    pub face_normal: Vector3<f64>,
    /// Grasping face offset: n*ᵀX = r*.
    pub face_offset: f64,
    /// Start orientation R_WC0 and centre.
    pub start: (UnitQuaternion<f64>, Vector3<f64>),
    /// The true camera.
    pub intrinsics: Camera,
    /// The true camera in the flange frame: rotation R_X (camera axes into
    /// the flange's) and the camera centre in the flange frame.
    pub hand_eye: (UnitQuaternion<f64>, Vector3<f64>),
}

/// Why [`Scenario::load`] has no scenario.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// A bundled scenario does not parse (a build defect).
    #[error("bundled scenario {name}: {source}")]
    Bundled {
        /// Its name.
        name: String,
        /// What is wrong, with its key.
        source: ConfigError,
    },
    /// The file cannot be read.
    #[error("scenario `{path}`: {source}")]
    Read {
        /// The file as given.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not a valid scenario.
    #[error("scenario {path}: {source}")]
    Invalid {
        /// The file as given.
        path: String,
        /// What is wrong, with its key.
        source: ConfigError,
    },
}

impl Scenario {
    /// Parses and validates TOML text.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let s: Self = reach_config::parse_toml(text)?;
        s.validate()?;
        Ok(s)
    }

    /// A bundled scenario by name (`paper`, `workcell`).
    #[must_use]
    pub fn bundled(name: &str) -> Option<&'static str> {
        match name {
            "paper" => Some(include_str!("../../config/scenarios/paper.toml")),
            "workcell" => Some(include_str!("../../config/scenarios/workcell.toml")),
            "moving" => Some(include_str!("../../config/scenarios/moving.toml")),
            _ => None,
        }
    }

    /// Checks every key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        in_range_open_low("duration_s", self.duration_s, 0.0, 3600.0)?;
        let c = &self.camera;
        count_in_range("camera.image_size[0]", c.image_size[0] as usize, 2, 8192)?;
        count_in_range("camera.image_size[1]", c.image_size[1] as usize, 2, 8192)?;
        for (key, k) in [
            ("camera.intrinsics", c.intrinsics),
            ("camera.nominal_intrinsics", c.nominal_intrinsics),
        ] {
            in_range_open_low(&format!("{key}[0]"), k[0], 0.0, 1e6)?;
            in_range_open_low(&format!("{key}[1]"), k[1], 0.0, 1e6)?;
            in_range(&format!("{key}[2]"), k[2], -1e6, 1e6)?;
            in_range(&format!("{key}[3]"), k[3], -1e6, 1e6)?;
        }
        count_in_range(
            "sheets (count)",
            self.sheets.len(),
            1,
            ipc_types::MAX_SHEETS,
        )?;
        for (i, s) in self.sheets.iter().enumerate() {
            build_sheet(s, &format!("sheets[{i}]"))?;
        }
        self.rig.hand_eye.validate("rig.hand_eye")?;
        if let Some(t) = &self.rig.truth {
            let n = self.sheets.len();
            for (key, len) in [
                ("rig.truth.sheet_rotation_rad", t.sheet_rotation_rad.len()),
                ("rig.truth.sheet_z0_fraction", t.sheet_z0_fraction.len()),
            ] {
                if len != 0 && len != n {
                    return Err(ConfigError::new(
                        key,
                        format!("one entry per sheet ({n}), or none"),
                    ));
                }
            }
            for (i, r) in t.sheet_rotation_rad.iter().enumerate() {
                for (c, v) in r.iter().enumerate() {
                    in_range(
                        &format!("rig.truth.sheet_rotation_rad[{i}][{c}]"),
                        *v,
                        -0.5,
                        0.5,
                    )?;
                }
            }
            for (i, f) in t.sheet_z0_fraction.iter().enumerate() {
                in_range(&format!("rig.truth.sheet_z0_fraction[{i}]"), *f, -0.5, 0.5)?;
            }
            for c in 0..3 {
                in_range(
                    &format!("rig.truth.hand_eye_rotation_rad[{c}]"),
                    t.hand_eye_rotation_rad[c],
                    -0.5,
                    0.5,
                )?;
                in_range(
                    &format!("rig.truth.hand_eye_translation_m[{c}]"),
                    t.hand_eye_translation_m[c],
                    -0.2,
                    0.2,
                )?;
            }
            let offsets = !t.sheet_rotation_rad.is_empty() || !t.sheet_z0_fraction.is_empty();
            if offsets && self.sheets.iter().any(|s| s.normal.is_none()) {
                return Err(ConfigError::new(
                    "rig.truth",
                    "sheet offsets need every sheet in the plane form (normal, z0_m)",
                ));
            }
            for (i, s) in self.true_sheets().iter().enumerate() {
                build_sheet(s, &format!("rig.truth (sheet {i})"))?;
            }
        }
        if !matches!(self.object.kind.as_str(), "box" | "plane") {
            return Err(ConfigError::new(
                "object.kind",
                format!("`{}` is not one of: box, plane", self.object.kind),
            ));
        }
        in_range_open_low("object.face_size_m", self.object.face_size_m, 0.0, 100.0)?;
        in_range_open_low("object.depth_m", self.object.depth_m, 0.0, 100.0)?;
        if let Some(m) = &self.object.motion {
            m.validate()?;
        }
        in_range_open_low("goal.distance_m", self.goal.distance_m, 0.0, 100.0)?;
        let n = Vector3::from(self.goal.normal_in_goal);
        if !(n.iter().all(|x| x.is_finite()) && n.norm() > 1e-9 && n.z > 0.0) {
            return Err(ConfigError::new(
                "goal.normal_in_goal",
                "must be finite, non-zero, with z > 0 (facing away from the camera)",
            ));
        }
        in_range_open_low("start.tau", self.start.tau, 0.0, 1000.0)?;
        let axis = Vector3::from(self.start.axis);
        if !(axis.iter().all(|x| x.is_finite()) && axis.norm() > 1e-9) {
            return Err(ConfigError::new(
                "start.axis",
                "must be a finite non-zero vector",
            ));
        }
        in_range(
            "start.angle_rad",
            self.start.angle_rad,
            -core::f64::consts::PI,
            core::f64::consts::PI,
        )?;
        in_range("noise.peak_sigma_px", self.noise.peak_sigma_px, 0.0, 100.0)?;
        in_range(
            "noise.outlier_fraction",
            self.noise.outlier_fraction,
            0.0,
            0.5,
        )?;
        in_range(
            "noise.dropout_fraction",
            self.noise.dropout_fraction,
            0.0,
            0.9,
        )?;
        let r = &self.robot;
        positive_or_inf("robot.v_max_m_s", r.v_max_m_s)?;
        positive_or_inf("robot.w_max_rad_s", r.w_max_rad_s)?;
        positive_or_inf("robot.a_max_m_s2", r.a_max_m_s2)?;
        positive_or_inf("robot.alpha_max_rad_s2", r.alpha_max_rad_s2)?;
        count_in_range("robot.delay_ticks", r.delay_ticks, 0, 1000)?;
        in_range_open_low("robot.command_timeout_s", r.command_timeout_s, 0.0, 60.0)?;
        in_range("robot.position_noise_m", r.position_noise_m, 0.0, 1.0)?;
        in_range("robot.rotation_noise_rad", r.rotation_noise_rad, 0.0, 1.0)?;
        let ctl = &self.control;
        in_range("control.rate_hz", ctl.rate_hz, 1.0, 20_000.0)?;
        in_range_open_low(
            "control.gains.translation_per_s",
            ctl.gains.translation_per_s,
            0.0,
            1000.0,
        )?;
        in_range_open_low(
            "control.gains.rotation_per_s",
            ctl.gains.rotation_per_s,
            0.0,
            1000.0,
        )?;
        positive_or_inf("control.v_max_m_s", ctl.v_max_m_s)?;
        positive_or_inf("control.w_max_rad_s", ctl.w_max_rad_s)?;
        in_range_open_low("control.tolerance_rho_px", ctl.tolerance_rho_px, 0.0, 1e4)?;
        in_range_open_low(
            "control.tolerance_theta_rad",
            ctl.tolerance_theta_rad,
            0.0,
            1.0,
        )?;
        in_range_open_low(
            "control.split_threshold_px",
            ctl.split_threshold_px,
            0.0,
            1e3,
        )?;
        in_range_open_low(
            "control.inlier_threshold_px",
            ctl.inlier_threshold_px,
            0.0,
            1e3,
        )?;
        in_range_open_low("control.gate_rho_px", ctl.gate_rho_px, 0.0, 1e6)?;
        in_range_open_low(
            "control.intrinsics_tolerance_fraction",
            ctl.intrinsics_tolerance_fraction,
            0.0,
            1.0,
        )?;
        in_range_open_low("control.acquire_max_s", ctl.acquire_max_s, 0.0, 3600.0)?;
        in_range_open_low(
            "control.excitation_max_shift_fraction",
            ctl.excitation_max_shift_fraction,
            0.0,
            2.0,
        )?;
        in_range(
            "control.excitation_max_tilt_rad",
            ctl.excitation_max_tilt_rad,
            0.0,
            0.6,
        )?;
        in_range_open_low(
            "control.normal_forget_time_s",
            ctl.normal_forget_time_s,
            0.0,
            1e6,
        )?;
        Ok(())
    }

    /// Builds the scene.
    pub fn world(&self) -> Result<World, ConfigError> {
        let n = Vector3::from(self.goal.normal_in_goal).normalize();
        let r = self.goal.distance_m;
        let faces = if self.object.kind == "plane" {
            vec![Face {
                normal: -n,
                offset: -r,
                vertices: Vec::new(),
            }]
        } else {
            box_faces(&(n * r), &n, self.object.face_size_m, self.object.depth_m)
        };
        let sheets = self
            .true_sheets()
            .iter()
            .enumerate()
            .map(|(i, s)| build_sheet(s, &format!("sheets[{i}]")))
            .collect::<Result<Vec<_>, _>>()?;
        let hand_eye = self.true_hand_eye();
        let axis = Unit::new_normalize(Vector3::from(self.start.axis));
        let orientation = UnitQuaternion::from_axis_angle(&axis, self.start.angle_rad);
        let centre = -n * ((self.start.tau - 1.0) * r);
        Ok(World {
            faces,
            sheets,
            face_normal: n,
            face_offset: r,
            start: (orientation, centre),
            intrinsics: Camera::from_array(self.camera.intrinsics),
            hand_eye: (
                quat(hand_eye.rotation_wxyz),
                Vector3::from(hand_eye.translation_m),
            ),
        })
    }

    /// The sheets the emulated head really has: the nominal `sheets` with
    /// `[rig.truth]`'s offsets (the nominal ones without it).
    #[must_use]
    pub fn true_sheets(&self) -> Vec<SheetSpec> {
        let Some(t) = &self.rig.truth else {
            return self.sheets.clone();
        };
        self.sheets
            .iter()
            .enumerate()
            .map(|(i, s)| match (s.normal, s.z0_m) {
                (Some(n), Some(z0)) => {
                    let r = t.sheet_rotation_rad.get(i).copied().unwrap_or_default();
                    let f = t.sheet_z0_fraction.get(i).copied().unwrap_or_default();
                    let n = UnitQuaternion::from_scaled_axis(Vector3::from(r)) * Vector3::from(n);
                    SheetSpec::plane(n.into(), z0 * (1.0 + f))
                }
                _ => *s,
            })
            .collect()
    }

    /// The camera's true mount on the flange: the nominal `rig.hand_eye`
    /// with `[rig.truth]`'s offsets.
    #[must_use]
    pub fn true_hand_eye(&self) -> HandEyeSpec {
        let nominal = self.rig.hand_eye;
        let Some(t) = &self.rig.truth else {
            return nominal;
        };
        let r = quat(nominal.rotation_wxyz)
            * UnitQuaternion::from_scaled_axis(Vector3::from(t.hand_eye_rotation_rad));
        let q = r.quaternion();
        HandEyeSpec {
            rotation_wxyz: [q.w, q.i, q.j, q.k],
            translation_m: (Vector3::from(nominal.translation_m)
                + Vector3::from(t.hand_eye_translation_m))
            .into(),
        }
    }

    /// Draws a rig's `[rig.truth]` as issue 27's random rigs have them:
    /// each sheet turned up to 5° and its `z0_m` up to 10 % off, the
    /// hand–eye up to 3° and 10 mm off, the nominal intrinsics up to 10 %
    /// off the true ones (each component uniform in its range; the
    /// rotations about a uniform axis).
    pub fn draw_rig_truth(&mut self, rng: &mut Rng) {
        let rotation = |rng: &mut Rng, max: f64| -> [f64; 3] {
            let axis = loop {
                let v = Vector3::new(
                    rng.range(-1.0, 1.0),
                    rng.range(-1.0, 1.0),
                    rng.range(-1.0, 1.0),
                );
                let n = v.norm();
                if n > 1e-3 && n <= 1.0 {
                    break v / n;
                }
            };
            (axis * rng.range(0.0, max)).into()
        };
        let sheets = self.sheets.len();
        let sheet_rotation_rad = (0..sheets)
            .map(|_| rotation(rng, 5f64.to_radians()))
            .collect();
        let sheet_z0_fraction = (0..sheets).map(|_| rng.range(-0.1, 0.1)).collect();
        let hand_eye_rotation_rad = rotation(rng, 3f64.to_radians());
        let hand_eye_translation_m = [
            rng.range(-0.01, 0.01),
            rng.range(-0.01, 0.01),
            rng.range(-0.01, 0.01),
        ];
        self.rig.truth = Some(RigTruth {
            sheet_rotation_rad,
            sheet_z0_fraction,
            hand_eye_rotation_rad,
            hand_eye_translation_m,
        });
        let k = self.camera.intrinsics;
        for (n, t) in self.camera.nominal_intrinsics.iter_mut().zip(k) {
            *n = t * (1.0 + rng.range(-0.1, 0.1));
        }
    }

    /// True pixel (θ, ρ) per sheet at a camera pose: the image of the 3D
    /// line where the sheet meets the grasping face's plane (NaN where the
    /// sheet is parallel to it).
    #[must_use]
    pub fn model_features(
        &self,
        world: &World,
        orientation: &UnitQuaternion<f64>,
        centre: &Vector3<f64>,
    ) -> Vec<[f64; 2]> {
        let n_c = orientation.inverse() * world.face_normal;
        let r = world.face_offset - world.face_normal.dot(centre);
        world
            .sheets
            .iter()
            .map(|s| {
                s.meet(&n_c, r)
                    .and_then(|(p, d)| world.intrinsics.image_of_line(&p, &d))
                    .map_or([f64::NAN, f64::NAN], |l| [l.theta, l.rho])
            })
            .collect()
    }

    /// The goal features (θ*, ρ*) per sheet, taught as a user teaches them:
    /// the camera shown the goal pose, the stripe it renders on the grasping
    /// face (noise-free) fitted with a line. NaN for a sheet whose stripe is
    /// not on the face there (fewer than two points).
    #[must_use]
    pub fn goal_features(&self, world: &World) -> Vec<[f64; 2]> {
        let mut renderer = Renderer::default();
        let mut peaks = Vec::new();
        let mut rng = Rng::new(0);
        let size = (self.camera.image_size[0], self.camera.image_size[1]);
        world
            .sheets
            .iter()
            .map(|sheet| {
                renderer.render(
                    &world.faces,
                    (&UnitQuaternion::identity(), &Vector3::zeros()),
                    &world.intrinsics,
                    size,
                    sheet,
                    &NoiseConfig::default(),
                    &mut rng,
                    &mut peaks,
                );
                let on_face: Vec<(f64, f64)> = peaks
                    .iter()
                    .filter(|p| p.face == 0)
                    .map(|p| (p.u, p.v))
                    .collect();
                fit_line(&on_face).map_or([f64::NAN, f64::NAN], |l| [l.theta, l.rho])
            })
            .collect()
    }

    /// A scenario by name (`paper`, `workcell`, `moving`, `random`: a
    /// seeded workcell-like case, `random-moving`: a seeded case whose
    /// object moves) or TOML file, with an optional seed override.
    pub fn load(spec: &str, seed: Option<u64>) -> Result<Self, ScenarioError> {
        let mut scenario = if spec == "random" {
            Self::random_rig(seed.unwrap_or(0))
        } else if spec == "random-moving" {
            Self::random_moving(seed.unwrap_or(0))
        } else if let Some(text) = Self::bundled(spec) {
            Self::from_toml(text).map_err(|source| ScenarioError::Bundled {
                name: spec.to_owned(),
                source,
            })?
        } else {
            let text = std::fs::read_to_string(spec).map_err(|source| ScenarioError::Read {
                path: spec.to_owned(),
                source,
            })?;
            Self::from_toml(&text).map_err(|source| ScenarioError::Invalid {
                path: spec.to_owned(),
                source,
            })?
        };
        if let Some(seed) = seed {
            scenario.seed = seed;
        }
        Ok(scenario)
    }

    /// This scenario from a random start: a rotation of up to 0.4 rad about
    /// a random axis and τ in [1, 3], on its first sheet only when
    /// `one_sheet`; for checks over many views of one face.
    #[must_use]
    pub fn with_random_start(&self, rng: &mut Rng, one_sheet: bool) -> Self {
        let mut s = self.clone();
        if one_sheet {
            s.sheets.truncate(1);
        }
        s.start.angle_rad = rng.range(0.0, 0.4);
        s.start.axis = [
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
        ];
        s.start.tau = rng.range(1.0, 3.0);
        s
    }

    /// `--scenario random`: [`Self::random_workcell`] on a rig whose
    /// truth is drawn by [`Self::draw_rig_truth`] (its own stream of the
    /// seed, so the case's scene is the same with or without it), drawn
    /// again while the true rig's stripes miss the face at the start.
    #[must_use]
    pub fn random_rig(seed: u64) -> Self {
        let base = Self::random_workcell(seed);
        let mut rng = Rng::new(seed ^ 0x0019_0027_0000_0000);
        // A true rig whose stripes miss the face at the start is drawn
        // again (the case's scene is kept): a user starts with the stripe
        // on the surface.
        let mut s = base.clone();
        for _ in 0..50 {
            s = base.clone();
            s.draw_rig_truth(&mut rng);
            if crate::Simulator::new(s.clone()).is_ok() {
                break;
            }
        }
        s
    }

    /// `--scenario random-moving` (issue 26): a workcell-like case whose
    /// object moves from `start_s` in [0, 1] s: a speed in [0.02, 0.2] m/s
    /// in a direction drawn uniformly on the sphere, and a yaw (about the
    /// world's vertical, through the grasping face's centre) of up to
    /// 0.2 rad/s either way, on a constant, ramp or sinusoid profile. The
    /// face is 0.12 m across, so that at the goal the stripe's ends lie on
    /// its edges; the daemon feeds the motion forward and centres the face
    /// (`control.feedforward`, `control.centre_on_face`), with a short
    /// normal memory for a face that turns, and |v| up to 0.35 m/s (the
    /// robot's 0.5). A case whose stripes are not well on the face (40
    /// points a sheet) at the start, or not on it at the goal, is drawn
    /// again.
    #[must_use]
    pub fn random_moving(seed: u64) -> Self {
        let mut rng = Rng::new(seed ^ 0x0026_0000_0000_0000);
        let mut last = None;
        for attempt in 0..50u64 {
            let mut s = Self::random_workcell(seed.wrapping_add(attempt << 32));
            s.name = format!("moving-seed{seed}");
            s.seed = seed;
            s.duration_s = 15.0;
            s.object.face_size_m = 0.12;
            s.object.depth_m = 0.1;
            s.start.tau = rng.range(1.3, 2.0);
            s.start.angle_rad = rng.range(1f64.to_radians(), 6f64.to_radians());
            let direction = loop {
                let v = Vector3::new(
                    rng.range(-1.0, 1.0),
                    rng.range(-1.0, 1.0),
                    rng.range(-1.0, 1.0),
                );
                let norm = v.norm();
                if norm > 0.1 && norm <= 1.0 {
                    break v / norm;
                }
            };
            let speed = rng.range(0.02, 0.2);
            let yaw = rng.range(-0.2, 0.2);
            let n = Vector3::from(s.goal.normal_in_goal).normalize();
            let profile = ["constant", "ramp", "sinusoid"][(rng.range(0.0, 3.0) as usize).min(2)];
            s.object.motion = Some(MotionConfig {
                velocity_m_s: (direction * speed).into(),
                angular_velocity_rad_s: [0.0, yaw, 0.0],
                pivot_m: (n * s.goal.distance_m).into(),
                profile: profile.into(),
                start_s: rng.range(0.0, 1.0),
                ramp_s: 2.0,
                period_s: 8.0,
            });
            s.control.feedforward = true;
            s.control.centre_on_face = true;
            s.control.normal_forget_time_s = 0.02;
            s.control.v_max_m_s = 0.35;
            // The stripes well on the face at the start (not at an edge it
            // would leave at once) and at the goal (where they are taught).
            let visible = crate::Simulator::new(s.clone()).is_ok_and(|mut sim| {
                (0..sim.world().sheets.len()).all(|k| {
                    sim.render_sheet_noise_free(k)
                        .iter()
                        .filter(|p| p.face == 0)
                        .count()
                        >= 40
                }) && s.world().is_ok_and(|w| {
                    s.goal_features(&w)
                        .iter()
                        .all(|f| f.iter().all(|v| v.is_finite()))
                })
            });
            last = Some(s);
            if visible {
                break;
            }
        }
        last.expect("at least one attempt")
    }

    /// A seeded workcell-like case: random face tilt, start distance and
    /// rotation, the workcell noise. The start stripe visibility is checked
    /// by the simulator when it starts.
    #[must_use]
    pub fn random_workcell(seed: u64) -> Self {
        let base = Self::from_toml(Self::bundled("workcell").expect("bundled"))
            .expect("bundled workcell is valid");
        let mut rng = Rng::new(seed ^ 0x5eed_0000_0000_0000);
        let tilt = rng.range(0.0, 25f64.to_radians());
        let azimuth = rng.range(0.0, 2.0 * core::f64::consts::PI);
        let normal = [
            tilt.sin() * azimuth.cos(),
            tilt.sin() * azimuth.sin(),
            tilt.cos(),
        ];
        let axis = [
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
            rng.range(0.2, 1.0),
        ];
        Self {
            name: format!("workcell-seed{seed}"),
            seed,
            goal: ScenarioGoal {
                distance_m: rng.range(0.2, 0.3),
                normal_in_goal: normal,
            },
            start: ScenarioStart {
                tau: rng.range(1.5, 3.0),
                axis,
                angle_rad: rng.range(5f64.to_radians(), 25f64.to_radians()),
            },
            ..base
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bundled_scenarios_load() {
        for name in ["paper", "workcell"] {
            let s = Scenario::from_toml(Scenario::bundled(name).unwrap()).unwrap();
            let w = s.world().unwrap();
            assert_eq!(w.faces.len(), if name == "paper" { 1 } else { 6 });
        }
    }

    #[test]
    fn paper_start_features_come_out_as_method_md_says() {
        let s = Scenario::from_toml(Scenario::bundled("paper").unwrap()).unwrap();
        let w = s.world().unwrap();
        let goal = s.goal_features(&w);
        assert!(
            (goal[0][0].to_degrees() - 20.0).abs() < 0.5,
            "θ* {}",
            goal[0][0].to_degrees()
        );
        assert!((goal[0][1] - 12.0).abs() < 0.2, "ρ* {}", goal[0][1]);
        let start = s.model_features(&w, &w.start.0, &w.start.1);
        assert!(
            (start[0][0].to_degrees() - 19.9).abs() < 1.0,
            "θ0 {}",
            start[0][0].to_degrees()
        );
        assert!((start[0][1] - 14.2).abs() < 0.5, "ρ0 {}", start[0][1]);
    }

    #[test]
    fn a_bad_key_is_named_with_its_range() {
        let text = Scenario::bundled("workcell")
            .unwrap()
            .replace("tau = 3.0", "tau = -3.0");
        let err = Scenario::from_toml(&text).unwrap_err();
        assert_eq!(err.key, "start.tau");
        assert!(err.reason.contains("(0, 1000]"), "{err}");
        let text = Scenario::bundled("workcell")
            .unwrap()
            .replace("kind = \"box\"", "kind = \"sphere\"");
        assert_eq!(Scenario::from_toml(&text).unwrap_err().key, "object.kind");
        let text = format!("{}\nbogus = 1\n", Scenario::bundled("workcell").unwrap());
        let err = Scenario::from_toml(&text).unwrap_err();
        assert!(err.key.contains("bogus"), "{err}");
    }
}
