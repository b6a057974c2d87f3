//! Self-calibration of σ with the face (method.md §6.2), identifiability
//! first.
//!
//! - **A subset to find the basin, every sample for the answer.** Lines are
//!   stored in a fixed buffer of [`CAPACITY`]; when it fills, every other
//!   stored sample is dropped and the survivors count twice, so the buffer
//!   spans the whole acquisition with its weight balanced over time. That
//!   is enough to find the minimum, not to know it well: a kept sample's
//!   noise is still one sample's. So once the best hypothesis has settled,
//!   every sample from then on is linearised there and accumulated into
//!   normal equations (a refinement): its solution is σ̂, and its inverse
//!   is the honest Cramér–Rao bound. When its solution moves beyond twice
//!   its bound (and 0.1 %) from where it was linearised, that point was poor
//!   and it starts over from the solution; smaller moves shift the
//!   linearisation point, keeping what it holds. Weights are the inverse of each fit's full 2×2 (θ, ρ)
//!   covariance, correlation kept.
//! - **Several starts.** A grid of hypotheses over the focal lengths and the
//!   principal point around the nominal values; each is first solved for
//!   the face alone, then for all seven unknowns, by Levenberg–Marquardt
//!   with the analytic Jacobian ([`super::model`]). One iteration of one
//!   hypothesis per sample, so the work per control tick is bounded (two
//!   passes over the buffer) and the result a pure function of the inputs.
//! - **Robust only near the end.** A Huber loss on each line's normalised
//!   residual switches on once the best hypothesis has settled: from 30 %
//!   off every residual is "large" and a robust loss would discard the data
//!   that fix the estimate.
//! - **Accepted by the bound, not a timer.** The refinement is taken once
//!   the best hypothesis has settled, its Cramér–Rao bound puts every intrinsic within
//!   `converged_fraction`, its residuals are consistent with the noise
//!   (χ² per degree of freedom, also evaluated exactly on the subset), it
//!   agrees with the best hypothesis's own solution within three standard
//!   deviations of their difference, and no other hypothesis explains the
//!   data as well with a different σ. At `max_acquire_s` without that, the
//!   verdict is [`Verdict::NotIdentifiable`] and the servo does not servo on
//!   a guess.

use super::model::{
    Face, Information, Pose, Step, accumulate, intrinsics_bound, predict, predict_with_jacobian,
    relative_eigenvalues, residual, tangent_basis,
};
use crate::camera::Intrinsics;
use crate::geometry::ImageLine;
use crate::profile::LineFit;
use crate::sheet::LightSheet;
use nalgebra::{Matrix2, UnitQuaternion, Vector2, Vector3};

mod config;
mod refinement;
pub use config::EkfConfig;
use refinement::{Refined, Refinement};

/// Lines the refinement needs before it answers (a quarter second of a
/// two-sheet head at 1 kHz).
const REFINED_LINES: f64 = 500.0;

/// Lines kept (all sheets together).
pub const CAPACITY: usize = 256;
/// Starting hypotheses: 3 focal scales × (the nominal principal point and
/// four shifts of it).
pub const HYPOTHESES: usize = 15;

/// What the self-calibration concludes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Still acquiring: σ not yet known to the tolerance.
    Collecting,
    /// σ̂ accepted (bound, residuals and uniqueness all hold).
    Identified,
    /// `max_acquire_s` passed without: the servo must not servo on a guess.
    NotIdentifiable,
}

#[derive(Debug, Clone, Copy)]
struct Line {
    pose: Pose,
    sheet: LightSheet,
    measured: ImageLine,
    weight: Matrix2<f64>,
    /// Samples this stored line stands for.
    count: f64,
    /// The sample index it was taken at.
    tick: u64,
}

const EMPTY: Line = Line {
    pose: Pose {
        orientation: UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(1.0, 0.0, 0.0, 0.0)),
        centre: Vector3::new(0.0, 0.0, 0.0),
    },
    sheet: LightSheet {
        normal: Vector3::new(0.0, 0.0, 1.0),
        z0: 1.0,
    },
    measured: ImageLine {
        theta: 0.0,
        rho: 0.0,
    },
    weight: Matrix2::new(0.0, 0.0, 0.0, 0.0),
    count: 0.0,
    tick: 0,
};

/// W = Σ⁻¹ of a fit's (θ, ρ) covariance, symmetrised; `None` unless
/// positive definite.
fn weight_of(c: &Matrix2<f64>) -> Option<Matrix2<f64>> {
    let (a, b, d) = (c[(0, 0)], 0.5 * (c[(0, 1)] + c[(1, 0)]), c[(1, 1)]);
    let det = a * d - b * b;
    (a > 0.0 && det > 0.0 && det.is_finite())
        .then(|| Matrix2::new(d / det, -b / det, -b / det, a / det))
}

/// One starting hypothesis and where Levenberg–Marquardt has taken it.
#[derive(Debug, Clone, Copy)]
struct Hypothesis {
    k: Intrinsics,
    face: Face,
    lambda: f64,
    /// Weighted cost per degree of freedom at (k, face), data only.
    chi2_per_dof: f64,
    iterations: u32,
    settled: bool,
    live: bool,
    /// The data's information at (k, face).
    info: Information,
}

/// The accumulated normal equations of one pass.
struct Pass {
    h: Information,
    g: Step,
    cost: f64,
}

/// The multi-start self-calibration. Fixed size: no allocation after `new`.
#[derive(Debug, Clone)]
pub struct SelfCalibration {
    config: EkfConfig,
    nominal: Intrinsics,
    prior_info: [f64; 4],
    lines: [Line; CAPACITY],
    len: usize,
    stride: u64,
    samples: u64,
    total_count: f64,
    hypotheses: [Hypothesis; HYPOTHESES],
    next: usize,
    turn: bool,
    best: Option<usize>,
    robust: bool,
    refinement: Option<Refinement>,
    verdict: Verdict,
    /// Lines refused (a covariance that is not positive definite).
    pub refused: u64,
}

impl SelfCalibration {
    /// Starts from the nominal intrinsics and a first face estimate (world
    /// frame, seen through the nominal intrinsics).
    #[must_use]
    pub fn new(config: EkfConfig, nominal: &Intrinsics, face: Face) -> Self {
        let f = 0.5 * (nominal.alpha_u + nominal.alpha_v);
        let prior = 1.0 / (config.prior_fraction * f).powi(2);
        let seed = Hypothesis {
            k: *nominal,
            face,
            lambda: 1e-3,
            chi2_per_dof: f64::INFINITY,
            iterations: 0,
            settled: false,
            live: true,
            info: Information::zeros(),
        };
        let (g, c) = (config.grid_focal_fraction, config.grid_centre_fraction * f);
        let shifts = [(0.0, 0.0), (c, c), (c, -c), (-c, c), (-c, -c)];
        let scales = [1.0, 1.0 / (1.0 + g), 1.0 + g];
        let hypotheses = core::array::from_fn(|i| {
            let (scale, (du, dv)) = (scales[i / shifts.len()], shifts[i % shifts.len()]);
            Hypothesis {
                k: Intrinsics {
                    alpha_u: nominal.alpha_u * scale,
                    alpha_v: nominal.alpha_v * scale,
                    u0: nominal.u0 + du,
                    v0: nominal.v0 + dv,
                },
                // A grid of one point when both fractions are zero.
                live: i == 0 || g > 0.0 || c > 0.0,
                ..seed
            }
        });
        Self {
            config,
            nominal: *nominal,
            prior_info: [prior; 4],
            // Inline, not boxed: the servo allocates nothing after
            // construction, and this is built when acquisition starts.
            #[allow(clippy::large_stack_arrays)]
            lines: [EMPTY; CAPACITY],
            len: 0,
            stride: 1,
            samples: 0,
            total_count: 0.0,
            hypotheses,
            next: 0,
            turn: false,
            best: None,
            robust: false,
            refinement: None,
            verdict: Verdict::Collecting,
            refused: 0,
        }
    }

    /// Adds one sample: each sheet's fitted pixel line at the camera pose.
    pub fn add_sample(&mut self, pose: &Pose, sheets: &[LightSheet], fits: &[Option<LineFit>]) {
        let take = self.samples.is_multiple_of(self.stride);
        let tick = self.samples;
        self.samples += 1;
        if self.verdict == Verdict::NotIdentifiable {
            return;
        }
        // Once identified only the refinement goes on (servoing moves the
        // camera too: σ̂ keeps improving at no risk, the basin is settled).
        let take = take && self.verdict == Verdict::Collecting;
        for (sheet, fit) in sheets.iter().zip(fits) {
            let Some(fit) = fit else { continue };
            let Some(weight) = weight_of(&fit.covariance) else {
                self.refused += 1;
                continue;
            };
            self.refine_with(pose, sheet, &fit.line, &weight);
            if !take {
                continue;
            }
            if self.len == CAPACITY {
                self.compact();
                if !tick.is_multiple_of(self.stride) {
                    continue;
                }
            }
            self.lines[self.len] = Line {
                pose: *pose,
                sheet: *sheet,
                measured: fit.line,
                weight,
                count: self.stride as f64,
                tick,
            };
            self.len += 1;
            self.total_count += self.stride as f64;
        }
    }

    /// Keeps every other stored sample, each now standing for twice as many.
    fn compact(&mut self) {
        let stride = 2 * self.stride;
        let mut kept = 0;
        self.total_count = 0.0;
        for i in 0..self.len {
            let mut l = self.lines[i];
            if l.tick.is_multiple_of(stride) {
                l.count *= 2.0;
                self.total_count += l.count;
                self.lines[kept] = l;
                kept += 1;
            }
        }
        self.len = kept;
        self.stride = stride;
    }

    /// One pass over the stored lines at (k, face): normal equations (when
    /// `jacobian`) and the data's cost; `None` where a line has no image.
    fn pass(&self, k: &Intrinsics, face: &Face, jacobian: bool) -> Option<Pass> {
        let basis = tangent_basis(&face.normal);
        let mut p = Pass {
            h: Information::zeros(),
            g: Step::zeros(),
            cost: 0.0,
        };
        for l in &self.lines[..self.len] {
            let (predicted, row) = if jacobian {
                let (line, row) = predict_with_jacobian(k, face, &basis, &l.sheet, &l.pose)?;
                (line, Some(row))
            } else {
                (predict(k, face, &l.sheet, &l.pose)?, None)
            };
            let r = residual(&l.measured, &predicted);
            let e2 = (r.transpose() * l.weight * r)[(0, 0)].max(0.0);
            let hk = self.config.huber_k;
            let (w, cost) = if self.robust && e2 > hk * hk {
                let e = e2.sqrt();
                (hk / e, 2.0 * hk * e - hk * hk)
            } else {
                (1.0, e2)
            };
            p.cost += l.count * cost;
            if let Some(row) = row {
                accumulate(&mut p.h, &row, &l.weight, l.count * w);
                p.g += row.transpose() * (l.weight * (l.count * w)) * r;
            }
        }
        Some(p)
    }

    fn prior_cost(&self, k: &Intrinsics) -> f64 {
        let (x, n) = (k.to_array(), self.nominal.to_array());
        (0..4)
            .map(|i| self.prior_info[i] * (x[i] - n[i]).powi(2))
            .sum()
    }

    fn dof(&self) -> f64 {
        (2.0 * self.total_count - 7.0).max(1.0)
    }

    /// One Levenberg–Marquardt iteration of the next live hypothesis, then
    /// the verdict's bookkeeping. Two passes over at most [`CAPACITY`] lines.
    pub fn iterate(&mut self) {
        if self.verdict == Verdict::Identified {
            if let Some(x) = self.refined()
                && x.step > 2e-4
            {
                self.relinearise(&x);
            }
            return;
        }
        if self.verdict != Verdict::Collecting || (self.len as u64) < self.config.min_measurements {
            return;
        }
        // Every other iteration goes to the best so far, the rest round-robin.
        self.turn = !self.turn;
        let best = self.best.filter(|_| self.turn);
        let Some(i) = best.or_else(|| {
            (0..HYPOTHESES)
                .map(|j| (self.next + j) % HYPOTHESES)
                .find(|&j| self.hypotheses[j].live)
        }) else {
            return;
        };
        if best.is_none() {
            self.next = (i + 1) % HYPOTHESES;
        }
        self.iterate_hypothesis(i);
        self.choose_best();
        self.steer_refinement();
    }

    /// Starts the refinement once the best hypothesis has settled; keeps
    /// it, relinearised at its own solution when its step has grown past
    /// 0.2 %, unless its residuals stop being consistent with the noise
    /// while the best's are (it started in the wrong basin): then it starts
    /// over from the best.
    fn steer_refinement(&mut self) {
        let Some(b) = self.best else { return };
        let h = self.hypotheses[b];
        if self.refinement.is_none() {
            // Linearise only near the answer: once even the subset's
            // (optimistic) bound is within ten tolerances.
            let near = intrinsics_bound(&h.info, &h.k)
                .iter()
                .all(|v| *v <= 10.0 * self.config.converged_fraction);
            if self.robust && h.settled && near {
                self.start_refinement(h.k, h.face);
            }
            return;
        }
        let Some(x) = self.refined() else { return };
        let limit = self.config.max_chi2_per_dof;
        if x.chi2_per_dof > limit && h.settled && h.chi2_per_dof <= limit {
            self.start_refinement(h.k, h.face);
        } else if x.step > f64::max(1e-3, 2.0 * x.bound.iter().fold(0.0, |m, b| f64::max(m, *b))) {
            // The solution has moved well beyond what the data's noise
            // allows from where the lines were linearised: the point was
            // poor, and lines linearised there would bias the answer. Start
            // over (early, little is lost) from the best hypothesis, which
            // the exact model solved on the subset.
            self.start_refinement(h.k, h.face);
        } else if x.step > 2e-4 {
            self.relinearise(&x);
        }
    }

    fn iterate_hypothesis(&mut self, i: usize) {
        let mut h = self.hypotheses[i];
        let face_only = (h.iterations as usize) < self.config.face_iterations;
        h.iterations += 1;
        let Some(mut pass) = self.pass(&h.k, &h.face, true) else {
            h.live = false;
            self.hypotheses[i] = h;
            return;
        };
        let dof = self.dof();
        h.info = pass.h;
        h.chi2_per_dof = pass.cost / dof;
        let before = pass.cost + self.prior_cost(&h.k);
        let (x, n) = (h.k.to_array(), self.nominal.to_array());
        for j in 0..4 {
            if face_only {
                pass.h.fixed_view_mut::<1, 7>(j, 0).fill(0.0);
                pass.h.fixed_view_mut::<7, 1>(0, j).fill(0.0);
                pass.h[(j, j)] = 1.0;
                pass.g[j] = 0.0;
            } else {
                pass.h[(j, j)] += self.prior_info[j];
                pass.g[j] += self.prior_info[j] * (n[j] - x[j]);
            }
        }
        // Settled when the full Gauss–Newton step would lower the cost by
        // less than 1 (the Newton decrement gᵀH⁻¹g): within a standard
        // deviation of the subset's minimum, which is all the basin search
        // needs (the data keep arriving; the refinement does the rest).
        let decrement = pass
            .h
            .cholesky()
            .map_or(f64::INFINITY, |c| pass.g.dot(&c.solve(&pass.g)));
        let mut damped = pass.h;
        for j in 0..7 {
            damped[(j, j)] *= 1.0 + h.lambda;
        }
        let Some(step) = damped.cholesky().map(|c| c.solve(&pass.g)) else {
            h.lambda = (h.lambda * 10.0).min(1e10);
            self.hypotheses[i] = h;
            return;
        };
        let k = Intrinsics::from_array([
            x[0] + step[0],
            x[1] + step[1],
            x[2] + step[2],
            x[3] + step[3],
        ]);
        let face = h.face.retract(
            &tangent_basis(&h.face.normal),
            Vector2::new(step[4], step[5]),
            step[6],
        );
        let after = self
            .pass(&k, &face, false)
            .map_or(f64::INFINITY, |p| p.cost + self.prior_cost(&k));
        h.settled = !face_only && decrement <= 1.0;
        if after < before {
            h.k = k;
            h.face = face;
            h.lambda = (h.lambda * 0.3).max(1e-9);
            h.chi2_per_dof = (after - self.prior_cost(&k)) / dof;
        } else {
            h.lambda = (h.lambda * 10.0).min(1e10);
        }
        // A settled hypothesis whose residuals are far beyond the noise sits
        // in a wrong basin: stop spending ticks on it.
        let inconsistent = h.settled
            && h.chi2_per_dof > 3.0 * self.config.max_chi2_per_dof
            && h.iterations as usize > self.config.face_iterations + 5;
        if inconsistent && self.hypotheses.iter().filter(|x| x.live).count() > 1 {
            h.live = false;
        }
        self.hypotheses[i] = h;
    }

    /// The live hypothesis with the lowest χ², once past its face-only
    /// iterations; switches the robust loss on once it has settled.
    fn choose_best(&mut self) {
        let ready = self.config.face_iterations as u32 + 1;
        self.best = (0..HYPOTHESES)
            .filter(|&j| self.hypotheses[j].live && self.hypotheses[j].iterations >= ready)
            .min_by(|&a, &b| {
                self.hypotheses[a]
                    .chi2_per_dof
                    .total_cmp(&self.hypotheses[b].chi2_per_dof)
            });
        if let Some(b) = self.best
            && self.hypotheses[b].settled
            && !self.robust
        {
            self.robust = true;
            for h in &mut self.hypotheses {
                h.settled = false;
            }
        }
    }

    /// Whether a hypothesis other than the best explains the data as well
    /// (within a χ² of 9) with intrinsics more than three bounds away.
    fn ambiguous(&self, best: usize, bound: &[f64; 4]) -> bool {
        let b = &self.hypotheses[best];
        let dof = self.dof();
        let bk = b.k.to_array();
        self.hypotheses.iter().enumerate().any(|(j, h)| {
            let close_fit = (h.chi2_per_dof - b.chi2_per_dof) * dof <= 9.0;
            let hk = h.k.to_array();
            let elsewhere = (0..4).any(|i| (hk[i] - bk[i]).abs() > 3.0 * bound[i] * bk[i].abs());
            j != best && h.live && h.settled && close_fit && elsewhere
        })
    }

    /// The verdict after `acquiring_for_s` of acquisition; once Identified or
    /// NotIdentifiable it stays so.
    pub fn judge(&mut self, acquiring_for_s: f64) -> Verdict {
        if self.verdict != Verdict::Collecting {
            return self.verdict;
        }
        if let (Some(b), Some(x)) = (self.best, self.refined()) {
            let h = &self.hypotheses[b];
            let known = x.bound.iter().all(|v| *v <= self.config.converged_fraction);
            let consistent = x.chi2_per_dof <= self.config.max_chi2_per_dof
                && h.chi2_per_dof <= self.config.max_chi2_per_dof;
            let linear = x.step <= 1e-3;
            // The subset's own bound is optimistic (its lines stand for their
            // neighbours); if even it is wide, the direction is not identified
            // and the refinement's narrow bound is an artefact of linearising
            // away from the truth.
            let subset = intrinsics_bound(&h.info, &h.k)
                .iter()
                .all(|v| *v <= 10.0 * self.config.converged_fraction);
            if self.robust
                && h.settled
                && known
                && consistent
                && linear
                && subset
                && !self.ambiguous(b, &x.bound)
                && self.agrees_with_subset(&x)
                && self.explains_subset(&x)
            {
                self.verdict = Verdict::Identified;
                return self.verdict;
            }
        }
        if acquiring_for_s >= self.config.max_acquire_s {
            self.verdict = Verdict::NotIdentifiable;
        }
        self.verdict
    }

    /// Whether the refinement agrees with the best hypothesis (the exact
    /// model on the subset) within three standard deviations of their
    /// difference. The subset's bound is scaled by √stride: each stored line
    /// stands for `stride` samples but carries one sample's noise.
    fn agrees_with_subset(&self, x: &Refined) -> bool {
        let Some(b) = self.best else { return false };
        let h = &self.hypotheses[b];
        let (hk, xk) = (h.k.to_array(), x.k.to_array());
        let subset = intrinsics_bound(&h.info, &h.k);
        let inflate = (self.stride as f64).sqrt();
        (0..4).all(|i| {
            let sd = (inflate * subset[i]).hypot(x.bound[i]) * hk[i].abs();
            (hk[i] - xk[i]).abs() <= 3.0 * sd
        })
    }

    /// Whether the refined solution, evaluated exactly (not in the linear
    /// model), explains the stored lines as well as the noise allows.
    fn explains_subset(&self, x: &Refined) -> bool {
        let robust = self.pass(&x.k, &x.face, false);
        robust.is_some_and(|p| p.cost / self.dof() <= self.config.max_chi2_per_dof)
    }

    /// The verdict so far.
    #[must_use]
    pub const fn verdict(&self) -> Verdict {
        self.verdict
    }

    fn best_or_seed(&self) -> &Hypothesis {
        &self.hypotheses[self.best.unwrap_or(0)]
    }

    /// σ̂: the refinement's once it has one, else the best hypothesis's
    /// (the nominal values before any solve).
    #[must_use]
    pub fn intrinsics(&self) -> Intrinsics {
        self.refined().map_or(self.best_or_seed().k, |x| x.k)
    }

    /// The face estimate, likewise.
    #[must_use]
    pub fn face(&self) -> Face {
        self.refined().map_or(self.best_or_seed().face, |x| x.face)
    }

    /// The Cramér–Rao bound on each intrinsic, as a fraction of its value:
    /// the refinement's (every sample since the best settled), else the
    /// best hypothesis's from its stored subset (∞ before a solve or when
    /// singular). The subset's counts stand for the samples between, so
    /// before the refinement this is optimistic; acceptance uses only the
    /// refinement's.
    #[must_use]
    pub fn bound(&self) -> [f64; 4] {
        if let Some(x) = self.refined() {
            return x.bound;
        }
        self.best.map_or([f64::INFINITY; 4], |b| {
            intrinsics_bound(&self.hypotheses[b].info, &self.hypotheses[b].k)
        })
    }

    /// The bound's one-sigma in pixels (for the status: `intrinsics_std`).
    #[must_use]
    pub fn bound_px(&self) -> [f64; 4] {
        let (b, k) = (self.bound(), self.intrinsics().to_array());
        core::array::from_fn(|i| b[i] * k[i].abs())
    }

    /// Eigenvalues of the information about relative changes at the best
    /// hypothesis (see [`super::model::relative_eigenvalues`]).
    #[must_use]
    pub fn eigenvalues(&self) -> [f64; 7] {
        let h = self.best_or_seed();
        let r = h.face.offset.abs().max(1e-9);
        let info = self.refinement.map_or(h.info, |x| x.h);
        relative_eigenvalues(&info, &h.k, r)
    }

    /// χ² per degree of freedom: the refinement's, else the best hypothesis's.
    #[must_use]
    pub fn chi2_per_dof(&self) -> f64 {
        self.refined()
            .map_or(self.best_or_seed().chi2_per_dof, |x| x.chi2_per_dof)
    }

    /// Whether the best hypothesis has settled once (the face and σ are then
    /// known well enough to design the motion on).
    #[must_use]
    pub const fn settled_once(&self) -> bool {
        self.robust
    }

    /// Hypotheses still being solved.
    #[must_use]
    pub fn live_hypotheses(&self) -> usize {
        self.hypotheses.iter().filter(|h| h.live).count()
    }

    /// Samples offered, and lines held.
    #[must_use]
    pub const fn samples(&self) -> (u64, usize) {
        (self.samples, self.len)
    }
}

#[cfg(test)]
mod tests;
