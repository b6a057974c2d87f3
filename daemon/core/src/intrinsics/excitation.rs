//! The acquisition motion, designed (method.md §6.2): a roll about the
//! optical axis pins the principal point and the aspect ratio but leaves the
//! focal scale in an exact null direction with the face's slant and
//! distance; tilts remove it. The family: centred sinusoids about the
//! starting attitude, roll at f, tilts at 1.3 f and 0.7 f (incommensurate,
//! so the stripe sweeps the face both ways), with a choice of amplitudes,
//! tilt signs and f. Each candidate's Fisher information over one period
//! is predicted from the nominal intrinsics and the face as first seen, at
//! the measured line covariances; the one with the largest log-determinant
//! of σ's information with the face as a nuisance (Ds-optimal) that respects the angular-rate limit and keeps the stripe
//! near where it started on the face, and that part of it in view, is flown.
//! The face's extent is not known in advance: while flying, the servo
//! shrinks the motion when a stripe's inliers drop (it nears an edge).
//!
//! The design is a handful of predictions (24 candidates × 16 poses ×
//! sheets), done once when acquisition starts.

use super::model::{
    Face, Information, Pose, accumulate, intrinsics_bound, predict_with_jacobian, tangent_basis,
};
use crate::camera::Intrinsics;
use crate::control::CameraTwist;
use crate::sheet::LightSheet;
use ipc_types::MAX_SHEETS;
use nalgebra::{Matrix2, UnitQuaternion, Vector3};
use reach_config::{ConfigError, in_range, in_range_open_low};

/// The family's limits (`servo.ekf.excitation`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExcitationConfig {
    /// Largest roll amplitude, radians.
    pub max_roll_rad: f64,
    /// Largest tilt amplitude (about the camera's x and y), radians.
    pub max_tilt_rad: f64,
    /// The slower of the two base frequencies tried (the other is twice it), Hz.
    pub rate_hz: f64,
    /// How far the stripe may sweep across the face from where it started,
    /// as a fraction of its distance from the camera.
    pub max_shift_fraction: f64,
    /// The stripe's part near where it started must stay within this
    /// tangent of the half field of view (1: 45°).
    pub max_view: f64,
}

impl ExcitationConfig {
    /// Checks every key under `key` (e.g. `servo.ekf.excitation`).
    pub fn validate(&self, key: &str) -> Result<(), ConfigError> {
        in_range(&format!("{key}.max_roll_rad"), self.max_roll_rad, 0.0, 1.0)?;
        in_range(&format!("{key}.max_tilt_rad"), self.max_tilt_rad, 0.0, 0.6)?;
        in_range_open_low(&format!("{key}.rate_hz"), self.rate_hz, 0.0, 10.0)?;
        in_range_open_low(
            &format!("{key}.max_shift_fraction"),
            self.max_shift_fraction,
            0.0,
            2.0,
        )?;
        in_range_open_low(&format!("{key}.max_view"), self.max_view, 0.0, 10.0)
    }
}

impl Default for ExcitationConfig {
    fn default() -> Self {
        Self {
            max_roll_rad: 20f64.to_radians(),
            max_tilt_rad: 8f64.to_radians(),
            rate_hz: 0.25,
            max_shift_fraction: 0.3,
            max_view: 1.0,
        }
    }
}

/// One motion of the family.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Excitation {
    /// Roll amplitude, radians.
    pub roll_rad: f64,
    /// Tilt amplitudes about the camera's x and y, radians (signed).
    pub tilt_rad: [f64; 2],
    /// Base frequency f, Hz.
    pub rate_hz: f64,
    /// log det of the predicted information about σ (relative, the face a
    /// nuisance) over one period (−∞ when singular).
    pub log_det: f64,
    /// The predicted Cramér–Rao bound after one period, worst intrinsic, as
    /// a fraction of its value.
    pub predicted_bound: f64,
}

impl Excitation {
    /// A roll alone at `rate_hz`: what acquisition flies before it is designed.
    #[must_use]
    pub const fn roll(amplitude_rad: f64, rate_hz: f64) -> Self {
        Self {
            roll_rad: amplitude_rad,
            tilt_rad: [0.0, 0.0],
            rate_hz,
            log_det: f64::NEG_INFINITY,
            predicted_bound: f64::INFINITY,
        }
    }

    fn phase(&self, t: f64) -> f64 {
        2.0 * core::f64::consts::PI * self.rate_hz * t
    }

    /// The attitude offset from the start after `t` seconds (rotation vector, camera frame).
    #[must_use]
    pub fn angles(&self, t: f64) -> Vector3<f64> {
        let p = self.phase(t);
        Vector3::new(
            self.tilt_rad[0] * (1.3 * p).sin(),
            self.tilt_rad[1] * (0.7 * p).sin(),
            self.roll_rad * p.sin(),
        )
    }

    /// The twist that flies it (v = 0: the camera turns about its centre).
    #[must_use]
    pub fn twist(&self, t: f64) -> CameraTwist {
        let p = self.phase(t);
        let w = 2.0 * core::f64::consts::PI * self.rate_hz;
        CameraTwist {
            v: Vector3::zeros(),
            w: Vector3::new(
                self.tilt_rad[0] * 1.3 * w * (1.3 * p).cos(),
                self.tilt_rad[1] * 0.7 * w * (0.7 * p).cos(),
                self.roll_rad * w * p.cos(),
            ),
        }
    }

    /// The largest angular rate it asks for, rad/s.
    #[must_use]
    pub fn peak_rate(&self) -> f64 {
        let w = 2.0 * core::f64::consts::PI * self.rate_hz;
        w * ((1.3 * self.tilt_rad[0]).powi(2)
            + (0.7 * self.tilt_rad[1]).powi(2)
            + self.roll_rad.powi(2))
        .sqrt()
    }
}

/// The designed motion as flown: the camera tracks the attitude target
/// `q_start · exp(s · angles(t))` (feed-forward plus a proportional pull,
/// so it neither drifts nor depends on rates integrating exactly), and the
/// scale s halves (twice at most) whenever a stripe's inliers fall below
/// half of what they were at the start: the stripe is nearing the face's
/// edge, which the design could not know. If the stripe is lost all the
/// same, the flight turns back to where it started and halves again.
#[derive(Debug, Clone, Copy)]
pub struct Flight {
    /// The designed motion.
    pub excitation: Excitation,
    /// When it started, seconds.
    pub started_s: f64,
    start: UnitQuaternion<f64>,
    scale: f64,
    inliers0: [usize; MAX_SHEETS],
    shrunk_at_s: f64,
    /// Times the motion was shrunk.
    pub shrinks: u32,
}

/// Attitude pull of the flight, 1/s.
const PULL_PER_S: f64 = 4.0;

impl Flight {
    /// Starts `excitation` at `started_s` from attitude `start`, with each
    /// sheet's inlier count then.
    #[must_use]
    pub const fn new(
        excitation: Excitation,
        started_s: f64,
        start: UnitQuaternion<f64>,
        inliers: [usize; MAX_SHEETS],
    ) -> Self {
        Self {
            excitation,
            started_s,
            start,
            scale: 1.0,
            inliers0: inliers,
            shrunk_at_s: f64::NEG_INFINITY,
            shrinks: 0,
        }
    }

    /// The stripe was lost (the motion carried it off the face): the twist
    /// back to the starting attitude, where it was seen, and the motion
    /// halved for when it is seen again.
    pub fn recover(&mut self, now_s: f64, current: &UnitQuaternion<f64>) -> CameraTwist {
        if now_s - self.shrunk_at_s >= 0.5 && self.scale > 0.1 {
            self.scale *= 0.5;
            self.shrunk_at_s = now_s;
            self.shrinks += 1;
        }
        CameraTwist {
            v: Vector3::zeros(),
            w: (current.inverse() * self.start).scaled_axis() * PULL_PER_S,
        }
    }

    /// The twist at `now_s` from attitude `current`, given each sheet's
    /// inliers now (`None`: no fit this sample).
    pub fn twist(
        &mut self,
        now_s: f64,
        current: &UnitQuaternion<f64>,
        inliers: &[Option<usize>; MAX_SHEETS],
    ) -> CameraTwist {
        let nearing_edge = self
            .inliers0
            .iter()
            .zip(inliers)
            .any(|(n0, n)| n.is_some_and(|n| *n0 > 0 && 2 * n < *n0));
        if nearing_edge && now_s - self.shrunk_at_s >= 0.5 && self.scale > 0.3 {
            self.scale *= 0.5;
            self.shrunk_at_s = now_s;
            self.shrinks += 1;
        }
        let t = now_s - self.started_s;
        let e = &self.excitation;
        let target = self.start * UnitQuaternion::from_scaled_axis(e.angles(t) * self.scale);
        let error = (current.inverse() * target).scaled_axis();
        CameraTwist {
            v: Vector3::zeros(),
            w: e.twist(t).w * self.scale + error * PULL_PER_S,
        }
    }
}

/// What the design starts from.
#[derive(Debug, Clone, Copy)]
pub struct DesignInputs<'a> {
    /// Nominal intrinsics.
    pub intrinsics: &'a Intrinsics,
    /// The face as first seen (through the nominal intrinsics).
    pub face: &'a Face,
    /// The camera pose acquisition starts from.
    pub start: &'a Pose,
    /// The sheets, and each one's measured line covariance.
    pub sheets: &'a [LightSheet],
    /// Per sheet, the current fit's (θ, ρ) covariance.
    pub covariances: &'a [Matrix2<f64>],
    /// Samples per second.
    pub sample_rate_hz: f64,
    /// Angular-rate limit, rad/s (∞: none).
    pub w_max: f64,
}

/// The point of the stripe nearest the camera centre, camera frame.
fn stripe_point(sheet: &LightSheet, n_c: &Vector3<f64>, r: f64) -> Option<Vector3<f64>> {
    let (a, b, c) = (
        sheet.normal.norm_squared(),
        sheet.normal.dot(n_c),
        n_c.norm_squared(),
    );
    let det = a * c - b * b;
    if det.abs() < 1e-12 {
        return None;
    }
    let x = (c * sheet.z0 - b * r) / det;
    let y = (a * r - b * sheet.z0) / det;
    Some(sheet.normal * x + n_c * y)
}

/// The point of the stripe nearest the optical axis, camera frame: where
/// the stripe is seen near the image centre.
fn stripe_near_axis(sheet: &LightSheet, n_c: &Vector3<f64>, r: f64) -> Option<Vector3<f64>> {
    let p = stripe_point(sheet, n_c, r)?;
    let d = sheet.normal.cross(n_c).try_normalize(1e-12)?;
    let b = d.z;
    if (1.0 - b * b).abs() < 1e-9 {
        return Some(p);
    }
    let s = (b * p.z - d.dot(&p)) / (1.0 - b * b);
    Some(p + d * s)
}

const POINTS: usize = 16;

/// The candidate's information over one period, or `None` when it breaks a limit.
fn evaluate(
    config: &ExcitationConfig,
    x: &DesignInputs<'_>,
    e: &Excitation,
) -> Option<Information> {
    if x.w_max.is_finite() && e.peak_rate() > x.w_max {
        return None;
    }
    let basis = tangent_basis(&x.face.normal);
    let (n_c0, r0) = x.face.in_camera(x.start)?;
    let period = 1.0 / e.rate_hz;
    let per_point = x.sample_rate_hz * period / POINTS as f64;
    let mut info = Information::zeros();
    for (s, sheet) in x.sheets.iter().enumerate() {
        let p0 = stripe_near_axis(sheet, &n_c0, r0)?;
        let world0 = x.start.orientation * p0 + x.start.centre;
        let weight = x.covariances.get(s)?.try_inverse()?;
        for i in 0..POINTS {
            let t = period * (i as f64 + 0.5) / POINTS as f64;
            let pose = Pose {
                orientation: x.start.orientation * UnitQuaternion::from_scaled_axis(e.angles(t)),
                centre: x.start.centre,
            };
            let (n_c, r) = x.face.in_camera(&pose)?;
            // The stripe in the world now, and its point nearest where it
            // started: how far it has swept across the face, and whether
            // that part of it is still in front of the camera and in view.
            let point = pose.orientation * stripe_point(sheet, &n_c, r)? + pose.centre;
            let direction = (pose.orientation * sheet.normal.cross(&n_c)).try_normalize(1e-12)?;
            let along = (world0 - point).dot(&direction);
            let nearest = point + direction * along;
            let swept = (world0 - nearest).norm();
            let seen = pose.orientation.inverse() * (nearest - pose.centre);
            let in_view = seen.z > 0.0 && seen.xy().norm() <= config.max_view * seen.z;
            if swept > config.max_shift_fraction * p0.norm() || !in_view {
                return None;
            }
            let (_, row) = predict_with_jacobian(x.intrinsics, x.face, &basis, sheet, &pose)?;
            accumulate(&mut info, &row, &weight, per_point);
        }
    }
    Some(info)
}

/// log det of the information about σ's relative changes with the face a
/// nuisance (the Schur complement of the face block): Ds-optimality, since
/// the tolerance is on σ. −∞ when singular.
fn log_det(info: &Information, k: &Intrinsics, r: f64) -> f64 {
    let s = k.to_array();
    let scale = [s[0], s[1], s[2], s[3], 1.0, 1.0, r];
    let m = Information::from_fn(|i, j| info[(i, j)] * scale[i] * scale[j]);
    let a = m.fixed_view::<4, 4>(0, 0).into_owned();
    let b = m.fixed_view::<4, 3>(0, 4).into_owned();
    let d = m.fixed_view::<3, 3>(4, 4).into_owned();
    let Some(d_inv) = d.cholesky().map(|c| c.inverse()) else {
        return f64::NEG_INFINITY;
    };
    let schur = a - b * d_inv * b.transpose();
    schur.cholesky().map_or(f64::NEG_INFINITY, |c| {
        2.0 * c.l().diagonal().iter().map(|x| x.ln()).sum::<f64>()
    })
}

/// The Ds-optimal member of the family. When every candidate breaks a limit
/// (typically: the face as first seen through the nominal intrinsics is
/// too wrong to predict the stripe), a gentle tilted motion: half the
/// largest roll and tilts, scaled down to the rate limit. Never a roll
/// alone, which cannot identify the focal length.
#[must_use]
pub fn design(config: &ExcitationConfig, x: &DesignInputs<'_>) -> Excitation {
    let r0 = x.face.in_camera(x.start).map_or(1.0, |(_, r)| r);
    let mut best = Excitation {
        tilt_rad: [0.5 * config.max_tilt_rad, -0.5 * config.max_tilt_rad],
        ..Excitation::roll(0.5 * config.max_roll_rad, config.rate_hz)
    };
    if x.w_max.is_finite() && best.peak_rate() > x.w_max {
        let k = x.w_max / best.peak_rate();
        best.roll_rad *= k;
        best.tilt_rad = best.tilt_rad.map(|t| t * k);
    }
    for rate in [config.rate_hz, 2.0 * config.rate_hz] {
        for roll in [0.5, 1.0] {
            // No roll alone: it cannot identify the focal length.
            for tilt in [0.5, 1.0] {
                for sign in [1.0, -1.0] {
                    let a = tilt * config.max_tilt_rad;
                    let mut e = Excitation {
                        roll_rad: roll * config.max_roll_rad,
                        tilt_rad: [a, sign * a],
                        rate_hz: rate,
                        log_det: f64::NEG_INFINITY,
                        predicted_bound: f64::INFINITY,
                    };
                    let Some(info) = evaluate(config, x, &e) else {
                        continue;
                    };
                    e.log_det = log_det(&info, x.intrinsics, r0);
                    e.predicted_bound = intrinsics_bound(&info, x.intrinsics)
                        .iter()
                        .fold(0.0, |m, b| f64::max(m, *b));
                    if e.log_det > best.log_det {
                        best = e;
                    }
                }
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_design_tilts_and_respects_the_rate_limit() {
        let k = Intrinsics {
            alpha_u: 600.0,
            alpha_v: 600.0,
            u0: 320.0,
            v0: 240.0,
        };
        let face = Face {
            normal: Vector3::new(0.2, -0.1, 1.0).normalize(),
            offset: 0.25,
        };
        let start = Pose {
            orientation: UnitQuaternion::identity(),
            centre: Vector3::zeros(),
        };
        let sheets = [LightSheet::crossing_axis(0.05, 0.3, false)];
        let covs = [Matrix2::new(1e-8, 0.0, 0.0, 1e-3)];
        let inputs = DesignInputs {
            intrinsics: &k,
            face: &face,
            start: &start,
            sheets: &sheets,
            covariances: &covs,
            sample_rate_hz: 1000.0,
            w_max: 1.0,
        };
        let e = design(&ExcitationConfig::default(), &inputs);
        println!("{e:?}");
        assert!(e.tilt_rad[0].abs() > 0.0, "a roll alone cannot identify K");
        assert!(e.peak_rate() <= 1.0);
        assert!(e.log_det.is_finite() && e.predicted_bound < 0.05);
        // A slower limit forces a gentler motion.
        let slow = design(
            &ExcitationConfig::default(),
            &DesignInputs {
                w_max: 0.3,
                ..inputs
            },
        );
        assert!(slow.peak_rate() <= 0.3, "{slow:?}");
        // The twist is the angles' derivative.
        let (t, h) = (0.37, 1e-6);
        let fd = (e.angles(t + h) - e.angles(t - h)) / (2.0 * h);
        assert!((fd - e.twist(t).w).norm() < 1e-6);
    }
}
