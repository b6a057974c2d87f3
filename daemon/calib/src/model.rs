//! The measurement model (docs/calibration.md, "Model").
//!
//! The robot reports its flange pose `T_BF = (R_F, t_F)` in the base frame.
//! The camera sits on the flange at the hand–eye transform `X = (R_X, t_X)`
//! (the camera's orientation and origin in the flange frame), so the camera
//! pose is `R_C = R_F R_X`, `t_C = R_F t_X + t_F`. The surface is the plane
//! `n_Bᵀ P = d` in the base frame. In the camera frame it is `nᵀ P = r` with
//! `n = R_Cᵀ n_B`, `r = d − n_Bᵀ t_C` (r > 0: the camera is in front of it).
//! Sheet j is the plane `a_jᵀ P = 1` in the camera frame (`a = n_s / z0` of
//! method.md §2). The stripe is the intersection of the two planes; its
//! image line in normalised coordinates is `ℓ = r a_j − n` (method.md's
//! `ℓ = r n_s − z0 n` divided by z0), in pixels `ℓ_p = K⁻ᵀ ℓ`.
//!
//! An observation is one sheet's stripe at one flange pose, summarised by
//! the two ends of the segment fitted to its peaks. Its residuals are the
//! signed pixel distances of those two ends to the predicted line: two
//! numbers that carry the line's two degrees of freedom, measured where the
//! data are (not about the image origin, where θ and ρ are strongly
//! correlated).

use nalgebra::{DMatrix, DVector, Matrix3, Unit, UnitQuaternion, Vector3};
use reach_core::geometry::skew;

/// The rig: what a calibration finds.
#[derive(Debug, Clone, PartialEq)]
pub struct Rig {
    /// Each sheet's plane in the camera frame, `aᵀP = 1`.
    pub sheets: Vec<Vector3<f64>>,
    /// The camera's orientation in the flange frame.
    pub hand_eye_rotation: UnitQuaternion<f64>,
    /// The camera's origin in the flange frame, metres.
    pub hand_eye_translation_m: Vector3<f64>,
    /// (α_u, α_v, u0, v0), pixels.
    pub intrinsics: [f64; 4],
}

/// The flat surface the head looks at: `normalᵀ P = distance_m` in the
/// robot's base frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Plane {
    /// Unit normal, base frame.
    pub normal: Unit<Vector3<f64>>,
    /// Offset along it, metres.
    pub distance_m: f64,
}

/// Everything the solver estimates.
#[derive(Debug, Clone, PartialEq)]
pub struct State {
    /// The rig.
    pub rig: Rig,
    /// The surface.
    pub plane: Plane,
}

/// One sheet's stripe at one flange pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// The flange's orientation in the base frame.
    pub flange_rotation: UnitQuaternion<f64>,
    /// The flange's origin in the base frame, metres.
    pub flange_translation_m: Vector3<f64>,
    /// Which sheet.
    pub sheet: usize,
    /// The fitted segment's two ends, pixels (u, v).
    pub ends_px: [[f64; 2]; 2],
}

/// Residuals per observation.
pub const ROWS_PER_OBSERVATION: usize = 2;

/// The parameter vector's layout for `sheets` sheets (increments, see
/// [`State::retract`]): each sheet's `a` (3), the hand–eye rotation (3, a
/// rotation vector applied on the right), its translation (3), the
/// intrinsics (4), the plane's normal (2, in its tangent plane) and offset (1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    /// Sheets.
    pub sheets: usize,
}

impl Layout {
    /// Index of sheet `j`'s first component.
    #[must_use]
    pub const fn sheet(&self, j: usize) -> usize {
        3 * j
    }
    /// Index of the hand–eye rotation's first component.
    #[must_use]
    pub const fn rotation(&self) -> usize {
        3 * self.sheets
    }
    /// Index of the hand–eye translation's first component.
    #[must_use]
    pub const fn translation(&self) -> usize {
        3 * self.sheets + 3
    }
    /// Index of α_u (then α_v, u0, v0).
    #[must_use]
    pub const fn intrinsics(&self) -> usize {
        3 * self.sheets + 6
    }
    /// Index of the plane normal's first tangent component.
    #[must_use]
    pub const fn plane_normal(&self) -> usize {
        3 * self.sheets + 10
    }
    /// Index of the plane's offset.
    #[must_use]
    pub const fn plane_distance(&self) -> usize {
        3 * self.sheets + 12
    }
    /// Parameters in all.
    #[must_use]
    pub const fn len(&self) -> usize {
        3 * self.sheets + 13
    }
    /// Never empty (the rig and the plane are always there).
    #[must_use]
    pub const fn is_empty(&self) -> bool {
        false
    }
    /// Each parameter's name, as reports give it.
    #[must_use]
    pub fn names(&self) -> Vec<String> {
        let mut n = Vec::with_capacity(self.len());
        for j in 0..self.sheets {
            for c in ["x", "y", "z"] {
                n.push(format!("sheets[{j}].a_{c}"));
            }
        }
        for c in ["x", "y", "z"] {
            n.push(format!("hand_eye.rotation_{c}"));
        }
        for c in ["x", "y", "z"] {
            n.push(format!("hand_eye.translation_{c}"));
        }
        for c in ["alpha_u", "alpha_v", "u0", "v0"] {
            n.push(format!("intrinsics.{c}"));
        }
        n.push("surface.normal_t1".into());
        n.push("surface.normal_t2".into());
        n.push("surface.distance".into());
        n
    }
}

/// The plane normal's tangent basis: reach-core's (the face model of the
/// intrinsics estimator uses the same), as two vectors.
#[must_use]
pub fn tangent_basis(n: &Unit<Vector3<f64>>) -> (Vector3<f64>, Vector3<f64>) {
    let b = reach_core::intrinsics::model::tangent_basis(n);
    (b.column(0).into(), b.column(1).into())
}

impl State {
    /// The layout of this state's parameters.
    #[must_use]
    pub fn layout(&self) -> Layout {
        Layout {
            sheets: self.rig.sheets.len(),
        }
    }

    /// The state moved by the increment `delta` (laid out as [`Layout`]).
    #[must_use]
    pub fn retract(&self, delta: &DVector<f64>) -> Self {
        let l = self.layout();
        let mut s = self.clone();
        for (j, a) in s.rig.sheets.iter_mut().enumerate() {
            *a += delta.fixed_rows::<3>(l.sheet(j));
        }
        let phi: Vector3<f64> = delta.fixed_rows::<3>(l.rotation()).into();
        s.rig.hand_eye_rotation *= UnitQuaternion::from_scaled_axis(phi);
        s.rig.hand_eye_translation_m += delta.fixed_rows::<3>(l.translation());
        for (k, v) in s.rig.intrinsics.iter_mut().enumerate() {
            *v += delta[l.intrinsics() + k];
        }
        let (t1, t2) = tangent_basis(&self.plane.normal);
        let moved = self.plane.normal.into_inner()
            + t1 * delta[l.plane_normal()]
            + t2 * delta[l.plane_normal() + 1];
        s.plane.normal = Unit::new_normalize(moved);
        s.plane.distance_m += delta[l.plane_distance()];
        s
    }

    /// The surface in the camera frame at a flange pose: (n, r).
    #[must_use]
    pub fn surface_in_camera(&self, o: &Observation) -> (Vector3<f64>, f64) {
        let rc = o.flange_rotation * self.rig.hand_eye_rotation;
        let tc = o.flange_rotation * self.rig.hand_eye_translation_m + o.flange_translation_m;
        let n = rc.inverse() * self.plane.normal.into_inner();
        let r = self.plane.distance_m - self.plane.normal.dot(&tc);
        (n, r)
    }

    /// The predicted image line of an observation's sheet, in pixels
    /// (homogeneous: `ℓ_p · (u, v, 1) = 0` on it); `None` if the sheet does
    /// not exist, the camera is behind the surface, or the line degenerates.
    #[must_use]
    pub fn predicted_line(&self, o: &Observation) -> Option<Vector3<f64>> {
        let a = self.rig.sheets.get(o.sheet)?;
        let (n, r) = self.surface_in_camera(o);
        if r <= 0.0 {
            return None;
        }
        let l = a * r - n;
        let lp = k_inv_t(&self.rig.intrinsics) * l;
        (lp.x.hypot(lp.y) > 1e-12 && lp.iter().all(|v| v.is_finite())).then_some(lp)
    }

    /// The residuals of `observations` (pixels, [`ROWS_PER_OBSERVATION`]
    /// each) and, if asked, their Jacobian against [`State::retract`]'s
    /// increment. `None` when an observation has no predicted line (see
    /// [`State::predicted_line`]).
    #[must_use]
    pub fn residuals(
        &self,
        observations: &[Observation],
        jacobian: bool,
    ) -> Option<(DVector<f64>, Option<DMatrix<f64>>)> {
        let lay = self.layout();
        let rows = ROWS_PER_OBSERVATION * observations.len();
        let mut res = DVector::zeros(rows);
        let mut jac = jacobian.then(|| DMatrix::zeros(rows, lay.len()));
        let [au, av, u0, v0] = self.rig.intrinsics;
        let m = k_inv_t(&self.rig.intrinsics);
        let (t1, t2) = tangent_basis(&self.plane.normal);
        let nb = self.plane.normal.into_inner();
        for (i, o) in observations.iter().enumerate() {
            let a = *self.rig.sheets.get(o.sheet)?;
            let rf = o.flange_rotation;
            let rc = rf * self.rig.hand_eye_rotation;
            let tc = rf * self.rig.hand_eye_translation_m + o.flange_translation_m;
            let n = rc.inverse() * nb;
            let r = self.plane.distance_m - nb.dot(&tc);
            if r <= 0.0 {
                return None;
            }
            let l = a * r - n;
            let lp = m * l;
            let h = lp.x.hypot(lp.y);
            if h <= 1e-12 || !lp.iter().all(|v| v.is_finite()) {
                return None;
            }
            for (k, end) in o.ends_px.iter().enumerate() {
                let p = Vector3::new(end[0], end[1], 1.0);
                let e = lp.dot(&p) / h;
                let row = ROWS_PER_OBSERVATION * i + k;
                res[row] = e;
                let Some(jac) = jac.as_mut() else {
                    continue;
                };
                // de/dℓ_p, then through K⁻ᵀ to de/dℓ.
                let g = p / h - Vector3::new(lp.x, lp.y, 0.0) * (e / (h * h));
                let dl = m.transpose() * g;
                // ℓ = r a − n.
                let de_da = dl * r;
                let de_dr = dl.dot(&a);
                let de_dn = -dl;
                // n = R_Cᵀ n_B; r = d − n_Bᵀ t_C.
                let de_dphi = skew(&n).transpose() * de_dn;
                let de_dt = (rf.inverse() * nb) * (-de_dr);
                let de_dnb = rc * de_dn - tc * de_dr;
                let mut put = |col: usize, v: f64| jac[(row, col)] = v;
                for c in 0..3 {
                    put(lay.sheet(o.sheet) + c, de_da[c]);
                    put(lay.rotation() + c, de_dphi[c]);
                    put(lay.translation() + c, de_dt[c]);
                }
                // ℓ_p = (ℓ1/α_u, ℓ2/α_v, ℓ3 − u0 ℓ1/α_u − v0 ℓ2/α_v).
                put(lay.intrinsics(), (-g.x + g.z * u0) * l.x / (au * au));
                put(lay.intrinsics() + 1, (-g.y + g.z * v0) * l.y / (av * av));
                put(lay.intrinsics() + 2, -g.z * l.x / au);
                put(lay.intrinsics() + 3, -g.z * l.y / av);
                put(lay.plane_normal(), de_dnb.dot(&t1));
                put(lay.plane_normal() + 1, de_dnb.dot(&t2));
                put(lay.plane_distance(), de_dr);
            }
        }
        Some((res, jac))
    }
}

/// K⁻ᵀ for (α_u, α_v, u0, v0): reach-core's, which maps normalised line
/// coefficients to pixel ones.
#[must_use]
pub fn k_inv_t(k: &[f64; 4]) -> Matrix3<f64> {
    reach_core::camera::Intrinsics::from_array(*k).inverse_transpose()
}
