//! Scenario → daemon config (architecture.md, "The launcher"): the servo
//! config reachd would be given on a cell whose goal was taught at the
//! scenario's goal pose (the goal features the emulator's camera shows
//! there), with the scenario's sheets, gains, limits and tolerances.

use reach_config::ConfigError;
use reach_core::control::ControllerKind;
use reach_core::servo::{Gains, GoalConfig, IntrinsicsMode, ServoConfig};
use reach_rt::config::DaemonConfig;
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
    // The head is described once, with the same keys on both sides.
    cfg.sheets.clone_from(&scenario.sheets);
    cfg.goal = GoalConfig {
        distance_m: scenario.goal.distance_m,
        tau: 1.0,
        features: goal,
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
    cfg.max_range_m = 10.0 * scenario.goal.distance_m * scenario.start.tau.max(1.0);
    // A scenario is one reach from its start pose: armed from the first
    // sample. (`reach demo` starts the daemon disarmed instead and arms it
    // through `{ns}/control`, as an operator would.)
    cfg.start_armed = true;
    cfg.validate("servo")?;
    Ok(cfg)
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
    namespace.clone_into(&mut cfg.namespace);
    Ok(cfg)
}
