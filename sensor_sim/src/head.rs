//! The camera-laser head as the emulator builds it (method.md §2): a pinhole
//! camera and light sheets fixed in its frame.
//!
//! Written from method.md, not taken from reach-core, so that the emulator
//! is an independent oracle: a sign or convention error in the servo's
//! geometry shows up as a closed loop that misses the truth instead of
//! moving both sides together. Image lines here are the images of 3D lines
//! through the pinhole (the join of two projected points), never the
//! servo's line formula.

use nalgebra::{Matrix3, Vector3};
use reach_config::{ConfigError, in_range, in_range_open_low};

/// A pinhole camera: pixel (u, v) = (α_u x/z + u0, α_v y/z + v0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Focal length along u, pixels.
    pub alpha_u: f64,
    /// Focal length along v, pixels.
    pub alpha_v: f64,
    /// Principal point u, pixels.
    pub u0: f64,
    /// Principal point v, pixels.
    pub v0: f64,
}

/// An image line `u cos θ + v sin θ = ρ` in pixels, ρ ≥ 0 (method.md §2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelLine {
    /// Angle of the line's normal, radians, in (−π, π].
    pub theta: f64,
    /// Distance from the pixel origin, pixels, ≥ 0.
    pub rho: f64,
}

impl PixelLine {
    /// From `a u + b v + c = 0`; `None` for a degenerate triple.
    #[must_use]
    pub fn from_coefficients(a: f64, b: f64, c: f64) -> Option<Self> {
        let h = a.hypot(b);
        if !(h.is_finite() && h > 1e-300 && c.is_finite()) {
            return None;
        }
        // a u + b v = −c; make the right side non-negative.
        let s = if c > 0.0 { -1.0 } else { 1.0 };
        Some(Self {
            theta: (s * b).atan2(s * a),
            rho: -s * c / h,
        })
    }
}

impl Camera {
    /// From (α_u, α_v, u0, v0).
    #[must_use]
    pub const fn from_array(k: [f64; 4]) -> Self {
        Self {
            alpha_u: k[0],
            alpha_v: k[1],
            u0: k[2],
            v0: k[3],
        }
    }

    /// K, mapping a camera-frame direction to homogeneous pixels.
    #[must_use]
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(
            self.alpha_u,
            0.0,
            self.u0,
            0.0,
            self.alpha_v,
            self.v0,
            0.0,
            0.0,
            1.0,
        )
    }

    /// The pixel of a camera-frame point in front of the camera.
    #[must_use]
    pub fn project(&self, x: &Vector3<f64>) -> Option<(f64, f64)> {
        (x.z > 1e-12).then(|| {
            (
                self.alpha_u * x.x / x.z + self.u0,
                self.alpha_v * x.y / x.z + self.v0,
            )
        })
    }

    /// The image of the 3D line `p + s d` (camera frame): the join of the
    /// image of `p` and the vanishing point of `d`, in homogeneous pixels.
    #[must_use]
    pub fn image_of_line(&self, p: &Vector3<f64>, d: &Vector3<f64>) -> Option<PixelLine> {
        let k = self.matrix();
        let l = (k * p).cross(&(k * d));
        PixelLine::from_coefficients(l.x, l.y, l.z)
    }
}

/// A light sheet `n_sᵀ P = z0` in the camera frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sheet {
    /// Plane normal n_s (not necessarily unit).
    pub normal: Vector3<f64>,
    /// Plane offset z0, metres.
    pub z0: f64,
}

impl Sheet {
    /// The line where the sheet meets the plane `nᵀX = offset` (camera
    /// frame): a point and a direction, `None` when they are parallel.
    #[must_use]
    pub fn meet(
        &self,
        plane_normal: &Vector3<f64>,
        plane_offset: f64,
    ) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let d = self.normal.cross(plane_normal);
        if d.norm() < 1e-12 {
            return None;
        }
        // The point of the line nearest the origin: a combination of both normals.
        let (n1, n2) = (self.normal, *plane_normal);
        let (a11, a12, a22) = (n1.dot(&n1), n1.dot(&n2), n2.dot(&n2));
        let det = a11 * a22 - a12 * a12;
        let a = (self.z0 * a22 - plane_offset * a12) / det;
        let b = (plane_offset * a11 - self.z0 * a12) / det;
        Some((n1 * a + n2 * b, d))
    }

    /// Where its laser sits: the sheet's point on the camera's x (or y)
    /// axis, as for a laser mounted beside the lens.
    #[must_use]
    pub fn emitter(&self) -> Vector3<f64> {
        if self.normal.x.abs() >= self.normal.y.abs() {
            Vector3::new(self.z0 / self.normal.x, 0.0, 0.0)
        } else {
            Vector3::new(0.0, self.z0 / self.normal.y, 0.0)
        }
    }

    /// Whether a near-vertical stripe is scanned by rows (else by columns).
    #[must_use]
    pub fn scans_rows(&self) -> bool {
        self.normal.x.abs() >= self.normal.y.abs()
    }
}

/// A sheet in a scenario file: the plane (`normal`, `z0_m`) or the paper's
/// calibration (`alpha_rad`, `baseline_m`, optional `beta_rad`, eq. 5). The
/// keys are those of reachd's `[[servo.sheets]]`, so one head description
/// serves both.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SheetSpec {
    /// Plane normal n_s (with `z0_m`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub normal: Option<[f64; 3]>,
    /// Plane offset, metres (with `normal`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub z0_m: Option<f64>,
    /// Disparity angle α, radians.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub alpha_rad: Option<f64>,
    /// Tilt β, radians.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub beta_rad: Option<f64>,
    /// Baseline y0, metres.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub baseline_m: Option<f64>,
}

impl SheetSpec {
    /// Validates and builds the sheet; `key` is this entry's dotted key.
    pub fn build(&self, key: &str) -> Result<Sheet, ConfigError> {
        let sheet = match (self.normal, self.z0_m, self.alpha_rad, self.baseline_m) {
            (Some(n), Some(z0), None, None) => Sheet {
                normal: Vector3::from(n),
                z0,
            },
            (None, None, Some(alpha), Some(y0)) => {
                in_range_open_low(&format!("{key}.alpha_rad"), alpha, 0.0, 1.57)?;
                in_range_open_low(&format!("{key}.baseline_m"), y0, 0.0, 10.0)?;
                let beta = self.beta_rad.unwrap_or(0.0);
                in_range(&format!("{key}.beta_rad"), beta, -1.5, 1.5)?;
                // Eq. 5: z = z0 + tan α (x + y tan β) with z0 = y0 tan α.
                let t = alpha.tan();
                Sheet {
                    normal: Vector3::new(-t, -t * beta.tan(), 1.0),
                    z0: y0 * t,
                }
            }
            _ => {
                return Err(ConfigError::new(
                    key,
                    "give either `normal` and `z0_m`, or `alpha_rad`, `baseline_m` (and optionally `beta_rad`)",
                ));
            }
        };
        if !(sheet.normal.iter().all(|c| c.is_finite()) && sheet.normal.norm() > 1e-9) {
            return Err(ConfigError::new(
                format!("{key}.normal"),
                "the sheet needs a finite non-zero normal",
            ));
        }
        if !(sheet.z0.is_finite() && sheet.z0 > 0.0) {
            return Err(ConfigError::new(
                format!("{key}.z0_m"),
                "the sheet needs a finite z0_m > 0",
            ));
        }
        Ok(sheet)
    }
}

/// The total-least-squares line through pixels, as a user's teach step fits
/// the stripe it sees; `None` with fewer than two distinct points.
#[must_use]
pub fn fit_line(points: &[(f64, f64)]) -> Option<PixelLine> {
    if points.len() < 2 {
        return None;
    }
    let n = points.len() as f64;
    let (su, sv) = points
        .iter()
        .fold((0.0, 0.0), |(a, b), &(u, v)| (a + u, b + v));
    let (mu, mv) = (su / n, sv / n);
    let (mut suu, mut suv, mut svv) = (0.0, 0.0, 0.0);
    for &(u, v) in points {
        let (du, dv) = (u - mu, v - mv);
        suu += du * du;
        suv += du * dv;
        svv += dv * dv;
    }
    if suu + svv < 1e-18 {
        return None;
    }
    // The normal is the scatter's minor axis: angle φ with tan 2φ = 2 suv / (suu − svv)
    // gives the major axis; the normal is perpendicular to it.
    let major = 0.5 * (2.0 * suv).atan2(suu - svv);
    let (a, b) = (-major.sin(), major.cos());
    PixelLine::from_coefficients(a, b, -(a * mu + b * mv))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_line_fitted_through_points_of_a_known_line_is_that_line() {
        for (theta, rho) in [(0.3, 120.0), (-2.0, 5.0), (1.2, 300.0), (3.0, 0.5)] {
            let (c, s) = (f64::cos(theta), f64::sin(theta));
            let points: Vec<(f64, f64)> = (0..50)
                .map(|i| {
                    let t = f64::from(i) * 7.0 - 150.0;
                    (rho * c - t * s, rho * s + t * c)
                })
                .collect();
            let fit = fit_line(&points).unwrap();
            assert!((fit.theta - theta).abs() < 1e-9, "{fit:?} vs θ {theta}");
            assert!((fit.rho - rho).abs() < 1e-9, "{fit:?} vs ρ {rho}");
        }
    }

    #[test]
    fn the_image_of_a_3d_line_passes_through_its_projected_points() {
        let camera = Camera::from_array([800.0, 780.0, 320.0, 240.0]);
        let (p, d) = (Vector3::new(0.05, -0.02, 0.4), Vector3::new(0.1, 1.0, 0.3));
        let line = camera.image_of_line(&p, &d).unwrap();
        for s in [-0.1, 0.0, 0.05, 0.2] {
            let (u, v) = camera.project(&(p + d * s)).unwrap();
            let residual = u * line.theta.cos() + v * line.theta.sin() - line.rho;
            assert!(residual.abs() < 1e-9, "s {s}: {residual}");
        }
        assert!(line.rho >= 0.0);
    }

    #[test]
    fn the_calibration_form_follows_eq_5() {
        let spec = SheetSpec {
            alpha_rad: Some(0.5),
            beta_rad: Some(0.1),
            baseline_m: Some(0.06),
            ..SheetSpec::default()
        };
        let sheet = spec.build("sheets[0]").unwrap();
        // A point with z = z0 + tan α (x + y tan β) lies on the sheet.
        let (x, y) = (0.03, -0.07);
        let z = 0.06 * 0.5f64.tan() + 0.5f64.tan() * (x + y * 0.1f64.tan());
        let residual = sheet.normal.dot(&Vector3::new(x, y, z)) - sheet.z0;
        assert!(residual.abs() < 1e-12, "{residual}");
        let bad = SheetSpec {
            alpha_rad: Some(2.0),
            baseline_m: Some(0.06),
            ..SheetSpec::default()
        };
        assert_eq!(
            bad.build("sheets[1]").unwrap_err().key,
            "sheets[1].alpha_rad"
        );
    }
}
