//! The face's turning about its own normal, estimated from the lengths of
//! the stripe's chords across it (docs/moving.md, "The turn about the
//! normal"). The normal does not change when the face turns about it, so
//! [`crate::face_motion`] cannot see that turn; the chords can. A chord
//! whose ends lie on two parallel edges `W` apart, at angle `α` from their
//! normal, is `L = W / cos α` long. In the face's plane the edges turn at `Ω`, the
//! face's turning about its normal, and the line at `ψ̇`, which the line's
//! measured direction in the world gives (the camera's own turning and
//! its tilt relative to the face both turn it): `α̇ = Ω − ψ̇`. So
//! `ℓ = ln L` moves at `tan α (Ω − ψ̇) = a − b ψ̇` with `b = tan α` and
//! `a = b Ω`, linear in `(ℓ, a, b)` given the measured `ψ̇`: a linear
//! Kalman filter per sheet, with `a` and `b` slowly varying. `Ω = a / b`.
//!
//! `a` and `b` are told apart only when `ψ̇` is not constant. On a
//! rectangular face with the crossing at its centre, a camera that does
//! not turn about the normal sees `(b, Ω)` and `(−b, −Ω)` alike (the face
//! mirrored about one line): the turn's sign is not in the chords. The
//! servo therefore turns the camera about the normal by a small known
//! dither, about the camera centre: it moves neither the camera centre
//! nor the face in the camera frame, only the lines across the face.
//!
//! Fixed size, no allocation: it runs inside reachd's loop.

use crate::face_motion::Update;
use ipc_types::MAX_SHEETS;
use nalgebra::{Matrix3, Vector3};

/// The estimator's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpinConfig {
    /// One sample's chord length deviation, m.
    pub chord_std_m: f64,
    /// `a`'s random walk (`b Ω` changing: the face's turning changes, or
    /// the angle does), 1/s^(3/2).
    pub rate_walk: f64,
    /// `b`'s random walk, 1/s^(1/2).
    pub slope_walk: f64,
    /// `ℓ`'s, beyond the model (edges not quite parallel, the plane's
    /// error), 1/s^(1/2).
    pub length_walk: f64,
    /// χ²(1) gate on a chord's innovation.
    pub gate_chi2: f64,
    /// Implausible chords in a row that start a sheet's line again (its
    /// ends moved to other edges).
    pub reset_after: u32,
    /// A sheet not measured this long starts again, s.
    pub max_gap_s: f64,
    /// A sheet's `Ω` is used once its `b` is this many deviations from 0.
    pub slope_sigmas: f64,
    /// `Ω` is reported once its deviation is below this, rad/s.
    pub settled_std_rad_s: f64,
}

impl Default for SpinConfig {
    fn default() -> Self {
        Self {
            chord_std_m: 0.0004,
            rate_walk: 0.0005,
            slope_walk: 0.02,
            length_walk: 0.0002,
            // χ²(1) exceeds 16 with probability 6·10⁻⁵.
            gate_chi2: 16.0,
            reset_after: 5,
            max_gap_s: 0.1,
            slope_sigmas: 4.0,
            settled_std_rad_s: 0.01,
        }
    }
}

/// `b`'s prior deviation (`tan 30°`).
const SLOPE_PRIOR_STD: f64 = 0.58;
/// `a`'s: `b` times a turning of 0.2 rad/s.
const RATE_PRIOR_STD: f64 = 0.58 * 0.2;

/// The estimate of the face's turning about its normal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpinEstimate {
    /// `Ω`, about the face's normal (world frame, the normal pointing away
    /// from the camera), rad/s.
    pub rate_rad_s: f64,
    /// Its standard deviation, rad/s.
    pub std_rad_s: f64,
}

/// One sheet's line: `(ℓ, a, b)` and its covariance.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Line {
    x: Vector3<f64>,
    p: Matrix3<f64>,
    /// Whether `x` is in use (a chord measured within `max_gap_s`).
    active: bool,
    measured_s: f64,
    in_a_row: u32,
    /// The line's last direction (world, unit) and when; `None` before one.
    direction: Option<(Vector3<f64>, f64)>,
}

/// One sheet's measurement for [`Spin::step`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpinSample {
    /// The stripe's line direction, world frame (any length).
    pub direction_w: Vector3<f64>,
    /// The chord's length when both its ends lie on the face's edges, m.
    pub chord_m: Option<f64>,
}

/// The estimator.
#[derive(Debug, Clone, PartialEq)]
pub struct Spin {
    config: SpinConfig,
    lines: [Line; MAX_SHEETS],
    rejected: u64,
    resets: u64,
}

impl Spin {
    /// Nothing known yet.
    #[must_use]
    pub fn new(config: SpinConfig) -> Self {
        Self {
            config,
            lines: [Line {
                x: Vector3::zeros(),
                p: Matrix3::zeros(),
                active: false,
                measured_s: 0.0,
                in_a_row: 0,
                direction: None,
            }; MAX_SHEETS],
            rejected: 0,
            resets: 0,
        }
    }

    /// Chords the gate rejected.
    #[must_use]
    pub const fn rejected(&self) -> u64 {
        self.rejected
    }

    /// Lines started again after implausible chords.
    #[must_use]
    pub const fn resets(&self) -> u64 {
        self.resets
    }

    /// The variance of a chord's log-length `z`.
    fn length_var(&self, z: f64) -> f64 {
        let s = self.config.chord_std_m / z.exp();
        s * s
    }

    fn start(&self, line: &mut Line, z: f64, time_s: f64) {
        line.x = Vector3::new(z, 0.0, 0.0);
        line.p = Matrix3::from_diagonal(&Vector3::new(
            self.length_var(z),
            RATE_PRIOR_STD * RATE_PRIOR_STD,
            SLOPE_PRIOR_STD * SLOPE_PRIOR_STD,
        ));
        line.active = true;
        line.measured_s = time_s;
        line.in_a_row = 0;
    }

    /// One step at `time_s` on the face's normal `normal_w` (world, unit):
    /// per sheet its line's direction and, when both its ends lie on the
    /// face's edges, its chord (`None`: the sheet not seen). What each
    /// sheet's chord did.
    pub fn step(
        &mut self,
        time_s: f64,
        normal_w: &Vector3<f64>,
        samples: &[Option<SpinSample>; MAX_SHEETS],
    ) -> [Update; MAX_SHEETS] {
        let mut out = [Update::Refused; MAX_SHEETS];
        if !time_s.is_finite() || !normal_w.iter().all(|v| v.is_finite()) {
            return out;
        }
        let c = self.config;
        for (k, sample) in samples.iter().enumerate() {
            let Some(sample) = sample else { continue };
            let mut line = self.lines[k];
            let Some(d) = sample.direction_w.try_normalize(1e-9) else {
                continue;
            };
            // How far the line turned about the normal since the last
            // step (its direction kept pointing the way it did).
            let (d, turn, dt) = match line.direction {
                Some((last, t)) if time_s > t && time_s - t <= c.max_gap_s => {
                    let d = if d.dot(&last) < 0.0 { -d } else { d };
                    let turn = normal_w.dot(&last.cross(&d)).atan2(last.dot(&d));
                    (d, turn, time_s - t)
                }
                Some((_, t)) if time_s <= t => continue,
                _ => {
                    line.active = false;
                    (d, 0.0, 0.0)
                }
            };
            line.direction = Some((d, time_s));
            if line.active && time_s - line.measured_s > c.max_gap_s {
                line.active = false;
            }
            if line.active {
                let f = Matrix3::new(1.0, dt, -turn, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
                line.x = f * line.x;
                line.p = f * line.p * f.transpose()
                    + Matrix3::from_diagonal(&Vector3::new(
                        c.length_walk * c.length_walk * dt,
                        c.rate_walk * c.rate_walk * dt,
                        c.slope_walk * c.slope_walk * dt,
                    ));
            }
            let z = sample
                .chord_m
                .filter(|l| l.is_finite() && *l > 0.0)
                .map(f64::ln);
            out[k] = match z {
                None => Update::Refused,
                Some(z) if !line.active => {
                    self.start(&mut line, z, time_s);
                    Update::Started
                }
                Some(z) => self.update(&mut line, z, time_s),
            };
            self.lines[k] = line;
        }
        out
    }

    fn update(&mut self, line: &mut Line, z: f64, time_s: f64) -> Update {
        let r = self.length_var(z);
        let y = z - line.x[0];
        let s = line.p[(0, 0)] + r;
        if y * y / s > self.config.gate_chi2 {
            self.rejected += 1;
            line.in_a_row += 1;
            if line.in_a_row >= self.config.reset_after {
                self.resets += 1;
                self.start(line, z, time_s);
                return Update::Reset;
            }
            return Update::Rejected;
        }
        line.in_a_row = 0;
        line.measured_s = time_s;
        let ph = line.p.column(0).into_owned();
        let gain = ph / s;
        line.x += gain * y;
        line.p -= gain * ph.transpose();
        line.p = 0.5 * (line.p + line.p.transpose());
        Update::Updated
    }

    /// `Ω` from each line whose `b` is [`SpinConfig::slope_sigmas`] from 0,
    /// weighted by their variances, once its deviation is below
    /// [`SpinConfig::settled_std_rad_s`]; `None` before (unobservable: no
    /// chord on the face's edges, no dither, or the lines along the edges'
    /// normals, `b = 0`, where the chords do not change as the face turns).
    #[must_use]
    pub fn estimate(&self) -> Option<SpinEstimate> {
        let c = &self.config;
        let (mut info, mut sum) = (0.0, 0.0);
        for line in self.lines.iter().filter(|l| l.active) {
            let (a, b) = (line.x[1], line.x[2]);
            if b.abs() < c.slope_sigmas * line.p[(2, 2)].sqrt() {
                continue;
            }
            let rate = a / b;
            // Ω = a / b to first order.
            let j = Vector3::new(0.0, 1.0 / b, -a / (b * b));
            let var = j.dot(&(line.p * j));
            if var > 0.0 {
                info += 1.0 / var;
                sum += rate / var;
            }
        }
        (info > 0.0)
            .then(|| SpinEstimate {
                rate_rad_s: sum / info,
                std_rad_s: info.recip().sqrt(),
            })
            .filter(|e| e.std_rad_s <= c.settled_std_rad_s && e.rate_rad_s.is_finite())
    }
}

/// The camera's dither about the face's normal at `time_s`, rad/s:
/// `amplitude sin(2π f t)`.
#[must_use]
pub fn dither(time_s: f64, amplitude_rad_s: f64, hz: f64) -> f64 {
    amplitude_rad_s * (core::f64::consts::TAU * hz * time_s).sin()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::face_motion::tests::Noise;

    const W: [f64; MAX_SHEETS] = [0.12, 0.10];
    const STD: f64 = 0.0003;

    /// Both sheets' samples: the lines at `psi` and `psi + 90°` about the
    /// normal z, the chords across edges at `alpha` (and `alpha + 0.05`)
    /// from their normals, with noise.
    fn seen(psi: f64, alpha: f64, noise: &mut Noise) -> [Option<SpinSample>; MAX_SHEETS] {
        core::array::from_fn(|i| {
            let p = psi + core::f64::consts::FRAC_PI_2 * i as f64 + 0.001 * noise.gauss();
            Some(SpinSample {
                direction_w: Vector3::new(p.cos(), p.sin(), 0.0),
                chord_m: Some(W[i] / (alpha + 0.05 * i as f64).cos() + STD * noise.gauss()),
            })
        })
    }

    /// A face turning at `spin` about its normal from `alpha0` between the
    /// first line and its edges' normal; the camera turning at the
    /// estimate (when `follow`) plus a dither of `dither` rad/s at 1 Hz.
    /// 1 kHz, `seconds` long. The estimator, the angle at the end, and the
    /// largest error of a reported estimate after 3 s.
    fn fly(
        spin: f64,
        alpha0: f64,
        dither_rad_s: f64,
        follow: bool,
        seconds: f64,
        seed: u64,
    ) -> (Spin, f64, f64) {
        let mut s = Spin::new(SpinConfig::default());
        let mut noise = Noise(seed);
        let (mut alpha, mut psi) = (alpha0, 0.3);
        let mut worst = 0.0f64;
        let mut camera = 0.0;
        for k in 0..(seconds * 1000.0) as usize {
            let t = k as f64 * 1e-3;
            alpha += (spin - camera) * 1e-3;
            psi += camera * 1e-3;
            s.step(t, &Vector3::z(), &seen(psi, alpha, &mut noise));
            let estimate = s.estimate();
            if let Some(e) = estimate.filter(|_| t > 3.0) {
                worst = worst.max((e.rate_rad_s - spin).abs());
            }
            let fed = estimate.filter(|_| follow).map_or(0.0, |e| e.rate_rad_s);
            camera = fed + dither(t, dither_rad_s, 1.0);
        }
        (s, alpha, worst)
    }

    #[test]
    fn the_cameras_dither_gives_the_turn_and_its_sign() {
        for (spin, alpha0) in [(0.03, 0.1), (0.03, -0.1), (-0.02, 0.1), (-0.02, -0.05)] {
            // The servo's default dither (servo.motion.spin_dither_rad_s).
            let (s, alpha, worst) = fly(spin, alpha0, 0.1, true, 8.0, 7);
            let e = s.estimate().expect("observable with the dither");
            assert!(
                (e.rate_rad_s - spin).abs() < 0.006 && worst < 0.012,
                "spin {spin} from α {alpha0}: {e:?}, worst {worst}"
            );
            // Following it, the camera keeps its angle to the face.
            assert!(
                (alpha - alpha0).abs() < 0.06,
                "spin {spin} from α {alpha0}: α {alpha}"
            );
        }
    }

    #[test]
    fn without_the_dither_the_turn_is_not_reported() {
        // The mirror: (b, Ω) and (−b, −Ω) give the same chords.
        for alpha0 in [0.1, -0.1] {
            let (s, _, _) = fly(0.03, alpha0, 0.0, true, 8.0, 9);
            assert_eq!(s.estimate(), None, "from α {alpha0}");
        }
    }

    #[test]
    fn an_outlier_is_rejected_and_a_chord_on_other_edges_starts_its_line_again() {
        let mut s = Spin::new(SpinConfig::default());
        let mut noise = Noise(3);
        let mut at = |_k: usize, chord: f64| {
            let mut m = seen(0.0, 0.0, &mut noise);
            if let Some(m) = m[0].as_mut() {
                m.chord_m = Some(chord);
            }
            m
        };
        for k in 0..100 {
            s.step(k as f64 * 1e-3, &Vector3::z(), &at(k, 0.12));
        }
        assert_eq!(
            s.step(0.1, &Vector3::z(), &at(100, 0.14))[0],
            Update::Rejected
        );
        assert_eq!(s.rejected(), 1);
        let mut last = Update::Rejected;
        for k in 101..110 {
            last = s.step(k as f64 * 1e-3, &Vector3::z(), &at(k, 0.14))[0];
        }
        assert_eq!(s.resets(), 1);
        assert_eq!(last, Update::Updated);
        // Bad input is refused and loses nothing.
        let good = at(110, 0.14);
        assert_eq!(s.step(f64::NAN, &Vector3::z(), &good), [Update::Refused; 2]);
        let nan = Vector3::new(f64::NAN, 0.0, 1.0);
        assert_eq!(s.step(0.111, &nan, &good), [Update::Refused; 2]);
        let mut bad = at(111, f64::NAN);
        if let Some(m) = bad[1].as_mut() {
            m.chord_m = Some(-1.0);
        }
        assert_eq!(s.step(0.111, &Vector3::z(), &bad), [Update::Refused; 2]);
        assert_eq!(s.step(0.112, &Vector3::z(), &good), [Update::Updated; 2]);
    }
}
