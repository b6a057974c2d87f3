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

use super::excitation::ExcitationConfig;
use super::model::{
    Face, Information, Pose, Step, accumulate, intrinsics_bound, predict, predict_with_jacobian,
    relative_eigenvalues, residual, tangent_basis,
};
use crate::camera::Intrinsics;
use crate::geometry::ImageLine;
use crate::profile::LineFit;
use crate::sheet::LightSheet;
use nalgebra::{Matrix2, Matrix3x2, UnitQuaternion, Vector2, Vector3};
use reach_config::{ConfigError, count_in_range, in_range, in_range_open_low};

/// Lines the refinement needs before it answers (a quarter second of a
/// two-sheet head at 1 kHz).
const REFINED_LINES: f64 = 500.0;

/// Lines kept (all sheets together).
pub const CAPACITY: usize = 256;
/// Starting hypotheses: 3 focal scales × (the nominal principal point and
/// four shifts of it).
pub const HYPOTHESES: usize = 15;

/// Tuning of the self-calibration (`servo.ekf`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EkfConfig {
    /// Prior std of each intrinsic around the nominal value, as a fraction
    /// of the focal length: weak, it only keeps a direction the data do not
    /// fix yet from running away.
    pub prior_fraction: f64,
    /// The hypotheses' focal lengths: nominal × (1 + g)^{−1, 0, 1}.
    pub grid_focal_fraction: f64,
    /// The hypotheses' principal-point shifts: ± g × focal length in u0 and v0.
    pub grid_centre_fraction: f64,
    /// Iterations of each hypothesis solving for the face alone first.
    pub face_iterations: usize,
    /// No solve before this many stored lines.
    pub min_measurements: u64,
    /// Huber threshold on a line's normalised residual (near convergence only).
    pub huber_k: f64,
    /// A solution whose weighted residuals exceed this χ² per degree of
    /// freedom is inconsistent with the noise and refused.
    pub max_chi2_per_dof: f64,
    /// Acquisition ends once every intrinsic's Cramér–Rao bound is below
    /// this fraction of its value ...
    pub converged_fraction: f64,
    /// ... and is declared not identifiable after this long without, seconds.
    pub max_acquire_s: f64,
    /// The designed excitation.
    pub excitation: ExcitationConfig,
}

impl EkfConfig {
    /// Checks every key under `key` (e.g. `servo.ekf`).
    pub fn validate(&self, key: &str) -> Result<(), ConfigError> {
        let e = self;
        in_range_open_low(
            &format!("{key}.prior_fraction"),
            e.prior_fraction,
            0.0,
            10.0,
        )?;
        in_range(
            &format!("{key}.grid_focal_fraction"),
            e.grid_focal_fraction,
            0.0,
            1.0,
        )?;
        in_range(
            &format!("{key}.grid_centre_fraction"),
            e.grid_centre_fraction,
            0.0,
            1.0,
        )?;
        count_in_range(&format!("{key}.face_iterations"), e.face_iterations, 0, 20)?;
        count_in_range(
            &format!("{key}.min_measurements"),
            e.min_measurements as usize,
            8,
            CAPACITY,
        )?;
        in_range_open_low(&format!("{key}.huber_k"), e.huber_k, 0.0, 100.0)?;
        in_range_open_low(
            &format!("{key}.max_chi2_per_dof"),
            e.max_chi2_per_dof,
            0.0,
            1e6,
        )?;
        in_range_open_low(
            &format!("{key}.converged_fraction"),
            e.converged_fraction,
            0.0,
            1.0,
        )?;
        in_range_open_low(
            &format!("{key}.max_acquire_s"),
            e.max_acquire_s,
            0.0,
            3600.0,
        )?;
        e.excitation.validate(&format!("{key}.excitation"))
    }
}

impl Default for EkfConfig {
    fn default() -> Self {
        Self {
            prior_fraction: 0.5,
            grid_focal_fraction: 0.3,
            grid_centre_fraction: 0.15,
            face_iterations: 3,
            min_measurements: 32,
            huber_k: 3.0,
            max_chi2_per_dof: 4.0,
            converged_fraction: 1e-3,
            max_acquire_s: 20.0,
            excitation: ExcitationConfig::default(),
        }
    }
}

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

/// Every sample since the best hypothesis settled, linearised there: the
/// stored subset finds the basin, this keeps all the information (the
/// problem is linear to second order within the few tenths of a percent
/// around a settled estimate; it is relinearised when the step grows).
#[derive(Debug, Clone, Copy)]
struct Refinement {
    /// The point it is linearised at.
    k: Intrinsics,
    face: Face,
    basis: Matrix3x2<f64>,
    h: Information,
    g: Step,
    cost: f64,
    lines: f64,
}

/// The refinement's solution: σ̂, the face, its bound and χ² per dof.
#[derive(Debug, Clone, Copy)]
struct Refined {
    k: Intrinsics,
    face: Face,
    bound: [f64; 4],
    chi2_per_dof: f64,
    /// The step from the linearisation point, relative, worst intrinsic.
    step: f64,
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

    /// Adds one line to the refinement's normal equations (Huber-weighted).
    fn refine_with(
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
    fn refined(&self) -> Option<Refined> {
        let r = self
            .refinement
            .as_ref()
            .filter(|r| r.lines >= REFINED_LINES)?;
        let cov = super::model::covariance(&r.h)?;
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
    fn start_refinement(&mut self, k: Intrinsics, face: Face) {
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

    /// Moves the refinement's linearisation point to its solution without
    /// discarding anything: in the linear model g becomes g − H δ and the
    /// cost c − 2 gᵀδ + δᵀHδ; samples from now on are linearised at the new
    /// point. The tangent basis stays (the normal moved by milliradians).
    fn relinearise(&mut self, x: &Refined) {
        let Some(r) = self.refinement.as_mut() else {
            return;
        };
        let Some(cov) = super::model::covariance(&r.h) else {
            return;
        };
        let delta = cov * r.g;
        r.cost =
            (r.cost - 2.0 * r.g.dot(&delta) + (delta.transpose() * r.h * delta)[(0, 0)]).max(0.0);
        r.g -= r.h * delta;
        r.k = x.k;
        r.face = x.face;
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

    /// Lines in the refinement (every sample's since the best settled).
    #[must_use]
    pub fn refined_lines(&self) -> f64 {
        self.refinement.map_or(0.0, |r| r.lines)
    }

    /// The best hypothesis's σ on the stored subset, its subset bound
    /// (relative) and the subset's stride: for diagnostics.
    #[must_use]
    pub fn subset_estimate(&self) -> (Intrinsics, [f64; 4], u64) {
        let h = self.best_or_seed();
        (h.k, intrinsics_bound(&h.info, &h.k), self.stride)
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
mod tests {
    use super::*;
    use crate::profile::LineFit;

    #[allow(clippy::unnecessary_wraps)]
    fn fit(line: ImageLine, cov: Matrix2<f64>) -> Option<LineFit> {
        Some(LineFit {
            line,
            covariance: cov,
            inliers: 100,
            rms_px: 0.1,
            first: 0,
            last: 0,
        })
    }

    /// The true intrinsics and a two-sheet (cross-hair) head.
    fn cross_hair_rig() -> (Intrinsics, [LightSheet; 2]) {
        (
            Intrinsics {
                alpha_u: 600.0,
                alpha_v: 590.0,
                u0: 322.0,
                v0: 238.0,
            },
            [
                LightSheet::crossing_axis(0.05, 0.3, false),
                LightSheet::crossing_axis(0.05, 0.3, true),
            ],
        )
    }

    /// Noise-free lines from a tilting, rolling camera: every start of the
    /// grid region converges to the truth and the verdict comes by the bound.
    #[test]
    fn the_multi_start_solver_recovers_thirty_percent_wrong_intrinsics() {
        let (truth, sheets) = cross_hair_rig();
        let nominal = Intrinsics {
            alpha_u: 420.0,
            alpha_v: 770.0,
            u0: 225.0,
            v0: 310.0,
        };
        let face = Face {
            normal: Vector3::new(0.2, -0.1, 1.0).normalize(),
            offset: 0.25,
        };
        let seed = Face {
            normal: Vector3::new(0.1, 0.0, 1.0).normalize(),
            offset: 0.3,
        };
        let mut cal = SelfCalibration::new(EkfConfig::default(), &nominal, seed);
        let cov = Matrix2::new(1e-8, 0.0, 0.0, 1e-3);
        let mut identified_at = None;
        for k in 0..6000 {
            let t = f64::from(k) * 1e-3;
            let pose = Pose {
                orientation: UnitQuaternion::from_scaled_axis(Vector3::new(
                    0.1 * (1.3 * t).sin(),
                    -0.1 * (0.7 * t).sin(),
                    0.2 * t.sin(),
                )),
                centre: Vector3::zeros(),
            };
            let fits: [Option<LineFit>; 2] = core::array::from_fn(|s| {
                let l = predict(&truth, &face, &sheets[s], &pose).unwrap();
                fit(l, cov)
            });
            cal.add_sample(&pose, &sheets, &fits);
            cal.iterate();
            if cal.judge(t) == Verdict::Identified {
                identified_at = Some(t);
                break;
            }
        }
        let est = cal.intrinsics().to_array();
        println!(
            "σ̂ {est:?} at {identified_at:?} s, bound {:?}, χ²/dof {:.3e}, live {}, eig {:?}",
            cal.bound(),
            cal.chi2_per_dof(),
            cal.live_hypotheses(),
            cal.eigenvalues()
        );
        assert!(identified_at.is_some(), "identified by the bound");
        for (e, t) in est.iter().zip(truth.to_array()) {
            assert!((e - t).abs() / t < 1e-3, "σ̂ {est:?} vs {truth:?}");
        }
        assert!(cal.face().normal.angle(&face.normal) < 1e-3);
    }

    /// Box–Muller on a small LCG: a deterministic normal deviate for tests.
    fn gauss(state: &mut u64) -> f64 {
        let mut uniform = || {
            *state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((*state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        let (a, b) = (uniform(), uniform());
        (-2.0 * a.ln()).sqrt() * (2.0 * core::f64::consts::PI * b).cos()
    }

    #[test]
    fn with_noise_the_error_is_within_a_few_bounds() {
        let (truth, sheets) = cross_hair_rig();
        let nominal = Intrinsics {
            alpha_u: 780.0,
            alpha_v: 420.0,
            u0: 225.0,
            v0: 310.0,
        };
        let face = Face {
            normal: Vector3::new(0.2, -0.1, 1.0).normalize(),
            offset: 0.45,
        };
        let seed_face = Face {
            normal: Vector3::new(0.1, 0.0, 1.0).normalize(),
            offset: 0.5,
        };
        let (st, sr) = (1e-4_f64, 0.05_f64);
        let cov = Matrix2::new(st * st, 0.0, 0.0, sr * sr);
        let mut worst_ratio: f64 = 0.0;
        for run in 0..4u64 {
            let mut rng = 0x1234_5678 ^ run;
            let mut cal = SelfCalibration::new(EkfConfig::default(), &nominal, seed_face);
            let mut verdict = None;
            for k in 0..8000 {
                let t = f64::from(k) * 1e-3;
                let p = 2.0 * core::f64::consts::PI * 0.25 * t;
                let pose = Pose {
                    orientation: UnitQuaternion::from_scaled_axis(Vector3::new(
                        0.14 * (1.3 * p).sin(),
                        0.14 * (0.7 * p).sin(),
                        0.35 * p.sin(),
                    )),
                    centre: Vector3::zeros(),
                };
                let fits: [Option<LineFit>; 2] = core::array::from_fn(|s| {
                    let mut l = predict(&truth, &face, &sheets[s], &pose).unwrap();
                    l.theta += st * gauss(&mut rng);
                    l.rho += sr * gauss(&mut rng);
                    fit(l, cov)
                });
                cal.add_sample(&pose, &sheets, &fits);
                cal.iterate();
                if cal.judge(t) != Verdict::Collecting {
                    verdict = Some((cal.verdict(), t));
                    break;
                }
            }
            let est = cal.intrinsics().to_array();
            let bound = cal.bound();
            let ratio = (0..4)
                .map(|i| ((est[i] - truth.to_array()[i]) / truth.to_array()[i]).abs() / bound[i])
                .fold(0.0, f64::max);
            println!("run {run}: {verdict:?} σ̂ {est:?} bound {bound:?} error/bound {ratio:.2}");
            assert_eq!(verdict.map(|v| v.0), Some(Verdict::Identified));
            worst_ratio = worst_ratio.max(ratio);
        }
        assert!(worst_ratio < 4.0, "error {worst_ratio:.1} bounds");
    }

    #[test]
    fn a_pure_roll_is_declared_not_identifiable() {
        let truth = Intrinsics {
            alpha_u: 600.0,
            alpha_v: 600.0,
            u0: 320.0,
            v0: 240.0,
        };
        let sheets = [LightSheet::crossing_axis(0.05, 0.3, false)];
        let face = Face {
            normal: Vector3::new(0.2, -0.1, 1.0).normalize(),
            offset: 0.25,
        };
        let nominal = Intrinsics {
            alpha_u: 500.0,
            alpha_v: 500.0,
            ..truth
        };
        let config = EkfConfig {
            max_acquire_s: 2.0,
            ..EkfConfig::default()
        };
        let mut cal = SelfCalibration::new(config, &nominal, face);
        let cov = Matrix2::new(1e-8, 0.0, 0.0, 1e-3);
        let mut verdict = Verdict::Collecting;
        for k in 0..2500 {
            let t = f64::from(k) * 1e-3;
            let pose = Pose {
                orientation: UnitQuaternion::from_scaled_axis(Vector3::new(
                    0.0,
                    0.0,
                    0.3 * t.sin(),
                )),
                centre: Vector3::zeros(),
            };
            let l = predict(&truth, &face, &sheets[0], &pose).unwrap();
            cal.add_sample(&pose, &sheets, &[fit(l, cov)]);
            cal.iterate();
            verdict = cal.judge(t);
            if verdict != Verdict::Collecting {
                break;
            }
        }
        println!("bound {:?}", cal.bound());
        assert_eq!(verdict, Verdict::NotIdentifiable);
        assert!(cal.bound().iter().any(|b| *b > 0.01));
    }

    #[test]
    fn the_buffer_spans_the_whole_acquisition_and_counts_every_sample() {
        let nominal = Intrinsics {
            alpha_u: 600.0,
            alpha_v: 600.0,
            u0: 320.0,
            v0: 240.0,
        };
        let face = Face {
            normal: Vector3::z(),
            offset: 0.3,
        };
        let mut cal = SelfCalibration::new(EkfConfig::default(), &nominal, face);
        let sheets = [LightSheet::crossing_axis(0.05, 0.3, false)];
        let line = ImageLine {
            theta: 0.1,
            rho: 300.0,
        };
        let pose = Pose {
            orientation: UnitQuaternion::identity(),
            centre: Vector3::zeros(),
        };
        for _ in 0..5000 {
            cal.add_sample(
                &pose,
                &sheets,
                &[fit(line, Matrix2::new(1e-6, 0.0, 0.0, 1e-2))],
            );
        }
        let (samples, held) = cal.samples();
        assert_eq!(samples, 5000);
        assert!(held <= CAPACITY && held > CAPACITY / 4);
        assert!((cal.total_count - 5000.0).abs() <= cal.stride as f64);
        assert!(cal.lines[held - 1].tick > 4900);
    }
}
