//! The self-calibration's measurement model (method.md §2, §6.2): the pixel
//! line a light sheet draws on a static face, seen from a known camera pose
//! through intrinsics σ; its analytic Jacobian in x = (α_u, α_v, u0, v0,
//! δ₁, δ₂, d), where (δ₁, δ₂) turn the face normal in its tangent plane and
//! d is the face's offset; the Fisher information a set of lines carries and
//! the Cramér–Rao bound it implies.
//!
//! The face is `n_Wᵀ X = d` in the world. From pose (R_WC, c) the camera
//! sees it as `n_Cᵀ P = r` with n_C = R_WCᵀ n_W and r = d − n_W·c, so the
//! stripe's normalised line is ℓ_n = r n_s − z0 n_C and its pixel line
//! ℓ_p = K⁻ᵀ ℓ_n. The normal lives on the sphere: a step turns it by
//! n(δ) = (n + B δ)/|n + B δ| with B an orthonormal basis of its tangent
//! plane, which has no singular direction (a pair of angles has one).

use crate::camera::Intrinsics;
use crate::geometry::{ImageLine, line_gradient, wrap_angle};
use crate::intrinsics::dlp_dsigma;
use crate::sheet::LightSheet;
use nalgebra::{Matrix2, Matrix3, Matrix3x2, SMatrix, SVector, UnitQuaternion, Vector2, Vector3};

/// A step in x.
pub type Step = SVector<f64, 7>;
/// Information (or normal-equation) matrix over x.
pub type Information = SMatrix<f64, 7, 7>;
/// ∂(θ_p, ρ_p)/∂x for one line.
pub type Row = SMatrix<f64, 2, 7>;

/// A face in the world: `normalᵀ X = offset`, normal unit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Face {
    /// Unit normal, world frame.
    pub normal: Vector3<f64>,
    /// Offset, metres.
    pub offset: f64,
}

/// A camera pose T_WC.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// R_WC.
    pub orientation: UnitQuaternion<f64>,
    /// Camera centre in the world, metres.
    pub centre: Vector3<f64>,
}

/// An orthonormal basis of the plane orthogonal to unit `n`.
#[must_use]
pub fn tangent_basis(n: &Vector3<f64>) -> Matrix3x2<f64> {
    let axis = if n.x.abs() < 0.8 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let e1 = n.cross(&axis).normalize();
    let e2 = n.cross(&e1);
    Matrix3x2::from_columns(&[e1, e2])
}

impl Face {
    /// The face after a step (δ₁, δ₂) of its normal in `basis` and `dd` of its offset.
    #[must_use]
    pub fn retract(&self, basis: &Matrix3x2<f64>, dn: Vector2<f64>, dd: f64) -> Self {
        Self {
            normal: (self.normal + basis * dn).normalize(),
            offset: self.offset + dd,
        }
    }

    /// The face seen from `pose`: (n_C, r). `None` when the camera is on or
    /// behind it.
    #[must_use]
    pub fn in_camera(&self, pose: &Pose) -> Option<(Vector3<f64>, f64)> {
        let r = self.offset - self.normal.dot(&pose.centre);
        (r > 0.0 && r.is_finite()).then(|| (pose.orientation.inverse() * self.normal, r))
    }
}

/// The pixel line `sheet` draws on `face` seen from `pose` through `k`.
#[must_use]
pub fn predict(k: &Intrinsics, face: &Face, sheet: &LightSheet, pose: &Pose) -> Option<ImageLine> {
    if !k.is_valid() {
        return None;
    }
    let (n_c, r) = face.in_camera(pose)?;
    let lp = k.line_to_pixel_homogeneous(&sheet.stripe_homogeneous(&n_c, r));
    ImageLine::from_homogeneous(&lp).map(|(l, _)| l)
}

/// [`predict`] and its analytic Jacobian in x, the normal's steps taken in
/// `basis` (see [`tangent_basis`]).
#[must_use]
pub fn predict_with_jacobian(
    k: &Intrinsics,
    face: &Face,
    basis: &Matrix3x2<f64>,
    sheet: &LightSheet,
    pose: &Pose,
) -> Option<(ImageLine, Row)> {
    if !k.is_valid() {
        return None;
    }
    let (n_c, r) = face.in_camera(pose)?;
    let ln = sheet.stripe_homogeneous(&n_c, r);
    let k_it = k.inverse_transpose();
    let lp = k_it * ln;
    let (line, sign) = ImageLine::from_homogeneous(&lp)?;
    let g = line_gradient(&(lp * sign)) * sign;
    // ∂ℓ_n/∂(δ₁, δ₂, d): r = d − n·c moves with the normal too.
    let r_wc: Matrix3<f64> = pose.orientation.to_rotation_matrix().into_inner();
    let mut dln = Matrix3::<f64>::zeros();
    for j in 0..2 {
        let b = basis.column(j);
        let col = sheet.normal * (-b.dot(&pose.centre)) - r_wc.transpose() * b * sheet.z0;
        dln.set_column(j, &col);
    }
    dln.set_column(2, &sheet.normal);
    let mut row = Row::zeros();
    row.fixed_view_mut::<2, 4>(0, 0)
        .copy_from(&(g * dlp_dsigma(k, &ln)));
    row.fixed_view_mut::<2, 3>(0, 4)
        .copy_from(&(g * k_it * dln));
    Some((line, row))
}

/// measured − predicted, θ wrapped.
#[must_use]
pub fn residual(measured: &ImageLine, predicted: &ImageLine) -> Vector2<f64> {
    Vector2::new(
        wrap_angle(measured.theta - predicted.theta),
        measured.rho - predicted.rho,
    )
}

/// The information one line adds: `count` samples at weight W = Σ⁻¹.
pub fn accumulate(info: &mut Information, row: &Row, weight: &Matrix2<f64>, count: f64) {
    *info += row.transpose() * (weight * count) * row;
}

/// The inverse of a symmetric positive-definite information matrix, via
/// its diagonally scaled Cholesky factor (the entries span ten orders of
/// magnitude: pixels, radians, metres). `None` when it is not positive
/// definite: some direction of x is not identified at all.
#[must_use]
pub fn covariance(info: &Information) -> Option<Information> {
    let mut d = Step::zeros();
    for i in 0..7 {
        let h = info[(i, i)];
        if !(h.is_finite() && h > 0.0) {
            return None;
        }
        d[i] = 1.0 / h.sqrt();
    }
    let scaled = Information::from_fn(|i, j| info[(i, j)] * d[i] * d[j]);
    let inv = scaled.cholesky()?.inverse();
    let cov = Information::from_fn(|i, j| inv[(i, j)] * d[i] * d[j]);
    cov.iter().all(|v| v.is_finite()).then_some(cov)
}

/// The Cramér–Rao bound on each intrinsic, as a fraction of the intrinsic's
/// value (α_u, α_v, u0, v0): `sqrt((I⁻¹)ᵢᵢ) / |σᵢ|`. Infinite when the
/// information is singular.
#[must_use]
pub fn intrinsics_bound(info: &Information, k: &Intrinsics) -> [f64; 4] {
    let sigma = k.to_array();
    covariance(info).map_or([f64::INFINITY; 4], |c| {
        core::array::from_fn(|i| c[(i, i)].max(0.0).sqrt() / sigma[i].abs().max(1e-12))
    })
}

/// Eigenvalues (ascending) of the information about relative changes:
/// σ as fractions of itself, the normal in radians, d as a fraction of the
/// camera's distance `r`. The smallest says how well the worst combination
/// is known (its one-sigma is 1/√λ), and a zero says it is not at all.
#[must_use]
pub fn relative_eigenvalues(info: &Information, k: &Intrinsics, r: f64) -> [f64; 7] {
    let s = k.to_array();
    let scale = Step::from_column_slice(&[s[0], s[1], s[2], s[3], 1.0, 1.0, r]);
    let m = Information::from_fn(|i, j| info[(i, j)] * scale[i] * scale[j]);
    let eig = nalgebra::SymmetricEigen::new(m);
    let mut v: [f64; 7] = core::array::from_fn(|i| eig.eigenvalues[i]);
    v.sort_unstable_by(f64::total_cmp);
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rig() -> (Intrinsics, Face, [LightSheet; 2]) {
        (
            Intrinsics {
                alpha_u: 600.0,
                alpha_v: 590.0,
                u0: 322.0,
                v0: 238.0,
            },
            Face {
                normal: Vector3::new(0.2, -0.1, 1.0).normalize(),
                offset: 0.27,
            },
            [
                LightSheet::crossing_axis(0.05, 0.3, false),
                LightSheet::crossing_axis(0.05, 0.3, true),
            ],
        )
    }

    fn pose(t: f64) -> Pose {
        Pose {
            orientation: UnitQuaternion::from_scaled_axis(Vector3::new(
                0.1 * (1.3 * t).sin(),
                -0.12 * (0.7 * t).sin(),
                0.3 * t.sin(),
            )),
            centre: Vector3::new(0.01 * t.cos(), -0.02, 0.015 * t),
        }
    }

    #[test]
    fn the_analytic_jacobian_matches_finite_differences() {
        let (k, face, sheets) = rig();
        let basis = tangent_basis(&face.normal);
        for t in [0.0, 0.7, 1.9, 3.1] {
            let p = pose(t);
            for sheet in &sheets {
                let (line, row) = predict_with_jacobian(&k, &face, &basis, sheet, &p).unwrap();
                // Independently of the model: points on both the face and the
                // sheet (camera frame), projected through K, lie on the line.
                let n_c = p.orientation.inverse() * face.normal;
                let r = face.offset - face.normal.dot(&p.centre);
                let along = n_c.cross(&sheet.normal);
                let a = nalgebra::Matrix3::from_rows(&[
                    n_c.transpose(),
                    sheet.normal.transpose(),
                    along.transpose(),
                ]);
                let on_both = a.try_inverse().unwrap() * Vector3::new(r, sheet.z0, 0.0);
                for t in [-0.05, 0.05] {
                    let q = on_both + along.normalize() * t;
                    let (u, v) = (k.alpha_u * q.x / q.z + k.u0, k.alpha_v * q.y / q.z + k.v0);
                    let off = u * line.theta.cos() + v * line.theta.sin() - line.rho;
                    assert!(off.abs() < 1e-6, "pixel off the predicted line by {off}");
                }
                for j in 0..7 {
                    let h = if j < 4 { 1e-4 } else { 1e-7 };
                    let at = |s: f64| {
                        let mut x = k.to_array();
                        let mut f = face;
                        if j < 4 {
                            x[j] += s * h;
                        } else if j < 6 {
                            let mut dn = Vector2::zeros();
                            dn[j - 4] = s * h;
                            f = face.retract(&basis, dn, 0.0);
                        } else {
                            f = face.retract(&basis, Vector2::zeros(), s * h);
                        }
                        predict(&Intrinsics::from_array(x), &f, sheet, &p).unwrap()
                    };
                    let fd = residual(&at(1.0), &at(-1.0)) / (2.0 * h);
                    for i in 0..2 {
                        let scale = row[(i, j)].abs().max(1e-6);
                        assert!(
                            (row[(i, j)] - fd[i]).abs() / scale < 1e-5,
                            "∂[{i}]/∂x[{j}] analytic {} vs {}",
                            row[(i, j)],
                            fd[i]
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn a_pure_roll_leaves_the_focal_scale_unidentified_and_tilts_remove_it() {
        // method notes: a roll about the optical axis has an exact null
        // direction (both focal lengths with the face's slant and distance).
        let (k, face, sheets) = rig();
        let basis = tangent_basis(&face.normal);
        let w = Matrix2::new(1e6, 0.0, 0.0, 100.0);
        let info_of = |tilt: f64| {
            let mut info = Information::zeros();
            for i in 0..200 {
                let t = f64::from(i) * 0.03;
                let p = Pose {
                    orientation: UnitQuaternion::from_scaled_axis(Vector3::new(
                        tilt * (1.3 * t).sin(),
                        tilt * (0.7 * t).sin(),
                        0.2 * t.sin(),
                    )),
                    centre: Vector3::zeros(),
                };
                for s in &sheets {
                    let (_, row) = predict_with_jacobian(&k, &face, &basis, s, &p).unwrap();
                    accumulate(&mut info, &row, &w, 1.0);
                }
            }
            info
        };
        let roll = relative_eigenvalues(&info_of(0.0), &k, 0.27);
        let tilted = relative_eigenvalues(&info_of(0.1), &k, 0.27);
        assert!(
            roll[0] < 1e-6 * roll[6],
            "roll only: {roll:?} should have a null direction"
        );
        assert!(tilted[0] > 1e-6 * tilted[6], "tilts: {tilted:?}");
        let bound = intrinsics_bound(&info_of(0.1), &k);
        assert!(
            bound.iter().all(|b| b.is_finite() && *b < 0.01),
            "{bound:?}"
        );
    }
}
