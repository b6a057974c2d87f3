//! The refinement: every sample since the best hypothesis settled,
//! linearised there, in normal equations whose solution is σ̂ and whose
//! inverse is the Cramér–Rao bound.

use super::{REFINED_LINES, SelfCalibration};
use crate::camera::Intrinsics;
use crate::geometry::ImageLine;
use crate::intrinsics::model::{
    Face, Information, Pose, Step, accumulate, covariance, intrinsics_bound, predict_with_jacobian,
    residual, tangent_basis,
};
use crate::sheet::LightSheet;
use nalgebra::{Matrix2, Matrix3x2, Vector2};

/// Every sample since the best hypothesis settled, linearised there: the
/// stored subset finds the basin, this keeps all the information (the
/// problem is linear to second order within the few tenths of a percent
/// around a settled estimate; it is relinearised when the step grows).
#[derive(Debug, Clone, Copy)]
pub(super) struct Refinement {
    /// The point it is linearised at.
    pub(super) k: Intrinsics,
    pub(super) face: Face,
    pub(super) basis: Matrix3x2<f64>,
    pub(super) h: Information,
    pub(super) g: Step,
    pub(super) cost: f64,
    pub(super) lines: f64,
}

/// The refinement's solution: σ̂, the face, its bound and χ² per dof.
#[derive(Debug, Clone, Copy)]
pub(super) struct Refined {
    pub(super) k: Intrinsics,
    pub(super) face: Face,
    pub(super) bound: [f64; 4],
    pub(super) chi2_per_dof: f64,
    /// The step from the linearisation point, relative, worst intrinsic.
    pub(super) step: f64,
}

impl SelfCalibration {
    /// Adds one line to the refinement's normal equations (Huber-weighted).
    pub(super) fn refine_with(
        &mut self,
        pose: &Pose,
        sheet: &LightSheet,
        line: &ImageLine,
        weight: &Matrix2<f64>,
    ) {
        let hk = self.config.huber_k;
        let Some(r) = self.refinement.as_mut() else {
            return;
        };
        let Some((predicted, row)) = predict_with_jacobian(&r.k, &r.face, &r.basis, sheet, pose)
        else {
            return;
        };
        let res = residual(line, &predicted);
        let e2 = (res.transpose() * weight * res)[(0, 0)].max(0.0);
        let (w, cost) = if e2 > hk * hk {
            let e = e2.sqrt();
            (hk / e, 2.0 * hk * e - hk * hk)
        } else {
            (1.0, e2)
        };
        accumulate(&mut r.h, &row, weight, w);
        r.g += row.transpose() * (weight * w) * res;
        r.cost += cost;
        r.lines += 1.0;
    }

    /// The refinement's current solution, once its information is positive definite.
    pub(super) fn refined(&self) -> Option<Refined> {
        let r = self
            .refinement
            .as_ref()
            .filter(|r| r.lines >= REFINED_LINES)?;
        let cov = covariance(&r.h)?;
        let step = cov * r.g;
        let x = r.k.to_array();
        let k = Intrinsics::from_array(core::array::from_fn(|i| x[i] + step[i]));
        let face = r
            .face
            .retract(&r.basis, Vector2::new(step[4], step[5]), step[6]);
        let dof = (2.0 * r.lines - 7.0).max(1.0);
        Some(Refined {
            k,
            face,
            bound: intrinsics_bound(&r.h, &k),
            chi2_per_dof: (r.cost - step.dot(&r.g)).max(0.0) / dof,
            step: (0..4).fold(0.0, |m, i| f64::max(m, (step[i] / x[i]).abs())),
        })
    }

    /// Starts (or restarts) the refinement at (k, face).
    pub(super) fn start_refinement(&mut self, k: Intrinsics, face: Face) {
        self.refinement = Some(Refinement {
            k,
            face,
            basis: tangent_basis(&face.normal),
            h: Information::zeros(),
            g: Step::zeros(),
            cost: 0.0,
            lines: 0.0,
        });
    }

    /// Moves the refinement's linearisation point to its solution without
    /// discarding anything: in the linear model g becomes g − H δ and the
    /// cost c − 2 gᵀδ + δᵀHδ; samples from now on are linearised at the new
    /// point. The tangent basis stays (the normal moved by milliradians).
    pub(super) fn relinearise(&mut self, x: &Refined) {
        let Some(r) = self.refinement.as_mut() else {
            return;
        };
        let Some(cov) = covariance(&r.h) else {
            return;
        };
        let delta = cov * r.g;
        r.cost =
            (r.cost - 2.0 * r.g.dot(&delta) + (delta.transpose() * r.h * delta)[(0, 0)]).max(0.0);
        r.g -= r.h * delta;
        r.k = x.k;
        r.face = x.face;
    }
}
