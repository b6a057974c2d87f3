//! The stripe feature Jacobians (method.md §4).
//!
//! A static face seen from a moving camera changes as ṅ = n × ω, ṙ = −nᵀv,
//! so the stripe's line coefficients move as ℓ̇ = −n_s nᵀ v − z0 [n]ₓ ω and
//! (θ̇, ρ̇) = G ℓ̇ with G = ∂(θ, ρ)/∂ℓ. Pixel features apply K⁻ᵀ first. The
//! sign flip that keeps ρ ≥ 0 flips ℓ̇ too.

use crate::camera::Intrinsics;
use crate::geometry::{ImageLine, line_gradient, skew};
use crate::sheet::LightSheet;
use nalgebra::{Matrix2x3, Matrix3, RowVector3, Vector3};

/// One sheet's features and their Jacobians at a face (n, r).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StripeJacobian {
    /// The model's (θ, ρ) at this face.
    pub line: ImageLine,
    /// ∂(θ, ρ)/∂v.
    pub j_v: Matrix2x3<f64>,
    /// ∂(θ, ρ)/∂ω.
    pub j_w: Matrix2x3<f64>,
}

/// Jacobians of one sheet's stripe on the face `nᵀP = r` (camera frame).
/// With `intrinsics`, the features are in pixels; without, normalised.
/// `None` when the stripe's image line is degenerate.
#[must_use]
pub fn stripe_jacobian(
    sheet: &LightSheet,
    face_normal: &Vector3<f64>,
    face_distance_m: f64,
    intrinsics: Option<&Intrinsics>,
) -> Option<StripeJacobian> {
    let map = intrinsics.map_or_else(Matrix3::identity, Intrinsics::inverse_transpose);
    let l = map * sheet.stripe_homogeneous(face_normal, face_distance_m);
    let (line, sign) = ImageLine::from_homogeneous(&l)?;
    let g = line_gradient(&(l * sign)) * sign;
    let dl_dv = -(map * sheet.normal) * face_normal.transpose();
    let dl_dw = -(map * skew(face_normal)) * sheet.z0;
    Some(StripeJacobian {
        line,
        j_v: g * dl_dv,
        j_w: g * dl_dw,
    })
}

/// ∂τ/∂v = −nᵀ / r* (τ does not depend on ω).
#[must_use]
pub fn tau_jacobian(face_normal: &Vector3<f64>, goal_distance_m: f64) -> RowVector3<f64> {
    -face_normal.transpose() / goal_distance_m
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::wrap_angle;
    use nalgebra::{UnitQuaternion, Vector6};

    /// Face `n_W·X = d` seen from camera pose (q, c): (n_C, r).
    fn face_in_camera(
        q: &UnitQuaternion<f64>,
        c: &Vector3<f64>,
        n_w: &Vector3<f64>,
        d: f64,
    ) -> (Vector3<f64>, f64) {
        (q.inverse() * n_w, d - n_w.dot(c))
    }

    fn features(
        sheet: &LightSheet,
        k: Option<&Intrinsics>,
        q: &UnitQuaternion<f64>,
        c: &Vector3<f64>,
        n_w: &Vector3<f64>,
        d: f64,
    ) -> (f64, f64, f64) {
        let (n, r) = face_in_camera(q, c, n_w, d);
        let j = stripe_jacobian(sheet, &n, r, k).unwrap();
        (j.line.theta, j.line.rho, r / 0.3)
    }

    /// Pseudo-random poses from a fixed sequence.
    fn lcg(state: &mut u64) -> f64 {
        *state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*state >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    }

    #[test]
    fn jacobians_match_central_finite_differences_at_random_poses() {
        let sheets = [
            LightSheet::crossing_axis(0.05, 0.3, false),
            LightSheet::crossing_axis(0.05, 0.3, true),
            LightSheet::from_calibration(85f64.to_radians(), 18f64.to_radians(), 0.35),
        ];
        let k = Intrinsics {
            alpha_u: 600.0,
            alpha_v: 580.0,
            u0: 320.0,
            v0: 240.0,
        };
        let mut seed = 12345u64;
        let mut checked = 0;
        for trial in 0..60 {
            let sheet = &sheets[trial % 3];
            let intrinsics = if trial % 2 == 0 { Some(&k) } else { None };
            let q = UnitQuaternion::from_scaled_axis(
                Vector3::new(lcg(&mut seed), lcg(&mut seed), lcg(&mut seed)) * 0.4,
            );
            let c = Vector3::new(lcg(&mut seed), lcg(&mut seed), lcg(&mut seed)) * 0.05;
            let n_w =
                (q * Vector3::new(0.3 * lcg(&mut seed), 0.3 * lcg(&mut seed), 1.0)).normalize();
            let d = n_w.dot(&c) + 0.3 + 0.2 * lcg(&mut seed).abs();
            let (n, r) = face_in_camera(&q, &c, &n_w, d);
            let Some(j) = stripe_jacobian(sheet, &n, r, intrinsics) else {
                continue;
            };
            let jt = tau_jacobian(&n, 0.3);
            for axis in 0..6 {
                let mut xi = Vector6::zeros();
                xi[axis] = 1.0;
                let eps = 1e-6;
                let perturbed = |s: f64| {
                    let v = Vector3::new(xi[0], xi[1], xi[2]) * (s * eps);
                    let w = Vector3::new(xi[3], xi[4], xi[5]) * (s * eps);
                    let q2 = q * UnitQuaternion::from_scaled_axis(w);
                    let c2 = c + q * v;
                    features(sheet, intrinsics, &q2, &c2, &n_w, d)
                };
                let (p, m) = (perturbed(1.0), perturbed(-1.0));
                let fd = [
                    wrap_angle(p.0 - m.0) / (2.0 * eps),
                    (p.1 - m.1) / (2.0 * eps),
                    (p.2 - m.2) / (2.0 * eps),
                ];
                let analytic = if axis < 3 {
                    [j.j_v[(0, axis)], j.j_v[(1, axis)], jt[axis]]
                } else {
                    [j.j_w[(0, axis - 3)], j.j_w[(1, axis - 3)], 0.0]
                };
                for (a, f) in analytic.iter().zip(fd) {
                    let scale = a.abs().max(f.abs()).max(1e-3 * (1.0 + j.line.rho));
                    assert!(
                        (a - f).abs() / scale <= 1e-5,
                        "trial {trial} axis {axis}: analytic {a} vs fd {f}"
                    );
                }
            }
            checked += 1;
        }
        assert!(checked >= 50, "only {checked} poses had a stripe");
    }
}
