//! Frames, rotations and image lines shared by the servo core (method.md §1).
//!
//! Quaternions on the wire are scalar first (w, x, y, z); inside we use
//! nalgebra's `UnitQuaternion`. Image lines follow the ViSP/Chaumette
//! convention `x cos θ + y sin θ = ρ` with ρ ≥ 0.

use core::f64::consts::PI;
use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};

/// The skew-symmetric matrix `[a]ₓ` with `[a]ₓ b = a × b`.
#[must_use]
pub fn skew(a: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -a.z, a.y, a.z, 0.0, -a.x, -a.y, a.x, 0.0)
}

/// Wraps an angle into (−π, π].
#[must_use]
pub fn wrap_angle(a: f64) -> f64 {
    let mut w = a % (2.0 * PI);
    if w <= -PI {
        w += 2.0 * PI;
    } else if w > PI {
        w -= 2.0 * PI;
    }
    w
}

/// Unit quaternion from a wire `[w, x, y, z]`; `None` unless finite and of
/// unit norm within 1e-6 (a robot that reports a non-unit rotation is broken).
#[must_use]
pub fn quaternion_from_wxyz(q: &[f64; 4]) -> Option<UnitQuaternion<f64>> {
    if !q.iter().all(|c| c.is_finite()) {
        return None;
    }
    let raw = Quaternion::new(q[0], q[1], q[2], q[3]);
    let norm = raw.norm();
    if (norm - 1.0).abs() > 1e-6 {
        return None;
    }
    Some(UnitQuaternion::new_unchecked(raw / norm))
}

/// An image line `x cos θ + y sin θ = ρ`, ρ ≥ 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageLine {
    /// Angle of the line's normal, radians, in (−π, π].
    pub theta: f64,
    /// Distance of the line from the origin, ≥ 0.
    pub rho: f64,
}

impl ImageLine {
    /// The line of homogeneous coefficients ℓ (ℓ·(x, y, 1) = 0), and the sign
    /// s ∈ {+1, −1} applied to ℓ to keep ρ ≥ 0. `None` when ℓ₁ = ℓ₂ = 0 (the
    /// line at infinity) or ℓ is not finite.
    #[must_use]
    pub fn from_homogeneous(l: &Vector3<f64>) -> Option<(Self, f64)> {
        let h = l.x.hypot(l.y);
        if !(h.is_finite() && h > 1e-300 && l.z.is_finite()) {
            return None;
        }
        let sign = if -l.z / h < 0.0 { -1.0 } else { 1.0 };
        let (a, b, c) = (sign * l.x / h, sign * l.y / h, sign * l.z / h);
        Some((
            Self {
                theta: b.atan2(a),
                rho: -c,
            },
            sign,
        ))
    }

    /// Homogeneous coefficients (cos θ, sin θ, −ρ).
    #[must_use]
    pub fn homogeneous(&self) -> Vector3<f64> {
        Vector3::new(self.theta.cos(), self.theta.sin(), -self.rho)
    }
}

/// `∂(θ, ρ)/∂ℓ` at ℓ (method.md §4), for ℓ already sign-corrected so ρ ≥ 0.
#[must_use]
pub fn line_gradient(l: &Vector3<f64>) -> nalgebra::Matrix2x3<f64> {
    let h2 = l.x * l.x + l.y * l.y;
    let h = h2.sqrt();
    let h3 = h2 * h;
    nalgebra::Matrix2x3::new(
        -l.y / h2,
        l.x / h2,
        0.0,
        l.z * l.x / h3,
        l.z * l.y / h3,
        -1.0 / h,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_angle_lands_in_half_open_interval() {
        for k in -5..=5 {
            let a = 0.3 + f64::from(k) * 2.0 * PI;
            assert!((wrap_angle(a) - 0.3).abs() < 1e-12);
        }
        assert!((wrap_angle(PI) - PI).abs() < 1e-15);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-15);
    }

    #[test]
    fn homogeneous_round_trip_keeps_rho_non_negative() {
        let l = Vector3::new(0.3, -0.4, 0.7); // ρ = -0.7/0.5 < 0 → flipped
        let (line, sign) = ImageLine::from_homogeneous(&l).unwrap();
        assert_eq!(sign, -1.0);
        assert!((line.rho - 1.4).abs() < 1e-12);
        let back = line.homogeneous();
        assert!((back - (-l / 0.5)).norm() < 1e-12);
        assert!(ImageLine::from_homogeneous(&Vector3::new(0.0, 0.0, 1.0)).is_none());
    }

    #[test]
    fn non_unit_quaternions_are_refused() {
        assert!(quaternion_from_wxyz(&[1.0, 0.0, 0.0, 0.0]).is_some());
        assert!(quaternion_from_wxyz(&[2.0, 0.0, 0.0, 0.0]).is_none());
        assert!(quaternion_from_wxyz(&[f64::NAN, 0.0, 0.0, 0.0]).is_none());
    }
}
