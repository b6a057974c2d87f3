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

/// The camera centre in the object's frame, which is the goal camera
/// frame: the goal moves with the object (for an object at rest, the world).
#[must_use]
pub fn position_in_object(t: &SimTruth) -> Vector3<f64> {
    let goal = orientation(t.goal_in_world.orientation_wxyz);
    goal.inverse() * (position(t) - Vector3::from(t.goal_in_world.position_m))
}

/// Straightness of the servo phase's path in the object's frame towards
/// `end` (object frame) instead of the goal: the largest distance of the
/// camera centre from the segment between its first position and `end`,
/// over that segment's length (NaN without samples). With centring a
/// reach ends off the taught goal pose, on the face's centre: judged
/// towards where the run ended (`reach-bench moving`).
#[must_use]
pub fn straightness_towards(servo: &[SimTruth], end: &Vector3<f64>) -> f64 {
    let Some(first) = servo.first() else {
        return f64::NAN;
    };
    let a = position_in_object(first);
    let len = (end - a).norm();
    if len <= 0.0 {
        return 0.0;
    }
    servo
        .iter()
        .map(|t| distance_from_segment(&position_in_object(t), &a, end))
        .fold(0.0, f64::max)
        / len
}

/// Path metrics of `truth` (the servo phase: its first sample is where the
/// segment starts; the goal is the truth's goal pose), in the object's
/// frame: for a moving object, straightness is judged relative to it.
#[must_use]
pub fn path(truth: &[SimTruth]) -> PathMetrics {
    let Some(first) = truth.first() else {
        return PathMetrics::default();
    };
    let start = position_in_object(first);
    let goal = Vector3::zeros();
    let segment_m = (goal - start).norm();
    let (mut max, mut weighted, mut path_m) = (0.0f64, 0.0, 0.0);
    let mut previous = (start, 0.0);
    for t in truth {
        let p = position_in_object(t);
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

/// Why a run failed (method.md §8).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum FailureCause {
    /// The servo never left acquisition.
    NeverServoed,
    /// A sheet's stripe left the grasping face (or the image).
    StripeLost,
    /// The camera went away from the goal instead of towards it.
    Diverged,
    /// Not converged within the time limit.
    TimedOut,
}

impl FailureCause {
    /// Name in reports.
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            Self::NeverServoed => "never-servoed",
            Self::StripeLost => "stripe-lost",
            Self::Diverged => "diverged",
            Self::TimedOut => "timed-out",
        }
    }
}

/// A failure: its cause and the sim time it happened, seconds.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Failure {
    /// What went wrong.
    pub cause: FailureCause,
    /// When, sim seconds.
    pub at_s: f64,
}

/// What a run is judged by, besides the tolerance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Criteria {
    /// Convergence tolerance.
    pub tolerance: Tolerance,
    /// Time after convergence before the final error is taken (5/λ_t).
    pub settle_s: f64,
    /// Sim time by which the run must have converged, seconds.
    pub time_limit_s: f64,
}

/// Diverged: farther from the goal than twice the distance at the start of
/// the servo phase, plus 5 cm.
#[must_use]
pub fn diverged(t: &SimTruth, start_distance_m: f64) -> bool {
    distance_to_goal(t) > 2.0 * start_distance_m + 0.05
}

/// Camera centre to goal centre, metres.
#[must_use]
pub fn distance_to_goal(t: &SimTruth) -> f64 {
    (position(t) - Vector3::from(t.goal_in_world.position_m)).norm()
}

/// One run judged by method.md §8, from the ground truth.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Evaluation {
    /// Converged, without a failure, within the time limit.
    pub success: bool,
    /// Why not, and when.
    pub failure: Option<Failure>,
    /// Sim time the servo phase began, seconds.
    pub servo_start_s: Option<f64>,
    /// Sim time of convergence, seconds.
    pub convergence_time_s: Option<f64>,
    /// The servo phase's path.
    pub path: PathMetrics,
    /// The error at `final_at_s`: `settle_s` after convergence, or the end.
    pub final_error: FinalError,
    /// Sim time the final error was taken, seconds.
    pub final_at_s: f64,
}

fn seconds(ns: u64) -> f64 {
    ns as f64 * 1e-9
}

/// Judges a run: `truth` is every sample of it, `servo_start_ns` when the
/// servo phase began, `stripe_lost_ns` when the simulator saw a stripe
/// leave the grasping face, `goal_normal_in_camera` is n*.
#[must_use]
pub fn evaluate(
    truth: &[SimTruth],
    servo_start_ns: Option<u64>,
    stripe_lost_ns: Option<u64>,
    goal_normal_in_camera: &Vector3<f64>,
    criteria: &Criteria,
) -> Option<Evaluation> {
    let last = truth.last()?;
    let end_s = seconds(last.header.sim_time_ns);
    let servo = servo_start_ns.map_or(&truth[..0], |t0| {
        &truth[truth.partition_point(|t| t.header.sim_time_ns < t0)..]
    });
    let converged_ns = converged_at(servo, &criteria.tolerance);
    let diverged_ns = servo.first().and_then(|first| {
        let d0 = distance_to_goal(first);
        servo
            .iter()
            .find(|t| diverged(t, d0))
            .map(|t| t.header.sim_time_ns)
    });
    let failure = if servo.is_empty() {
        Some(Failure {
            cause: FailureCause::NeverServoed,
            at_s: end_s,
        })
    } else if let Some(t) = stripe_lost_ns {
        Some(Failure {
            cause: FailureCause::StripeLost,
            at_s: seconds(t),
        })
    } else if let Some(t) = diverged_ns {
        Some(Failure {
            cause: FailureCause::Diverged,
            at_s: seconds(t),
        })
    } else {
        match converged_ns {
            Some(t) if seconds(t) <= criteria.time_limit_s => None,
            _ => Some(Failure {
                cause: FailureCause::TimedOut,
                at_s: end_s,
            }),
        }
    };
    let settled = converged_ns.map_or(truth.len() - 1, |t| {
        let at = t.saturating_add((criteria.settle_s * 1e9) as u64);
        truth
            .partition_point(|s| s.header.sim_time_ns < at)
            .min(truth.len() - 1)
    });
    let final_sample = &truth[settled];
    Some(Evaluation {
        success: failure.is_none() && converged_ns.is_some(),
        failure,
        servo_start_s: servo.first().map(|t| seconds(t.header.sim_time_ns)),
        convergence_time_s: converged_ns.map(seconds),
        path: path(servo),
        final_error: final_error(final_sample, goal_normal_in_camera),
        final_at_s: seconds(final_sample.header.sim_time_ns),
    })
}

/// Tracking a moving face (docs/moving.md, "Metrics"): the errors relative
/// to the face over a window of the run, by the truth.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct TrackingError {
    /// Samples in the window.
    pub samples: usize,
    /// Mean of the distance to the face less the goal distance, m (signed:
    /// negative is closer than the goal, as the plain law lags on a face
    /// that comes at the camera).
    pub distance_mean_m: f64,
    /// Largest |distance − goal distance|, m.
    pub distance_max_m: f64,
    /// Largest angle between the face normal in the camera and the goal's, rad.
    pub normal_max_rad: f64,
    /// Largest offset of the lines' crossing from the face's centre within
    /// its plane, m (NaN when a line missed the face's plane).
    pub centre_offset_max_m: f64,
    /// That offset at the window's last sample, m.
    pub centre_offset_last_m: f64,
}

/// The tracking errors of the truth samples from `from_s` (sim seconds) on.
#[must_use]
pub fn tracking_error(
    truth: &[SimTruth],
    goal_distance_m: f64,
    goal_normal_in_camera: &Vector3<f64>,
    from_s: f64,
) -> TrackingError {
    let mut e = TrackingError::default();
    let mut sum = 0.0;
    for t in truth
        .iter()
        .filter(|t| seconds(t.header.sim_time_ns) >= from_s)
    {
        let d = t.distance_m - goal_distance_m;
        sum += d;
        e.samples += 1;
        e.distance_max_m = e.distance_max_m.max(d.abs());
        e.normal_max_rad = e
            .normal_max_rad
            .max(Vector3::from(t.normal_in_camera).angle(goal_normal_in_camera));
        let c = Vector3::from(t.centre_offset_m).norm();
        // NaN wins: a line off the face's plane is reported, not hidden.
        e.centre_offset_max_m = if c.is_nan() || e.centre_offset_max_m.is_nan() {
            f64::NAN
        } else {
            e.centre_offset_max_m.max(c)
        };
        e.centre_offset_last_m = c;
    }
    if e.samples > 0 {
        e.distance_mean_m = sum / e.samples as f64;
    }
    e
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

    /// A straight approach from x = 0 to the goal at x = 1 along τ 2 → 1,
    /// one sample per 0.1 s.
    fn approach(n: usize) -> Vec<SimTruth> {
        (0..n)
            .map(|k| {
                let f = (k as f64 / (n - 1) as f64).min(1.0);
                let mut t = at(f, 0.0);
                t.tau = 2.0 - f;
                t.header.sim_time_ns = k as u64 * 100_000_000;
                t
            })
            .collect()
    }

    fn criteria() -> Criteria {
        Criteria {
            tolerance: Tolerance::with_features(0.01, 1.0),
            settle_s: 0.3,
            time_limit_s: 10.0,
        }
    }

    #[test]
    fn a_run_is_judged_by_its_truth_and_a_failure_keeps_its_cause_and_time() {
        let n = Vector3::z();
        let mut truth = approach(11);
        truth.extend(
            std::iter::repeat_n(truth[10], 5)
                .enumerate()
                .map(|(i, mut t)| {
                    t.header.sim_time_ns = (11 + i as u64) * 100_000_000;
                    t
                }),
        );
        let ok = evaluate(&truth, Some(0), None, &n, &criteria()).unwrap();
        assert!(ok.success && ok.failure.is_none());
        assert_eq!(ok.convergence_time_s, Some(1.0));
        // Settled: the final error is taken 0.3 s after convergence.
        assert!((ok.final_at_s - 1.3).abs() < 1e-9);
        assert!(ok.path.straightness < 1e-12);
        // The same run with the stripe lost at 0.5 s fails, and says so.
        let lost = evaluate(&truth, Some(0), Some(500_000_000), &n, &criteria()).unwrap();
        assert!(!lost.success);
        assert_eq!(
            lost.failure.map(|f| f.cause),
            Some(FailureCause::StripeLost)
        );
        assert_eq!(lost.failure.map(|f| f.at_s), Some(0.5));
        // Converging after the time limit is a time-out.
        let late = Criteria {
            time_limit_s: 0.5,
            ..criteria()
        };
        let e = evaluate(&truth, Some(0), None, &n, &late).unwrap();
        assert_eq!(e.failure.map(|f| f.cause), Some(FailureCause::TimedOut));
        // Never servoing is its own failure.
        let e = evaluate(&truth, None, None, &n, &criteria()).unwrap();
        assert_eq!(e.failure.map(|f| f.cause), Some(FailureCause::NeverServoed));
        // Driving away: more than twice the start distance (+5 cm) from the goal.
        let mut away = approach(3);
        away[2].camera_in_world.position_m = [-1.5, 0.0, 0.0];
        let e = evaluate(&away, Some(0), None, &n, &criteria()).unwrap();
        assert_eq!(e.failure.map(|f| f.cause), Some(FailureCause::Diverged));
        assert_eq!(e.failure.map(|f| f.at_s), Some(0.2));
    }
}
