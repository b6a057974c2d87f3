//! Unknown intrinsics (method.md §6).
//!
//! The measured features are pixel lines L_p = (θ_p, ρ_p); the model works
//! in normalised coordinates, ℓ_p = K(σ)⁻ᵀ ℓ_n. Two estimators of σ:
//!
//! - `paper`: the paper's adaptive law (eq. 38–42), built on η = ∂L_p/∂L_n
//!   and μ = ∂L_p/∂σ derived here from that map (the printed eq. 39–41 are
//!   garbled); the servo solves (ω, σ̇) jointly and integrates σ̂.
//! - `ekf`: an extended Kalman filter over x = (σ, face in the world):
//!   α_u, α_v, u0, v0, the face normal's two angles and its offset. The
//!   robot poses are known, the face is static and the light-sheet
//!   calibration known, so each sample's pixel (θ, ρ) per sheet measures x.
//!   Measurements beyond a χ² gate are rejected and counted.

use crate::camera::Intrinsics;
use crate::geometry::{ImageLine, line_gradient, wrap_angle};
use crate::sheet::LightSheet;
use nalgebra::{Matrix2, Matrix2x4, SMatrix, SVector, UnitQuaternion, Vector2, Vector3};
use reach_config::{ConfigError, count_in_range, in_range, in_range_open_low};

/// ∂ℓ_p/∂σ at fixed ℓ_n, one column per (α_u, α_v, u0, v0).
fn dlp_dsigma(k: &Intrinsics, ln: &Vector3<f64>) -> SMatrix<f64, 3, 4> {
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

/// Tuning of the self-calibration.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EkfConfig {
    /// Prior std of each intrinsic, as a fraction of the focal length.
    pub initial_fraction: f64,
    /// Prior std of the face normal's angles, radians.
    pub initial_angle_rad: f64,
    /// Prior std of the face offset, as a fraction of it.
    pub initial_offset_fraction: f64,
    /// Floor on the measurement std of θ, radians.
    pub min_theta_rad: f64,
    /// Floor on the measurement std of ρ, pixels.
    pub min_rho_px: f64,
    /// χ² gate on each keyframe's 2-dof residual once converged (13.8: 99.9 %).
    pub gate_chi2: f64,
    /// A new keyframe needs this much camera motion, metres ...
    pub keyframe_m: f64,
    /// ... or this much rotation, radians.
    pub keyframe_rad: f64,
    /// Gauss–Newton (Levenberg–Marquardt) iterations per keyframe.
    pub iterations: usize,
    /// The servo keeps acquiring (rolling, v = 0) until every intrinsic's
    /// one-sigma is below this fraction of the focal length ...
    pub converged_fraction: f64,
    /// ... or this long has passed, seconds.
    pub max_acquire_s: f64,
    /// No solve before this many keyframe measurements: with a handful of
    /// near-identical poses the problem is underdetermined and the first
    /// step would jump to the edge of the prior.
    pub min_measurements: u64,
}

impl EkfConfig {
    /// Checks every key under `key` (e.g. `servo.ekfconfig`).
    pub fn validate(&self, key: &str) -> Result<(), ConfigError> {
        let e = self;
        in_range_open_low(
            &format!("{key}.initial_fraction"),
            e.initial_fraction,
            0.0,
            1.0,
        )?;
        in_range_open_low(
            &format!("{key}.initial_angle_rad"),
            e.initial_angle_rad,
            0.0,
            3.0,
        )?;
        in_range_open_low(
            &format!("{key}.initial_offset_fraction"),
            e.initial_offset_fraction,
            0.0,
            10.0,
        )?;
        in_range_open_low(&format!("{key}.min_theta_rad"), e.min_theta_rad, 0.0, 1.0)?;
        in_range_open_low(&format!("{key}.min_rho_px"), e.min_rho_px, 0.0, 1e3)?;
        in_range_open_low(&format!("{key}.gate_chi2"), e.gate_chi2, 0.0, 1e6)?;
        in_range_open_low(&format!("{key}.keyframe_m"), e.keyframe_m, 0.0, 10.0)?;
        in_range_open_low(&format!("{key}.keyframe_rad"), e.keyframe_rad, 0.0, 3.0)?;
        in_range_open_low(
            &format!("{key}.converged_fraction"),
            e.converged_fraction,
            0.0,
            1.0,
        )?;
        in_range(
            &format!("{key}.max_acquire_s"),
            e.max_acquire_s,
            0.0,
            3600.0,
        )?;
        count_in_range(
            &format!("{key}.min_measurements"),
            e.min_measurements as usize,
            1,
            2 * crate::intrinsics::WINDOW,
        )?;
        count_in_range(&format!("{key}.iterations"), e.iterations, 1, 20)?;
        Ok(())
    }
}

impl Default for EkfConfig {
    fn default() -> Self {
        Self {
            initial_fraction: 0.3,
            initial_angle_rad: 0.3,
            initial_offset_fraction: 0.3,
            min_theta_rad: 2e-4,
            min_rho_px: 0.05,
            gate_chi2: 13.8,
            keyframe_m: 0.004,
            keyframe_rad: 0.01,
            iterations: 1,
            converged_fraction: 0.01,
            max_acquire_s: 3.0,
            min_measurements: 24,
        }
    }
}

type State = SVector<f64, 7>;
type Cov = SMatrix<f64, 7, 7>;

/// Keyframes kept in the window.
pub const WINDOW: usize = 64;

#[derive(Debug, Clone, Copy)]
struct Keyframe {
    q: UnitQuaternion<f64>,
    c: Vector3<f64>,
    sheet: LightSheet,
    line: ImageLine,
    weight: Matrix2<f64>,
}

/// Self-calibration of σ together with the face in the world: a
/// sliding-window Gauss–Newton (Levenberg–Marquardt) estimator over the
/// last [`WINDOW`] keyframes, with a weak prior at the nominal values. A
/// single-step EKF linearised at 30 % intrinsics error collapses its
/// covariance before it converges (tried, measured: it locked 25 % off);
/// relinearising the whole window every keyframe does not.
#[derive(Debug, Clone)]
pub struct IntrinsicsEkf {
    config: EkfConfig,
    x: State,
    prior: State,
    prior_info: Cov,
    p: Cov,
    scale: f64,
    frames: [Option<Keyframe>; WINDOW],
    next: usize,
    lambda: f64,
    /// Keyframe measurements the gate rejected.
    pub rejected: u64,
    /// Keyframe measurements used.
    pub used: u64,
    last_pose: Option<(UnitQuaternion<f64>, Vector3<f64>)>,
}

fn normal_of(x: &State) -> Vector3<f64> {
    let (a, b) = (x[4], x[5]);
    Vector3::new(a.sin() * b.cos(), a.sin() * b.sin(), a.cos())
}

impl IntrinsicsEkf {
    /// Starts from nominal intrinsics and a first face estimate (world frame: n_Wᵀ X = d).
    #[must_use]
    pub fn new(
        config: EkfConfig,
        nominal: &Intrinsics,
        face_normal_w: &Vector3<f64>,
        face_offset: f64,
    ) -> Self {
        let n = face_normal_w.normalize();
        let a = n.z.clamp(-1.0, 1.0).acos();
        let b = n.y.atan2(n.x);
        let x = State::from_column_slice(&[
            nominal.alpha_u,
            nominal.alpha_v,
            nominal.u0,
            nominal.v0,
            a,
            b,
            face_offset,
        ]);
        let f = 0.5 * (nominal.alpha_u + nominal.alpha_v);
        let s = config.initial_fraction;
        let mut p = Cov::zeros();
        for i in 0..4 {
            p[(i, i)] = (s * f).powi(2);
        }
        p[(4, 4)] = config.initial_angle_rad.powi(2);
        p[(5, 5)] = (config.initial_angle_rad / a.sin().max(0.1)).powi(2);
        p[(6, 6)] = (config.initial_offset_fraction * face_offset.abs()).powi(2);
        let prior_info = p.try_inverse().unwrap_or_else(Cov::identity);
        Self {
            config,
            x,
            prior: x,
            prior_info,
            p,
            scale: f,
            frames: [None; WINDOW],
            next: 0,
            lambda: 1e-3,
            rejected: 0,
            used: 0,
            last_pose: None,
        }
    }

    /// σ̂.
    #[must_use]
    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics {
            alpha_u: self.x[0],
            alpha_v: self.x[1],
            u0: self.x[2],
            v0: self.x[3],
        }
    }

    /// One-sigma of σ̂.
    #[must_use]
    pub fn intrinsics_std(&self) -> [f64; 4] {
        [
            self.p[(0, 0)].sqrt(),
            self.p[(1, 1)].sqrt(),
            self.p[(2, 2)].sqrt(),
            self.p[(3, 3)].sqrt(),
        ]
    }

    /// Whether every intrinsic's one-sigma is below `converged_fraction` of
    /// the focal length (and enough keyframes are in).
    #[must_use]
    pub fn converged(&self) -> bool {
        self.used >= self.config.min_measurements.max(20)
            && self
                .intrinsics_std()
                .iter()
                .all(|s| *s <= self.config.converged_fraction * self.scale)
    }

    /// The face estimate (n_W, d).
    #[must_use]
    pub fn face(&self) -> (Vector3<f64>, f64) {
        (normal_of(&self.x), self.x[6])
    }

    /// Whether the pose is far enough from the last keyframe to add one.
    pub fn is_keyframe(&mut self, q: &UnitQuaternion<f64>, c: &Vector3<f64>) -> bool {
        let new = self.last_pose.is_none_or(|(kq, kc)| {
            (c - kc).norm() >= self.config.keyframe_m || kq.angle_to(q) >= self.config.keyframe_rad
        });
        if new {
            self.last_pose = Some((*q, *c));
        }
        new
    }

    /// Predicted pixel line of `sheet` at camera pose (q, c) for state x.
    fn predict(
        x: &State,
        sheet: &LightSheet,
        q: &UnitQuaternion<f64>,
        c: &Vector3<f64>,
    ) -> Option<ImageLine> {
        let n_w = normal_of(x);
        let n_c = q.inverse() * n_w;
        let r = x[6] - n_w.dot(c);
        let k = Intrinsics {
            alpha_u: x[0],
            alpha_v: x[1],
            u0: x[2],
            v0: x[3],
        };
        if !k.is_valid() || r <= 0.0 {
            return None;
        }
        let lp = k.line_to_pixel_homogeneous(&sheet.stripe_homogeneous(&n_c, r));
        ImageLine::from_homogeneous(&lp).map(|(l, _)| l)
    }

    fn residual(x: &State, f: &Keyframe) -> Option<Vector2<f64>> {
        let h = Self::predict(x, &f.sheet, &f.q, &f.c)?;
        Some(Vector2::new(
            wrap_angle(f.line.theta - h.theta),
            f.line.rho - h.rho,
        ))
    }

    /// ∂h/∂x by central differences, steps scaled to each state.
    fn jacobian(&self, x: &State, f: &Keyframe) -> Option<SMatrix<f64, 2, 7>> {
        let mut jac = SMatrix::<f64, 2, 7>::zeros();
        for j in 0..7 {
            let step = match j {
                0..=3 => 1e-6 * self.scale,
                4 | 5 => 1e-7,
                _ => 1e-7 * x[6].abs().max(1e-3),
            };
            let (mut xp, mut xm) = (*x, *x);
            xp[j] += step;
            xm[j] -= step;
            let (a, b) = (
                Self::predict(&xp, &f.sheet, &f.q, &f.c)?,
                Self::predict(&xm, &f.sheet, &f.q, &f.c)?,
            );
            jac[(0, j)] = wrap_angle(a.theta - b.theta) / (2.0 * step);
            jac[(1, j)] = (a.rho - b.rho) / (2.0 * step);
        }
        Some(jac)
    }

    /// Total weighted cost of the window plus the prior at x.
    fn cost(&self, x: &State) -> f64 {
        let dp = x - self.prior;
        let mut c = (dp.transpose() * self.prior_info * dp)[(0, 0)];
        for f in self.frames.iter().flatten() {
            match Self::residual(x, f) {
                Some(r) => c += (r.transpose() * f.weight * r)[(0, 0)],
                None => return f64::INFINITY,
            }
        }
        c
    }

    /// Adds one sheet's measured pixel line of a keyframe (call
    /// [`Self::is_keyframe`] first); returns false when the gate refused it.
    pub fn add(
        &mut self,
        sheet: &LightSheet,
        camera_in_world: (&UnitQuaternion<f64>, &Vector3<f64>),
        measured: &ImageLine,
        covariance: &Matrix2<f64>,
    ) -> bool {
        let (q, c) = camera_in_world;
        let mut r = *covariance;
        r[(0, 0)] = r[(0, 0)].max(self.config.min_theta_rad.powi(2));
        r[(1, 1)] = r[(1, 1)].max(self.config.min_rho_px.powi(2));
        r[(0, 1)] = 0.0;
        r[(1, 0)] = 0.0;
        let Some(weight) = r.try_inverse() else {
            return false;
        };
        let frame = Keyframe {
            q: *q,
            c: *c,
            sheet: *sheet,
            line: *measured,
            weight,
        };
        // Gate only once the window is well determined: a χ² test against a
        // wrong early estimate would refuse exactly the data that fixes it.
        if self.used >= WINDOW as u64 {
            let Some(res) = Self::residual(&self.x, &frame) else {
                return false;
            };
            let Some(jac) = self.jacobian(&self.x, &frame) else {
                return false;
            };
            let s = jac * self.p * jac.transpose() + r;
            let d2 = s
                .try_inverse()
                .map_or(f64::INFINITY, |si| (res.transpose() * si * res)[(0, 0)]);
            if !(d2.is_finite() && d2 <= self.config.gate_chi2) {
                self.rejected += 1;
                return false;
            }
        }
        self.frames[self.next] = Some(frame);
        self.next = (self.next + 1) % WINDOW;
        self.used += 1;
        true
    }

    /// Levenberg–Marquardt iterations over the window (`iterations`).
    pub fn solve(&mut self) {
        self.solve_n(self.config.iterations);
    }

    /// `n` Levenberg–Marquardt iterations over the window.
    pub fn solve_n(&mut self, n: usize) {
        if self.used < self.config.min_measurements {
            return;
        }
        for _ in 0..n {
            let mut h = self.prior_info;
            let mut g = self.prior_info * (self.prior - self.x);
            for f in self.frames.iter().flatten() {
                let (Some(r), Some(j)) = (Self::residual(&self.x, f), self.jacobian(&self.x, f))
                else {
                    continue;
                };
                h += j.transpose() * f.weight * j;
                g += j.transpose() * f.weight * r;
            }
            let before = self.cost(&self.x);
            let mut damped = h;
            for i in 0..7 {
                damped[(i, i)] *= 1.0 + self.lambda;
            }
            let Some(step) = damped.cholesky().map(|c| c.solve(&g)) else {
                self.lambda *= 10.0;
                continue;
            };
            let candidate = self.x + step;
            if self.cost(&candidate) < before {
                self.x = candidate;
                self.lambda = (self.lambda * 0.3).max(1e-9);
                if let Some(cov) = h.try_inverse() {
                    self.p = cov;
                }
            } else {
                self.lambda = (self.lambda * 10.0).min(1e6);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
            assert!((lp.theta - at(&k, &line).theta).abs() < 1e-12);
        }
    }

    #[test]
    fn the_ekf_recovers_intrinsics_from_known_motion() {
        let truth = Intrinsics {
            alpha_u: 600.0,
            alpha_v: 590.0,
            u0: 322.0,
            v0: 238.0,
        };
        let nominal = Intrinsics {
            alpha_u: 420.0,
            alpha_v: 770.0,
            u0: 250.0,
            v0: 300.0,
        };
        let sheets = [
            LightSheet::crossing_axis(0.05, 0.3, false),
            LightSheet::crossing_axis(0.05, 0.3, true),
        ];
        let n_w = Vector3::new(0.2, -0.1, 1.0).normalize();
        let d = 0.25;
        let mut ekf = IntrinsicsEkf::new(
            EkfConfig::default(),
            &nominal,
            &Vector3::new(0.1, 0.0, 1.0).normalize(),
            0.3,
        );
        let mut keyframes = 0;
        for k in 0..3000 {
            let t = f64::from(k) * 1e-3;
            let q = UnitQuaternion::from_scaled_axis(Vector3::new(
                0.2 * (1.3 * t).sin(),
                0.25 * (0.9 * t).cos(),
                0.3 * (0.7 * t).sin(),
            ));
            let c = Vector3::new(
                0.02 * (0.5 * t).sin(),
                0.02 * (0.8 * t).cos(),
                -0.3 * (0.4 * t).sin().abs(),
            );
            if !ekf.is_keyframe(&q, &c) {
                continue;
            }
            for s in &sheets {
                let n_c = q.inverse() * n_w;
                let r = d - n_w.dot(&c);
                let line = truth
                    .line_to_pixel(&s.stripe_line(&n_c, r).unwrap())
                    .unwrap();
                let cov = Matrix2::new(1e-8, 0.0, 0.0, 1e-2);
                ekf.add(s, (&q, &c), &line, &cov);
            }
            ekf.solve();
            keyframes += 1;
        }
        let est = ekf.intrinsics().to_array();
        println!(
            "σ̂ {est:?} after {keyframes} keyframes, used {}, rejected {}, std {:?}",
            ekf.used,
            ekf.rejected,
            ekf.intrinsics_std()
        );
        for (e, t) in est.iter().zip(truth.to_array()) {
            assert!((e - t).abs() / t < 0.01, "σ̂ {est:?} vs {truth:?}");
        }
        let (n, off) = ekf.face();
        assert!(n.angle(&n_w) < 0.01 && (off - d).abs() < 0.005);
    }
}
