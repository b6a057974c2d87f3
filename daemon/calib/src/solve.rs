//! The estimate (docs/calibration.md, "Solving" and "Bounds").
//!
//! Levenberg–Marquardt on the residuals of [`crate::model`], from each of
//! several starts; the lowest robust cost wins. Residuals beyond
//! [`Options::huber_px`] are weighed down (Huber), so a few bad segments
//! cannot pull the fit. At the solution the Fisher information
//! `F = Jᵀ W J / σ²` gives each parameter's Cramér–Rao bound; a direction
//! the information does not reach (an eigenvalue of the scaled `F` below
//! [`Options::null_ratio`] of the largest) marks every parameter with a
//! large part in it as not determined, and no value or bound is given for
//! those.

use crate::model::{Observation, State};
use nalgebra::{DMatrix, DVector};

/// Solver settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Options {
    /// One residual's standard deviation, pixels (the segment ends'
    /// distance noise), for the bounds.
    pub noise_px: f64,
    /// Residuals beyond this are weighed by `huber_px / |e|`.
    pub huber_px: f64,
    /// Iterations per start at most.
    pub max_iterations: usize,
    /// A scaled information eigenvalue below this fraction of the largest
    /// is a direction the data do not determine.
    pub null_ratio: f64,
    /// A parameter whose share of such a direction exceeds this is not
    /// determined.
    pub null_share: f64,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            noise_px: 0.05,
            huber_px: 1.0,
            max_iterations: 100,
            null_ratio: 1e-10,
            null_share: 0.1,
        }
    }
}

/// Why no solution.
#[derive(Debug, Clone, PartialEq)]
pub enum SolveError {
    /// Fewer residuals than parameters.
    TooFewObservations {
        /// Residuals.
        rows: usize,
        /// Parameters.
        parameters: usize,
    },
    /// No start gave a prediction for every observation.
    NoStart,
}

impl std::fmt::Display for SolveError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::TooFewObservations { rows, parameters } => write!(
                f,
                "{rows} residuals for {parameters} parameters: too few usable poses"
            ),
            Self::NoStart => write!(
                f,
                "no start predicts every stripe (the camera behind the surface, or a sheet parallel to it)"
            ),
        }
    }
}

impl std::error::Error for SolveError {}

/// The estimate and what the data say of it.
#[derive(Debug, Clone)]
pub struct Solution {
    /// The estimate.
    pub state: State,
    /// The residuals at it, pixels.
    pub residuals: DVector<f64>,
    /// Their RMS, pixels.
    pub rms_px: f64,
    /// Each parameter's Cramér–Rao bound (one sigma, in its increment's
    /// units: radians, metres, pixels), `None` where not determined.
    pub std: Vec<Option<f64>>,
    /// The parameters' names ([`crate::model::Layout::names`]).
    pub names: Vec<String>,
    /// The covariance on the determined subspace (zero rows and columns
    /// for the others).
    pub covariance: DMatrix<f64>,
    /// Which start won, and the iterations it took.
    pub start: usize,
    /// Iterations of the winning start.
    pub iterations: usize,
}

impl Solution {
    /// Names of the parameters the data did not determine.
    #[must_use]
    pub fn undetermined(&self) -> Vec<&str> {
        self.names
            .iter()
            .zip(&self.std)
            .filter(|(_, s)| s.is_none())
            .map(|(n, _)| n.as_str())
            .collect()
    }
}

fn huber_weights(r: &DVector<f64>, c: f64) -> DVector<f64> {
    r.map(|e| if e.abs() <= c { 1.0 } else { c / e.abs() })
}

fn robust_cost(r: &DVector<f64>, c: f64) -> f64 {
    r.iter()
        .map(|e| {
            let a = e.abs();
            if a <= c {
                0.5 * a * a
            } else {
                c * (a - 0.5 * c)
            }
        })
        .sum()
}

/// The Huber-weighted normal equations at residuals `r` with Jacobian `j`:
/// `(Jᵀ W J, Jᵀ W r)`.
fn normal_equations(j: &DMatrix<f64>, r: &DVector<f64>, c: f64) -> (DMatrix<f64>, DVector<f64>) {
    let w = huber_weights(r, c);
    let jw = DMatrix::from_fn(j.nrows(), j.ncols(), |a, b| j[(a, b)] * w[a]);
    (jw.transpose() * j, jw.transpose() * r)
}

/// One start's descent: the state, its robust cost, iterations.
fn descend(start: &State, obs: &[Observation], o: &Options) -> Option<(State, f64, usize)> {
    let mut x = start.clone();
    let mut cost = robust_cost(&x.residuals(obs, false)?.0, o.huber_px);
    let mut mu = 1e-3;
    let mut it = 0;
    while it < o.max_iterations {
        it += 1;
        let (r, j) = x.residuals(obs, true)?;
        let (h, g) = normal_equations(&j?, &r, o.huber_px);
        let mut improved = false;
        for _ in 0..20 {
            let mut hd = h.clone();
            for k in 0..hd.nrows() {
                hd[(k, k)] += mu * h[(k, k)].max(1e-12);
            }
            let Some(step) = hd.cholesky().map(|c| c.solve(&(-&g))) else {
                mu *= 10.0;
                continue;
            };
            let trial = x.retract(&step);
            match trial.residuals(obs, false) {
                Some((rt, _)) if robust_cost(&rt, o.huber_px) < cost => {
                    let new_cost = robust_cost(&rt, o.huber_px);
                    let small =
                        (cost - new_cost) <= 1e-14 * cost.max(1e-300) || step.norm() < 1e-13;
                    x = trial;
                    cost = new_cost;
                    mu = (mu / 3.0).max(1e-12);
                    improved = !small;
                    break;
                }
                _ => mu *= 4.0,
            }
        }
        if !improved {
            break;
        }
    }
    Some((x, cost, it))
}

/// Solves from each of `starts`; the lowest robust cost wins.
///
/// # Errors
/// Too few residuals for the parameters, or no start predicts every
/// observation.
pub fn solve(starts: &[State], obs: &[Observation], o: &Options) -> Result<Solution, SolveError> {
    let parameters = starts.first().map_or(0, |s| s.layout().len());
    let rows = crate::model::ROWS_PER_OBSERVATION * obs.len();
    if rows < parameters {
        return Err(SolveError::TooFewObservations { rows, parameters });
    }
    let best = starts
        .iter()
        .enumerate()
        .filter_map(|(k, s)| descend(s, obs, o).map(|d| (k, d)))
        .min_by(|a, b| a.1.1.total_cmp(&b.1.1))
        .ok_or(SolveError::NoStart)?;
    let (start, (state, _, iterations)) = best;
    let (r, j) = state.residuals(obs, true).ok_or(SolveError::NoStart)?;
    let j = j.ok_or(SolveError::NoStart)?;
    let (h, _) = normal_equations(&j, &r, o.huber_px);
    let info = h / (o.noise_px * o.noise_px);
    let (covariance, determined) = bounded_inverse(&info, o);
    let std = (0..parameters)
        .map(|k| determined[k].then(|| covariance[(k, k)].sqrt()))
        .collect();
    let rms_px = (r.norm_squared() / r.len().max(1) as f64).sqrt();
    Ok(Solution {
        names: state.layout().names(),
        state,
        residuals: r,
        rms_px,
        std,
        covariance,
        start,
        iterations,
    })
}

/// The inverse of the information on the subspace it determines, and
/// which parameters lie outside it.
fn bounded_inverse(info: &DMatrix<f64>, o: &Options) -> (DMatrix<f64>, Vec<bool>) {
    let n = info.nrows();
    // Scale to unit diagonal so that the eigenvalues compare parameters of
    // different units.
    let s = DVector::from_fn(n, |k, _| {
        let d = info[(k, k)];
        if d > 0.0 { 1.0 / d.sqrt() } else { 0.0 }
    });
    let scaled = DMatrix::from_fn(n, n, |a, b| info[(a, b)] * s[a] * s[b]);
    let eig = scaled.symmetric_eigen();
    let largest = eig.eigenvalues.iter().copied().fold(0.0_f64, f64::max);
    let mut determined: Vec<bool> = (0..n).map(|k| s[k] > 0.0).collect();
    let mut inv = DMatrix::zeros(n, n);
    for (k, &lambda) in eig.eigenvalues.iter().enumerate() {
        let v = eig.eigenvectors.column(k);
        if lambda > o.null_ratio * largest {
            inv += v * v.transpose() / lambda;
        } else {
            for p in 0..n {
                if v[p] * v[p] > o.null_share {
                    determined[p] = false;
                }
            }
        }
    }
    let mut cov = DMatrix::from_fn(n, n, |a, b| inv[(a, b)] * s[a] * s[b]);
    for p in 0..n {
        if !determined[p] {
            cov.row_mut(p).fill(0.0);
            cov.column_mut(p).fill(0.0);
        }
    }
    (cov, determined)
}
