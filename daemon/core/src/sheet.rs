//! Laser light sheets fixed in the camera frame (method.md §2): reverse
//! projection of stripe pixels, the stripe's image line on a face, and the
//! stripe's 3D direction.

use crate::geometry::ImageLine;
use nalgebra::Vector3;
use reach_config::{ConfigError, SheetGeometry, SheetSpec};

/// A light sheet `n_sᵀ P = z0` in the camera frame. `n_s` need not be unit;
/// the calibration form has n_s = (−tan α, −tan α tan β, 1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LightSheet {
    /// Plane normal n_s (camera frame).
    pub normal: Vector3<f64>,
    /// Plane offset z0, metres.
    pub z0: f64,
}

/// Why a stripe pixel has no 3D point.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ReverseProjectionError {
    /// n_sᵀm ≤ 0: the pixel ray is parallel to or meets the sheet behind the camera.
    #[error("the pixel ray does not meet the light sheet in front of the camera")]
    RayMissesSheet,
    /// The point is farther than the sensor's range.
    #[error("the point lies beyond the sensor range")]
    OutOfRange,
}

impl LightSheet {
    /// The sheet a config entry describes; `key` names the entry in errors.
    pub fn from_spec(spec: &SheetSpec, key: &str) -> Result<Self, ConfigError> {
        Ok(match spec.geometry(key)? {
            SheetGeometry::Plane { normal, z0_m } => Self {
                normal: Vector3::from(normal),
                z0: z0_m,
            },
            SheetGeometry::Calibration {
                alpha_rad,
                beta_rad,
                baseline_m,
            } => Self::from_calibration(alpha_rad, beta_rad, baseline_m),
        })
    }

    /// From the paper's calibration (eq. 5): disparity angle α, tilt β
    /// (radians), baseline y0 (metres): z = z0 + tan α (x + y tan β), z0 = y0 tan α.
    #[must_use]
    pub fn from_calibration(alpha_rad: f64, beta_rad: f64, baseline_m: f64) -> Self {
        let t = alpha_rad.tan();
        Self {
            normal: Vector3::new(-t, -t * beta_rad.tan(), 1.0),
            z0: baseline_m * t,
        }
    }

    /// A sheet whose laser sits `baseline_m` from the camera centre along the
    /// camera's x axis (`vertical = false`) or y axis (`vertical = true`) and
    /// crosses the optical axis at `crossing_m`.
    #[must_use]
    pub fn crossing_axis(baseline_m: f64, crossing_m: f64, vertical: bool) -> Self {
        let t = crossing_m / baseline_m;
        let normal = if vertical {
            Vector3::new(0.0, -t, 1.0)
        } else {
            Vector3::new(-t, 0.0, 1.0)
        };
        Self {
            normal,
            z0: crossing_m,
        }
    }

    /// Whether the sheet is usable: finite, z0 > 0, a non-zero normal.
    #[must_use]
    pub fn is_valid(&self) -> bool {
        self.normal.iter().all(|c| c.is_finite())
            && self.normal.norm() > 1e-9
            && self.z0.is_finite()
            && self.z0 > 0.0
    }

    /// The 3D point of normalised image point m = (x, y): P = z0 m / (n_sᵀ m)
    /// (eq. 6), refused past `max_range_m`.
    pub fn reverse_project(
        &self,
        x: f64,
        y: f64,
        max_range_m: f64,
    ) -> Result<Vector3<f64>, ReverseProjectionError> {
        self.reverse_project_depth(x, y, max_range_m)
            .map(|z| Vector3::new(x * z, y * z, z))
    }

    /// The depth z = z0 / (n_sᵀ m) of [`Self::reverse_project`]'s point
    /// P = z (x, y, 1), in scalars: the servo sums hundreds of these a step.
    #[inline]
    pub fn reverse_project_depth(
        &self,
        x: f64,
        y: f64,
        max_range_m: f64,
    ) -> Result<f64, ReverseProjectionError> {
        let n = &self.normal;
        let d = n.x * x + n.y * y + n.z;
        if d <= 1e-12 {
            return Err(ReverseProjectionError::RayMissesSheet);
        }
        let z = self.z0 / d;
        if z * z * (x * x + y * y + 1.0) > max_range_m * max_range_m {
            return Err(ReverseProjectionError::OutOfRange);
        }
        Ok(z)
    }

    /// Homogeneous coefficients of the stripe's normalised image line on the
    /// face `nᵀP = r`: ℓ = r n_s − z0 n.
    #[must_use]
    pub fn stripe_homogeneous(
        &self,
        face_normal: &Vector3<f64>,
        face_distance_m: f64,
    ) -> Vector3<f64> {
        self.normal * face_distance_m - face_normal * self.z0
    }

    /// The stripe's normalised image line on the face `nᵀP = r`.
    #[must_use]
    pub fn stripe_line(
        &self,
        face_normal: &Vector3<f64>,
        face_distance_m: f64,
    ) -> Option<ImageLine> {
        ImageLine::from_homogeneous(&self.stripe_homogeneous(face_normal, face_distance_m))
            .map(|(l, _)| l)
    }

    /// Unit 3D direction of the stripe whose normalised image line is `line`:
    /// l = n_s × n_ℓ with n_ℓ = (cos θ, sin θ, −ρ).
    #[must_use]
    pub fn stripe_direction(&self, line: &ImageLine) -> Vector3<f64> {
        self.normal.cross(&line.homogeneous()).normalize()
    }

    /// The face distance r that best explains `line` on a face of normal n:
    /// least squares of r n_s − z0 n = k ℓ̂ in (r, k). Used when no stripe
    /// pixel reverse-projects (intrinsics far off on a grazing sheet).
    #[must_use]
    pub fn distance_from_line(&self, face_normal: &Vector3<f64>, line: &ImageLine) -> Option<f64> {
        let l = line.homogeneous();
        let a = nalgebra::Matrix3x2::from_columns(&[self.normal, -l]);
        let ata = a.transpose() * a;
        let solution = ata.try_inverse()? * a.transpose() * (face_normal * self.z0);
        (solution[0] > 0.0 && solution[0].is_finite()).then_some(solution[0])
    }

    /// The two unit face normals n that make this sheet show `line` at face
    /// distance r (method.md §3, seeding from goal features): solves
    /// r n_s − z0 n = k ℓ̂ for |n| = 1. `None` when no real root exists.
    #[must_use]
    pub fn normals_for_line(
        &self,
        line: &ImageLine,
        face_distance_m: f64,
    ) -> Option<[Vector3<f64>; 2]> {
        let lh = line.homogeneous();
        let a = lh.norm_squared();
        let b = -2.0 * face_distance_m * self.normal.dot(&lh);
        let c = face_distance_m * face_distance_m * self.normal.norm_squared() - self.z0 * self.z0;
        let disc = b * b - 4.0 * a * c;
        if disc < 0.0 || !disc.is_finite() {
            return None;
        }
        let sq = disc.sqrt();
        let n_of = |k: f64| (self.normal * face_distance_m - lh * k) / self.z0;
        Some([n_of((-b + sq) / (2.0 * a)), n_of((-b - sq) / (2.0 * a))])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute_force_hit(
        sheet: &LightSheet,
        n: &Vector3<f64>,
        r: f64,
        fixed: f64,
    ) -> Option<Vector3<f64>> {
        // Along the image row (or column) `fixed`: find the other coordinate
        // where the pixel ray meets the sheet and the face at the same depth,
        // by bisection on the depth gap.
        let rows = sheet.normal.x.abs() >= sheet.normal.y.abs();
        let ray = |t: f64| {
            if rows {
                Vector3::new(t, fixed, 1.0)
            } else {
                Vector3::new(fixed, t, 1.0)
            }
        };
        let depth_gap = |y: f64| {
            let m = ray(y);
            sheet.z0 / sheet.normal.dot(&m) - r / n.dot(&m)
        };
        // Scan for a sign change where both planes are in front of the camera.
        let front = |t: f64| sheet.normal.dot(&ray(t)) > 0.0 && n.dot(&ray(t)) > 0.0;
        let steps = 4000;
        let at = |i: i32| -2.0 + 4.0 * f64::from(i) / f64::from(steps);
        let i = (0..steps).find(|&i| {
            front(at(i))
                && front(at(i + 1))
                && depth_gap(at(i)).signum() != depth_gap(at(i + 1)).signum()
        })?;
        let (mut lo, mut hi) = (at(i), at(i + 1));
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if depth_gap(mid).signum() == depth_gap(lo).signum() {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let m = ray(0.5 * (lo + hi));
        Some(m * (r / n.dot(&m)))
    }

    #[test]
    fn reverse_projection_and_stripe_line_match_ray_plane_intersection() {
        let sheet = LightSheet::crossing_axis(0.05, 0.3, false);
        let sheet_v = LightSheet::crossing_axis(0.05, 0.3, true);
        let n = Vector3::new(0.2, -0.1, 1.0).normalize();
        let r = 0.3;
        let mut hits = 0;
        for (s, xs) in [
            (sheet_v, [-0.3, -0.1, 0.0, 0.15, 0.3]),
            (sheet, [-0.3, -0.1, 0.0, 0.15, 0.3]),
        ] {
            for x in xs {
                let Some(p) = brute_force_hit(&s, &n, r, x) else {
                    continue;
                };
                hits += 1;
                let (mx, my) = (p.x / p.z, p.y / p.z);
                let q = s.reverse_project(mx, my, 10.0).unwrap();
                assert!((q - p).norm() < 1e-9, "reverse projection {q} vs {p}");
                let line = s.stripe_line(&n, r).unwrap();
                let res = mx * line.theta.cos() + my * line.theta.sin() - line.rho;
                assert!(res.abs() < 1e-9, "pixel off the stripe line by {res}");
                // The 3D direction lies in both the sheet and the face.
                let d = s.stripe_direction(&line);
                assert!(d.dot(&n).abs() < 1e-9 && d.dot(&s.normal).abs() < 1e-9);
            }
        }
        assert!(hits >= 6, "the test geometry must hit the face");
    }

    #[test]
    fn rays_behind_or_beyond_are_refused() {
        let s = LightSheet::crossing_axis(0.05, 0.3, false);
        // n_sᵀm = -6x + 1 ≤ 0 for x ≥ 1/6.
        assert_eq!(
            s.reverse_project(0.2, 0.0, 10.0),
            Err(ReverseProjectionError::RayMissesSheet)
        );
        assert_eq!(
            s.reverse_project(0.16, 0.0, 1.0),
            Err(ReverseProjectionError::OutOfRange)
        );
    }

    #[test]
    fn goal_line_yields_the_true_normal_among_two_roots() {
        let s = LightSheet::from_calibration(85f64.to_radians(), 18f64.to_radians(), 0.35);
        let n = Vector3::new(0.569, 0.176, 0.803).normalize();
        let line = s.stripe_line(&n, 2.0).unwrap();
        let roots = s.normals_for_line(&line, 2.0).unwrap();
        let best = roots
            .iter()
            .map(|c| (c - n).norm())
            .fold(f64::INFINITY, f64::min);
        assert!(best < 1e-9, "{roots:?}");
        for c in roots {
            assert!((c.norm() - 1.0).abs() < 1e-9);
        }
    }
}
