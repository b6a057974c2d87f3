//! The truth metrics of method.md §8, computed once from reach-sim's
//! `SimTruth` and used by every report: the launcher's summary, the tests
//! and the benchmarks. Never from the servo's own estimates.

use ipc_types::SimTruth;
use nalgebra::{UnitQuaternion, Vector3};

/// θ difference wrapped into (−π, π].
#[must_use]
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = 2.0 * core::f64::consts::PI;
    let w = a - two_pi * (a / two_pi).round();
    if w <= -core::f64::consts::PI {
        w + two_pi
    } else {
        w
    }
}

/// The value at fraction `p` of an ascending slice (nearest rank); the
/// default (0) when empty. Every report's percentiles come from here.
#[must_use]
pub fn percentile<T: Copy + Default>(sorted: &[T], p: f64) -> T {
    if sorted.is_empty() {
        return T::default();
    }
    sorted[((sorted.len() - 1) as f64 * p.clamp(0.0, 1.0)).round() as usize]
}

/// How far the camera centre strayed from the straight segment between
/// where the servo phase began and the goal centre.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct PathMetrics {
    /// Largest distance from the segment, metres.
    pub max_deviation_m: f64,
    /// Mean distance from the segment over path length (dwelling adds
    /// nothing), metres: the report's "tracking error".
    pub mean_deviation_m: f64,
    /// `max_deviation_m` over the segment length.
    pub straightness: f64,
    /// Length of the segment, metres.
    pub segment_m: f64,
    /// Length of the path travelled, metres.
    pub path_m: f64,
}

fn position(t: &SimTruth) -> Vector3<f64> {
    Vector3::from(t.camera_in_world.position_m)
}

/// Distance of `p` from the segment `a`–`b`.
#[must_use]
pub fn distance_from_segment(p: &Vector3<f64>, a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    let d = b - a;
    let len2 = d.norm_squared();
    let s = if len2 > 0.0 {
        ((p - a).dot(&d) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p - (a + d * s)).norm()
}

/// Path metrics of `truth` (the servo phase: its first sample is where the
/// segment starts; the goal is the truth's goal pose).
#[must_use]
pub fn path(truth: &[SimTruth]) -> PathMetrics {
    let Some(first) = truth.first() else {
        return PathMetrics::default();
    };
    let start = position(first);
    let goal = Vector3::from(first.goal_in_world.position_m);
    let segment_m = (goal - start).norm();
    let (mut max, mut weighted, mut path_m) = (0.0f64, 0.0, 0.0);
    let mut previous = (start, 0.0);
    for t in truth {
        let p = position(t);
        let dev = distance_from_segment(&p, &start, &goal);
        max = max.max(dev);
        let step = (p - previous.0).norm();
        // Trapezoid over the step: the mean over path length.
        weighted += 0.5 * (dev + previous.1) * step;
        path_m += step;
        previous = (p, dev);
    }
    PathMetrics {
        max_deviation_m: max,
        mean_deviation_m: if path_m > 0.0 { weighted / path_m } else { 0.0 },
        straightness: if segment_m > 0.0 {
            max / segment_m
        } else {
            0.0
        },
        segment_m,
        path_m,
    }
}

/// What "converged" means in a report (method.md §8).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tolerance {
    /// |τ − τ*| below this fraction of |τ0 − τ*|.
    pub tau_fraction: f64,
    /// |θ − θ*| per sheet, radians.
    pub theta_rad: f64,
    /// |ρ − ρ*| per sheet, pixels.
    pub rho_px: f64,
}

impl Tolerance {
    /// §8's τ tolerance (2 %) with the scenario's feature tolerances.
    #[must_use]
    pub const fn with_features(theta_rad: f64, rho_px: f64) -> Self {
        Self {
            tau_fraction: 0.02,
            theta_rad,
            rho_px,
        }
    }
}

/// Whether one truth sample is inside the tolerance; `tau0` is τ at the start.
#[must_use]
pub fn inside(t: &SimTruth, tau0: f64, tolerance: &Tolerance) -> bool {
    let tau_goal = 1.0;
    (t.tau - tau_goal).abs() < tolerance.tau_fraction * (tau0 - tau_goal).abs()
        && (0..t.sheet_count as usize).all(|s| {
            wrap_angle(t.features[2 * s] - t.features_goal[2 * s]).abs() < tolerance.theta_rad
                && (t.features[2 * s + 1] - t.features_goal[2 * s + 1]).abs() < tolerance.rho_px
        })
}

/// The first sim time (ns) after which every sample stays inside the
/// tolerance until the end; `None` if the last sample is outside.
#[must_use]
pub fn converged_at(truth: &[SimTruth], tolerance: &Tolerance) -> Option<u64> {
    let first = truth.first()?;
    match truth.iter().rposition(|t| !inside(t, first.tau, tolerance)) {
        None => Some(first.header.sim_time_ns),
        Some(i) if i + 1 < truth.len() => Some(truth[i + 1].header.sim_time_ns),
        Some(_) => None,
    }
}

/// The final error of a run against the goal (method.md §8).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FinalError {
    /// Camera centre to goal centre, metres.
    pub position_m: f64,
    /// Camera orientation to goal orientation, radians.
    pub orientation_rad: f64,
    /// Angle between the true face normal in the camera and the goal's, radians.
    pub normal_angle_rad: f64,
    /// τ − τ*.
    pub tau: f64,
    /// θ − θ* of sheet 0, radians.
    pub theta_rad: f64,
    /// ρ − ρ* of sheet 0, pixels.
    pub rho_px: f64,
}

fn orientation(wxyz: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        wxyz[0], wxyz[1], wxyz[2], wxyz[3],
    ))
}

/// The error of truth sample `t`; `goal_normal_in_camera` is n* (the face
/// normal seen from the goal pose).
#[must_use]
pub fn final_error(t: &SimTruth, goal_normal_in_camera: &Vector3<f64>) -> FinalError {
    let goal = Vector3::from(t.goal_in_world.position_m);
    let q = orientation(t.camera_in_world.orientation_wxyz);
    let q_goal = orientation(t.goal_in_world.orientation_wxyz);
    FinalError {
        position_m: (position(t) - goal).norm(),
        orientation_rad: q.angle_to(&q_goal),
        normal_angle_rad: Vector3::from(t.normal_in_camera).angle(goal_normal_in_camera),
        tau: t.tau - 1.0,
        theta_rad: wrap_angle(t.features[0] - t.features_goal[0]),
        rho_px: t.features[1] - t.features_goal[1],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(x: f64, y: f64) -> SimTruth {
        let mut t = SimTruth::default();
        t.camera_in_world.position_m = [x, y, 0.0];
        t.goal_in_world.position_m = [1.0, 0.0, 0.0];
        t
    }

    #[test]
    fn a_detour_is_measured_and_dwelling_does_not_dilute_it() {
        let mut truth = vec![at(0.0, 0.0), at(0.5, 0.1), at(1.0, 0.0)];
        let once = path(&truth);
        assert!((once.max_deviation_m - 0.1).abs() < 1e-12);
        assert!((once.straightness - 0.1).abs() < 1e-12);
        // Sitting at the goal for a long time changes nothing.
        truth.extend(std::iter::repeat_n(at(1.0, 0.0), 1000));
        let dwelt = path(&truth);
        assert_eq!(once.mean_deviation_m, dwelt.mean_deviation_m);
        assert!(once.mean_deviation_m > 0.04 && once.mean_deviation_m < 0.06);
    }

    #[test]
    fn converged_means_staying_inside_until_the_end() {
        let tol = Tolerance::with_features(0.01, 1.0);
        let mk = |tau: f64, ns: u64| {
            let mut t = SimTruth {
                tau,
                ..SimTruth::default()
            };
            t.header.sim_time_ns = ns;
            t
        };
        let truth = [mk(3.0, 0), mk(1.01, 1), mk(1.1, 2), mk(1.01, 3), mk(1.0, 4)];
        assert_eq!(converged_at(&truth, &tol), Some(3));
        assert_eq!(converged_at(&truth[..3], &tol), None);
        assert!((wrap_angle(3.0 * core::f64::consts::PI) - core::f64::consts::PI).abs() < 1e-12);
        assert_eq!(percentile(&[1.0, 2.0, 3.0], 0.5), 2.0);
    }
}
