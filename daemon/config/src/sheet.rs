//! One light sheet as a configuration gives it: reachd's `[[servo.sheets]]`
//! and a scenario's `[[sheets]]` use the same keys, defined here once. What
//! a sheet *is* stays with each side: reach-core builds the plane it
//! servoes on, the emulator the laser that casts it.

use crate::{ConfigError, in_range, in_range_open_low};

/// A sheet entry: the plane (`normal`, `z0_m`, camera frame) or the
/// paper's calibration (`alpha_rad`, `baseline_m`, optional `beta_rad`).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SheetSpec {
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

/// What a sheet entry describes, checked.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SheetGeometry {
    /// The plane n_sᵀP = z0: n_s finite and non-zero, z0 finite and > 0.
    Plane {
        /// n_s, camera frame (any length).
        normal: [f64; 3],
        /// z0, metres.
        z0_m: f64,
    },
    /// The paper's calibration, each value in its range.
    Calibration {
        /// α in (0, 1.57] rad.
        alpha_rad: f64,
        /// β in [−1.5, 1.5] rad (0 when not given).
        beta_rad: f64,
        /// y0 in (0, 10] m.
        baseline_m: f64,
    },
}

impl SheetSpec {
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

    /// Checks the entry; `key` is its dotted key (e.g. `servo.sheets[1]`),
    /// and an error names the key at fault.
    pub fn geometry(&self, key: &str) -> Result<SheetGeometry, ConfigError> {
        match (self.normal, self.z0_m, self.alpha_rad, self.baseline_m) {
            (Some(normal), Some(z0_m), None, None) => {
                let norm2: f64 = normal.iter().map(|c| c * c).sum();
                if !(normal.iter().all(|c| c.is_finite()) && norm2 > 1e-18) {
                    return Err(ConfigError::new(
                        format!("{key}.normal"),
                        "the sheet needs a finite non-zero normal",
                    ));
                }
                if !(z0_m.is_finite() && z0_m > 0.0) {
                    return Err(ConfigError::new(
                        format!("{key}.z0_m"),
                        "the sheet needs a finite z0_m > 0",
                    ));
                }
                Ok(SheetGeometry::Plane { normal, z0_m })
            }
            (None, None, Some(alpha_rad), Some(baseline_m)) => {
                in_range_open_low(&format!("{key}.alpha_rad"), alpha_rad, 0.0, 1.57)?;
                in_range_open_low(&format!("{key}.baseline_m"), baseline_m, 0.0, 10.0)?;
                let beta_rad = self.beta_rad.unwrap_or(0.0);
                in_range(&format!("{key}.beta_rad"), beta_rad, -1.5, 1.5)?;
                Ok(SheetGeometry::Calibration {
                    alpha_rad,
                    beta_rad,
                    baseline_m,
                })
            }
            _ => Err(ConfigError::new(
                key,
                "give either `normal` and `z0_m`, or `alpha_rad`, `baseline_m` (and optionally `beta_rad`)",
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_bad_entry_names_its_key() {
        let key = |spec: SheetSpec| spec.geometry("s").unwrap_err().key;
        assert_eq!(key(SheetSpec::plane([0.0; 3], 0.3)), "s.normal");
        assert_eq!(key(SheetSpec::plane([f64::NAN, 0.0, 1.0], 0.3)), "s.normal");
        assert_eq!(key(SheetSpec::plane([0.0, 0.0, 1.0], 0.0)), "s.z0_m");
        let calibration = |a, b, y| SheetSpec {
            alpha_rad: Some(a),
            beta_rad: b,
            baseline_m: Some(y),
            ..SheetSpec::default()
        };
        assert_eq!(key(calibration(1.6, None, 0.1)), "s.alpha_rad");
        assert_eq!(key(calibration(0.5, None, 0.0)), "s.baseline_m");
        assert_eq!(key(calibration(0.5, Some(2.0), 0.1)), "s.beta_rad");
        assert_eq!(key(SheetSpec::default()), "s");
        let mixed = SheetSpec {
            alpha_rad: Some(0.5),
            ..SheetSpec::plane([0.0, 0.0, 1.0], 0.3)
        };
        assert_eq!(key(mixed), "s");
        assert_eq!(
            calibration(0.5, None, 0.1).geometry("s"),
            Ok(SheetGeometry::Calibration {
                alpha_rad: 0.5,
                beta_rad: 0.0,
                baseline_m: 0.1
            })
        );
    }
}
