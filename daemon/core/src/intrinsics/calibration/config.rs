//! The self-calibration's tuning (`servo.ekf`) and its validation.

use super::CAPACITY;
use crate::intrinsics::excitation::ExcitationConfig;
use reach_config::{ConfigError, count_in_range, in_range, in_range_open_low};

/// Tuning of the self-calibration (`servo.ekf`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EkfConfig {
    /// Prior std of each intrinsic around the nominal value, as a fraction
    /// of the focal length: weak, it only keeps a direction the data do not
    /// fix yet from running away.
    pub prior_fraction: f64,
    /// The hypotheses' focal lengths: nominal × (1 + g)^{−1, 0, 1}.
    pub grid_focal_fraction: f64,
    /// The hypotheses' principal-point shifts: ± g × focal length in u0 and v0.
    pub grid_centre_fraction: f64,
    /// Iterations of each hypothesis solving for the face alone first.
    pub face_iterations: usize,
    /// No solve before this many stored lines.
    pub min_measurements: u64,
    /// Huber threshold on a line's normalised residual (near convergence only).
    pub huber_k: f64,
    /// A solution whose weighted residuals exceed this χ² per degree of
    /// freedom is inconsistent with the noise and refused.
    pub max_chi2_per_dof: f64,
    /// Acquisition ends once every intrinsic's Cramér–Rao bound is below
    /// this fraction of its value ...
    pub converged_fraction: f64,
    /// ... and is declared not identifiable after this long without, seconds.
    pub max_acquire_s: f64,
    /// The designed excitation.
    pub excitation: ExcitationConfig,
}

impl EkfConfig {
    /// Checks every key under `key` (e.g. `servo.ekf`).
    pub fn validate(&self, key: &str) -> Result<(), ConfigError> {
        let e = self;
        in_range_open_low(
            &format!("{key}.prior_fraction"),
            e.prior_fraction,
            0.0,
            10.0,
        )?;
        in_range(
            &format!("{key}.grid_focal_fraction"),
            e.grid_focal_fraction,
            0.0,
            1.0,
        )?;
        in_range(
            &format!("{key}.grid_centre_fraction"),
            e.grid_centre_fraction,
            0.0,
            1.0,
        )?;
        count_in_range(&format!("{key}.face_iterations"), e.face_iterations, 0, 20)?;
        count_in_range(
            &format!("{key}.min_measurements"),
            e.min_measurements as usize,
            8,
            CAPACITY,
        )?;
        in_range_open_low(&format!("{key}.huber_k"), e.huber_k, 0.0, 100.0)?;
        in_range_open_low(
            &format!("{key}.max_chi2_per_dof"),
            e.max_chi2_per_dof,
            0.0,
            1e6,
        )?;
        in_range_open_low(
            &format!("{key}.converged_fraction"),
            e.converged_fraction,
            0.0,
            1.0,
        )?;
        in_range_open_low(
            &format!("{key}.max_acquire_s"),
            e.max_acquire_s,
            0.0,
            3600.0,
        )?;
        e.excitation.validate(&format!("{key}.excitation"))
    }
}

impl Default for EkfConfig {
    fn default() -> Self {
        Self {
            prior_fraction: 0.5,
            grid_focal_fraction: 0.3,
            grid_centre_fraction: 0.15,
            face_iterations: 3,
            min_measurements: 32,
            huber_k: 3.0,
            max_chi2_per_dof: 4.0,
            converged_fraction: 1e-3,
            max_acquire_s: 20.0,
            excitation: ExcitationConfig::default(),
        }
    }
}
