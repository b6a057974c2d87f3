//! Unknown intrinsics (method.md §6).
//!
//! The measured features are pixel lines L_p = (θ_p, ρ_p); the model works
//! in normalised coordinates, ℓ_p = K(σ)⁻ᵀ ℓ_n. Two estimators of σ:
//!
//! - `paper`: the paper's adaptive law (eq. 38–42), built on η = ∂L_p/∂L_n
//!   and μ = ∂L_p/∂σ derived here from that map (the printed eq. 39–41 are
//!   garbled); the servo solves (ω, σ̇) jointly and integrates σ̂.
//! - `ekf` (the mode's name; a batch estimator, not a filter): self-
//!   calibration of x = (σ, the face in the world) from the robot poses and
//!   every sample's pixel lines, identifiability first. [`model`] is the
//!   measurement model with its analytic Jacobian, the Fisher information
//!   and the Cramér–Rao bound; [`excitation`] designs the acquisition motion
//!   that maximises the information about σ (Ds-optimal over a small family);
//!   [`calibration`] is the multi-start Levenberg–Marquardt solver that
//!   stops acquiring when the bound says σ is known, and says so when it
//!   cannot be.

pub mod calibration;
pub mod excitation;
pub mod model;

pub use calibration::{EkfConfig, SelfCalibration, Verdict};

use crate::camera::Intrinsics;
use crate::geometry::{ImageLine, line_gradient};
use nalgebra::{Matrix2, Matrix2x4, SMatrix, Vector3};

/// ∂ℓ_p/∂σ at fixed ℓ_n, one column per (α_u, α_v, u0, v0).
pub(crate) fn dlp_dsigma(k: &Intrinsics, ln: &Vector3<f64>) -> SMatrix<f64, 3, 4> {
    let (au, av) = (k.alpha_u, k.alpha_v);
    SMatrix::<f64, 3, 4>::from_columns(&[
        Vector3::new(-ln.x / (au * au), 0.0, k.u0 * ln.x / (au * au)),
        Vector3::new(0.0, -ln.y / (av * av), k.v0 * ln.y / (av * av)),
        Vector3::new(0.0, 0.0, -ln.x / au),
        Vector3::new(0.0, 0.0, -ln.y / av),
    ])
}

/// The pixel line of normalised line `ln` under `k`, with η = ∂L_p/∂L_n
/// and μ = ∂L_p/∂σ. `None` for a degenerate line.
#[must_use]
pub fn pixel_line_jacobians(
    k: &Intrinsics,
    line_n: &ImageLine,
) -> Option<(ImageLine, Matrix2<f64>, Matrix2x4<f64>)> {
    let ln = line_n.homogeneous();
    let lp = k.line_to_pixel_homogeneous(&ln);
    let (line_p, sign) = ImageLine::from_homogeneous(&lp)?;
    let g = line_gradient(&(lp * sign)) * sign;
    let dln = SMatrix::<f64, 3, 2>::from_columns(&[
        Vector3::new(-line_n.theta.sin(), line_n.theta.cos(), 0.0),
        Vector3::new(0.0, 0.0, -1.0),
    ]);
    let eta = g * k.inverse_transpose() * dln;
    let mu = g * dlp_dsigma(k, &ln);
    Some((line_p, eta, mu))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::wrap_angle;

    #[test]
    fn eta_and_mu_match_finite_differences() {
        let k = Intrinsics {
            alpha_u: 18.0,
            alpha_v: 16.0,
            u0: 10.0,
            v0: 10.0,
        };
        for (theta, rho) in [(0.3, 0.2), (-1.1, 0.05), (2.5, 0.4), (0.9, 0.0001)] {
            let line = ImageLine { theta, rho };
            let (lp, eta, mu) = pixel_line_jacobians(&k, &line).unwrap();
            let eps = 1e-7;
            let at = |k: &Intrinsics, l: &ImageLine| k.line_to_pixel(l).unwrap();
            for j in 0..2 {
                let (mut a, mut b) = (line, line);
                if j == 0 {
                    a.theta += eps;
                    b.theta -= eps;
                } else {
                    a.rho += eps;
                    b.rho -= eps;
                }
                let (pa, pb) = (at(&k, &a), at(&k, &b));
                let fd = [
                    wrap_angle(pa.theta - pb.theta) / (2.0 * eps),
                    (pa.rho - pb.rho) / (2.0 * eps),
                ];
                for i in 0..2 {
                    let scale = eta[(i, j)].abs().max(1e-3);
                    assert!(
                        (eta[(i, j)] - fd[i]).abs() / scale < 1e-5,
                        "η[{i},{j}] {} vs {}",
                        eta[(i, j)],
                        fd[i]
                    );
                }
            }
            for j in 0..4 {
                let (mut a, mut b) = (k.to_array(), k.to_array());
                a[j] += eps;
                b[j] -= eps;
                let (pa, pb) = (
                    at(&Intrinsics::from_array(a), &line),
                    at(&Intrinsics::from_array(b), &line),
                );
                let fd = [
                    wrap_angle(pa.theta - pb.theta) / (2.0 * eps),
                    (pa.rho - pb.rho) / (2.0 * eps),
                ];
                for i in 0..2 {
                    let scale = mu[(i, j)].abs().max(1e-3);
                    assert!(
                        (mu[(i, j)] - fd[i]).abs() / scale < 1e-5,
                        "μ[{i},{j}] {} vs {}",
                        mu[(i, j)],
                        fd[i]
                    );
                }
            }
            // Points of the normalised line, taken to pixels, lie on L_p.
            let (c, s) = (line.theta.cos(), line.theta.sin());
            for t in [-0.4, 0.3] {
                let (x, y) = (rho * c - t * s, rho * s + t * c);
                let (u, v) = (k.alpha_u * x + k.u0, k.alpha_v * y + k.v0);
                let off = u * lp.theta.cos() + v * lp.theta.sin() - lp.rho;
                assert!(off.abs() < 1e-9, "pixel off L_p by {off}");
            }
        }
    }
}
