//! Scenario → daemon config (architecture.md, "The launcher"): the servo
//! config reachd would be given on a cell whose goal was taught at the
//! scenario's goal pose (the goal features the emulator's camera shows
//! there), with the scenario's sheets, gains, limits and tolerances.

use ipc_types::{Goal, MAX_FEATURES};
use nalgebra::Vector3;
use reach_calib::model::Rig;
use reach_config::ConfigError;
use reach_core::control::ControllerKind;
use reach_core::geometry::ImageLine;
use reach_core::servo::{Gains, GoalConfig, IntrinsicsMode, ServoConfig};
use reach_rt::config::{Calibration, DaemonConfig};
use reach_sim::scenario::Scenario;

/// The servo config for `scenario`, `controller` and intrinsics `mode`:
/// `known` tells the daemon the true intrinsics, `paper` and `ekf` start it
/// from the scenario's nominal (initial-guess) intrinsics.
pub fn servo_config(
    scenario: &Scenario,
    controller: ControllerKind,
    mode: IntrinsicsMode,
) -> Result<ServoConfig, ConfigError> {
    let world = scenario.world()?;
    let goal = scenario.goal_features(&world);
    let mut cfg = ServoConfig::workcell(goal.clone());
    cfg.controller = controller;
    cfg.intrinsics_mode = mode;
    cfg.intrinsics = if mode == IntrinsicsMode::Known {
        scenario.camera.intrinsics
    } else {
        scenario.camera.nominal_intrinsics
    };
    // The head is described once, with the same keys on both sides: here
    // the emulated rig's true sheets (the reference run; see [`Geometry`]).
    cfg.sheets = scenario.true_sheets();
    cfg.goal = GoalConfig {
        distance_m: scenario.goal.distance_m,
        tau: 1.0,
        features: goal,
        centre_on_face: scenario.control.centre_on_face,
        centring: reach_core::servo::Centring::default(),
    };
    let control = &scenario.control;
    cfg.gains = Gains {
        translation_per_s: control.gains.translation_per_s,
        rotation_per_s: control.gains.rotation_per_s,
    };
    cfg.v_max_m_s = control.v_max_m_s;
    cfg.w_max_rad_s = control.w_max_rad_s;
    cfg.tolerance.rho_px = control.tolerance_rho_px;
    cfg.tolerance.theta_rad = control.tolerance_theta_rad;
    cfg.profile.split_threshold_px = control.split_threshold_px;
    cfg.profile.inlier_threshold_px = control.inlier_threshold_px;
    cfg.profile.outlier_threshold_px = 1.5 * control.split_threshold_px;
    cfg.profile.gate_rho_px = control.gate_rho_px;
    cfg.ekf.converged_fraction = control.intrinsics_tolerance_fraction;
    cfg.ekf.max_acquire_s = control.acquire_max_s;
    cfg.ekf.excitation.max_tilt_rad = control.excitation_max_tilt_rad;
    cfg.ekf.excitation.max_shift_fraction = control.excitation_max_shift_fraction;
    cfg.motion.feedforward = control.feedforward;
    cfg.motion.image_size_px = scenario.camera.image_size;
    cfg.normal.forget_time_s = control.normal_forget_time_s;
    cfg.max_range_m = 10.0 * scenario.goal.distance_m * scenario.start.tau.max(1.0);
    // A scenario is one reach from its start pose: armed from the first
    // sample. (`reach demo` starts the daemon disarmed instead and arms it
    // through `{ns}/control`, as an operator would.)
    cfg.start_armed = true;
    cfg.validate("servo")?;
    Ok(cfg)
}

/// Where the daemon's rig geometry (sheets, intrinsics, hand–eye) comes
/// from (`reach demo --calibration`).
#[derive(Debug, Clone, PartialEq)]
pub enum Geometry {
    /// What the user wrote down: the scenario's `sheets`, `rig.hand_eye`
    /// and `camera.nominal_intrinsics` (the intrinsics in every mode).
    Nominal,
    /// The emulated rig's own: the reference run.
    True,
    /// A `calibration.toml` (from `reach calibrate`).
    File(Box<Calibration>),
}

impl Geometry {
    /// `nominal`, `true` or a `calibration.toml` path.
    ///
    /// # Errors
    /// The file cannot be read or is not a calibration (the key named).
    pub fn parse(spec: &str) -> Result<Self, String> {
        match spec {
            "nominal" => Ok(Self::Nominal),
            "true" => Ok(Self::True),
            path => {
                let text = std::fs::read_to_string(path)
                    .map_err(|e| format!("calibration {path}: {e}"))?;
                Calibration::from_toml(&text)
                    .map(|c| Self::File(Box::new(c)))
                    .map_err(|e| format!("calibration {path}: {e}"))
            }
        }
    }

    /// The default for `scenario`: nominal when its rig has `[rig.truth]`
    /// offsets (a user's config is all they have), else the true rig (the
    /// nominal one is exact).
    #[must_use]
    pub fn default_for(scenario: &Scenario) -> Self {
        if scenario.rig.truth.is_some() {
            Self::Nominal
        } else {
            Self::True
        }
    }

    /// The name in reports: `nominal`, `true` or `file`.
    #[must_use]
    pub const fn name(&self) -> &'static str {
        match self {
            Self::Nominal => "nominal",
            Self::True => "true",
            Self::File(_) => "file",
        }
    }

    /// Lays this geometry over `config` (built by [`daemon_config`], the
    /// true rig) for `scenario`.
    ///
    /// # Errors
    /// The result does not validate (a calibration for another head).
    pub fn apply(&self, scenario: &Scenario, config: &mut DaemonConfig) -> Result<(), ConfigError> {
        match self {
            Self::True => {
                config.rig.hand_eye = scenario.true_hand_eye();
            }
            Self::Nominal => {
                config.servo.sheets.clone_from(&scenario.sheets);
                config.servo.intrinsics = scenario.camera.nominal_intrinsics;
                config.rig.hand_eye = scenario.rig.hand_eye;
            }
            Self::File(c) => config.apply_calibration(c)?,
        }
        // The goal is taught at the goal pose: its features are what the
        // camera shows there, its distance what the daemon's own geometry
        // makes of them (as `reach ctl teach` takes it).
        if !matches!(self, Self::True)
            && let Some(r) = taught_distance(&config.servo)
        {
            config.servo.goal.distance_m = r;
        }
        config.validate()
    }
}

/// The face distance a teach at the configured goal features gives under
/// the configured sheets and intrinsics (two sheets; `None` with one, or
/// when the lines do not cross in front of the camera). Each sheet `j`
/// shows its line `ℓ_j` (normalised) on the face `nᵀP = r` when
/// `r n_j − z0_j n = k_j ℓ_j` (method.md §3); equating the two sheets' `n`
/// is three linear equations in `(r, k_0, k_1)`, solved in least squares
/// (the smallest singular vector), scaled so that `|n| = 1`.
#[must_use]
pub fn taught_distance(cfg: &ServoConfig) -> Option<f64> {
    use nalgebra::{Matrix3, Vector3};
    use reach_core::camera::Intrinsics;
    use reach_core::geometry::ImageLine;
    use reach_core::sheet::LightSheet;
    if cfg.sheets.len() != 2 || cfg.goal.features.len() != 2 {
        return None;
    }
    let k = Intrinsics::from_array(cfg.intrinsics);
    let mut sheets = Vec::new();
    let mut lines = Vec::new();
    for (j, (spec, f)) in cfg.sheets.iter().zip(&cfg.goal.features).enumerate() {
        let sheet = LightSheet::from_spec(spec, &format!("servo.sheets[{j}]")).ok()?;
        let line = k.line_to_normalised(&ImageLine {
            theta: f[0],
            rho: f[1],
        })?;
        sheets.push(sheet);
        lines.push(line.homogeneous());
    }
    let (a, b) = (&sheets[0], &sheets[1]);
    let m = Matrix3::from_columns(&[
        a.normal / a.z0 - b.normal / b.z0,
        -lines[0] / a.z0,
        lines[1] / b.z0,
    ]);
    let svd = m.svd(false, true);
    let v_t = svd.v_t?;
    let smallest =
        (0..3).min_by(|&i, &j| svd.singular_values[i].total_cmp(&svd.singular_values[j]))?;
    let x: Vector3<f64> = v_t.row(smallest).transpose();
    let n0 = (a.normal * x[0] - lines[0] * x[1]) / a.z0;
    let n1 = (b.normal * x[0] - lines[1] * x[2]) / b.z0;
    let n = (n0 + n1) / 2.0;
    let r = x[0] / n.norm();
    // The face is in front: its normal points away from the camera (n_z > 0
    // with r > 0); the singular vector's sign is arbitrary.
    let r = if n.z * x[0] < 0.0 { -r } else { r };
    (r.is_finite() && r > 0.0).then_some(r.abs())
}

/// reachd's config for `reach calibrate` on the emulated cell of
/// `scenario`: the scenario's nominal rig (what a user wrote down), started
/// disarmed, woken by each sample. When the nominal rig cannot explain the
/// goal taught at the goal pose (its sheets say no face shows those
/// lines), the configured goal is the one it predicts there instead.
///
/// # Errors
/// The scenario does not give a valid config.
pub fn calibration_config(scenario: &Scenario, namespace: &str) -> Result<DaemonConfig, String> {
    let mut config = daemon_config(
        scenario,
        ControllerKind::Quaternion,
        IntrinsicsMode::Known,
        namespace,
    )
    .map_err(|e| e.to_string())?;
    Geometry::Nominal
        .apply(scenario, &mut config)
        .map_err(|e| e.to_string())?;
    if reach_core::servo::Servo::new(&config.servo).is_err() {
        let rig = nominal_rig(&config)?;
        let n = Vector3::from(scenario.goal.normal_in_goal).normalize();
        let goal = goal_for(&rig, &n, scenario.goal.distance_m)
            .ok_or("the nominal rig predicts no stripe at the goal pose")?;
        config.servo.goal.distance_m = goal.distance_m;
        for (j, f) in config.servo.goal.features.iter_mut().enumerate() {
            *f = [goal.features[2 * j], goal.features[2 * j + 1]];
        }
    }
    config.servo.start_armed = false;
    config.trigger = reach_rt::control_loop::Trigger::Sample;
    config.validate().map_err(|e| e.to_string())?;
    Ok(config)
}

/// The nominal rig as reachd's config gives it (`a = n_s / z0`), for
/// reach-calib.
///
/// # Errors
/// A sheet entry that is not valid (its key named).
pub fn nominal_rig(config: &DaemonConfig) -> Result<Rig, String> {
    let mut sheets = Vec::new();
    for (i, s) in config.servo.sheets.iter().enumerate() {
        let sheet = reach_core::sheet::LightSheet::from_spec(s, &format!("servo.sheets[{i}]"))
            .map_err(|e| e.to_string())?;
        sheets.push(sheet.normal / sheet.z0);
    }
    let h = &config.rig.hand_eye;
    Ok(Rig {
        sheets,
        hand_eye_rotation: reach_core::rig::HandEye::from_spec(h).rotation,
        hand_eye_translation_m: Vector3::from(h.translation_m),
        intrinsics: config.servo.intrinsics,
    })
}

/// The goal the nominal rig predicts on the surface `(n, r)` (camera
/// frame): each sheet's line `K⁻ᵀ (a r − n)` as (θ, ρ) in pixels.
#[must_use]
pub fn goal_for(rig: &Rig, n: &Vector3<f64>, r: f64) -> Option<Goal> {
    let mut goal = Goal {
        distance_m: r,
        tau: 1.0,
        sheet_count: u32::try_from(rig.sheets.len()).ok()?,
        ..Goal::default()
    };
    if 2 * rig.sheets.len() > MAX_FEATURES {
        return None;
    }
    let k = reach_core::camera::Intrinsics::from_array(rig.intrinsics);
    for (j, a) in rig.sheets.iter().enumerate() {
        let l = k.line_to_pixel_homogeneous(&(a * r - n));
        let (line, _) = ImageLine::from_homogeneous(&l)?;
        goal.features[2 * j] = line.theta;
        goal.features[2 * j + 1] = line.rho;
    }
    Some(goal)
}

/// A whole reachd config for the scenario: the defaults of `reachd.toml`
/// with [`servo_config`], the scenario's control rate and `namespace`.
pub fn daemon_config(
    scenario: &Scenario,
    controller: ControllerKind,
    mode: IntrinsicsMode,
    namespace: &str,
) -> Result<DaemonConfig, ConfigError> {
    let mut cfg = DaemonConfig::defaults();
    cfg.servo = servo_config(scenario, controller, mode)?;
    cfg.rate_hz = scenario.control.rate_hz;
    cfg.rig.hand_eye = scenario.true_hand_eye();
    namespace.clone_into(&mut cfg.namespace);
    Ok(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// On the emulated rig's own geometry the taught distance is the
    /// scenario's goal distance: the features were rendered there.
    #[test]
    fn the_true_geometry_teaches_the_goal_distance() {
        for seed in 0..5 {
            let s = Scenario::random_workcell(seed);
            let cfg = servo_config(&s, ControllerKind::Quaternion, IntrinsicsMode::Known).unwrap();
            let r = taught_distance(&cfg).expect("two sheets");
            assert!(
                (r - s.goal.distance_m).abs() < 1e-3 * s.goal.distance_m,
                "{r} vs {}",
                s.goal.distance_m
            );
        }
    }
}
