//! The mode (method.md §3, §5, §8): Acquiring while the face normal is not
//! observable (a roll about the optical axis; the designed motion while
//! self-calibrating), then Servoing, then Converged once the error has
//! stayed inside the tolerance; the convergence bookkeeping.

use super::config::{AcquireConfig, ToleranceConfig};
use crate::control::{CameraTwist, LineFeatures};
use nalgebra::Vector3;

/// Where the servo is in the task.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Mode {
    Waiting,
    Acquiring {
        since_s: f64,
    },
    Servoing,
    Converged,
    /// Self-calibration gave up (the bound never reached the tolerance).
    NotIdentifiable,
}

impl Mode {
    /// When the current acquisition began, or `now_s` when not acquiring.
    pub const fn acquiring_since(self, now_s: f64) -> f64 {
        match self {
            Self::Acquiring { since_s } => since_s,
            _ => now_s,
        }
    }
}

/// The excitation while the normal is not observable: a roll about the
/// optical axis at `acquire.rate_hz`.
pub(super) fn acquisition_twist(acquire: &AcquireConfig, since_s: f64, now_s: f64) -> CameraTwist {
    let omega = 2.0 * core::f64::consts::PI * acquire.rate_hz;
    let phase = omega * (now_s - since_s);
    CameraTwist {
        v: Vector3::zeros(),
        w: Vector3::new(0.0, 0.0, acquire.amplitude_rad * omega * phase.cos()),
    }
}

/// Converged after `hold_samples` consecutive samples inside the tolerance;
/// left only when the error grows past twice the tolerance (hysteresis).
#[derive(Debug, Clone, Copy)]
pub(super) struct Convergence {
    tolerance: ToleranceConfig,
    tau_start: Option<f64>,
    inside: usize,
}

impl Convergence {
    /// The tolerance it judges by.
    pub const fn tolerance(&self) -> ToleranceConfig {
        self.tolerance
    }

    pub const fn new(tolerance: ToleranceConfig) -> Self {
        Self {
            tolerance,
            tau_start: None,
            inside: 0,
        }
    }

    /// The mode after a servo step with τ and the line error.
    pub fn update(
        &mut self,
        mode: Mode,
        tau: f64,
        tau_goal: f64,
        line_error: &LineFeatures,
        sheets: usize,
    ) -> Mode {
        let t = &self.tolerance;
        let tau_start = *self.tau_start.get_or_insert(tau);
        let tau_tol = t.tau_fraction * (tau_start - tau_goal).abs().max(1e-9);
        let mut inside = (tau - tau_goal).abs() <= tau_tol;
        let mut outside_twice = (tau - tau_goal).abs() > 2.0 * tau_tol;
        for s in 0..sheets {
            let (dt, dr) = (line_error[2 * s].abs(), line_error[2 * s + 1].abs());
            inside &= dt <= t.theta_rad && dr <= t.rho_px;
            outside_twice |= dt > 2.0 * t.theta_rad || dr > 2.0 * t.rho_px;
        }
        self.inside = if inside { self.inside + 1 } else { 0 };
        match mode {
            Mode::Converged if !outside_twice => Mode::Converged,
            _ if self.inside >= t.hold_samples => Mode::Converged,
            _ => Mode::Servoing,
        }
    }
}
