//! `reach-bench moving` (issue 26; docs/moving.md): reaching and holding a
//! face that moves. Every case of `reach-sim --scenario random-moving` runs
//! in lockstep (reach_launcher::lockstep: the emulator and `Servo::step` as
//! reachd runs it), judged from the ground truth relative to the moving
//! face: the quaternion law with the face's motion fed forward and the face
//! centred, the baselines with the same options, and the plain law (no
//! feed-forward, no centring) on the same cases. Then stop-and-go cases for
//! the transients, and `Servo::step`'s time with the estimators against
//! without them, in the same run.

use ipc_types::SimTruth;
use reach_core::control::ControllerKind;
use reach_core::servo::{Centring, IntrinsicsMode, ServoConfig};
use reach_launcher::lockstep::{self, Limits};
use reach_sim::metrics::{self, Evaluation, TrackingError, percentile};
use reach_sim::scenario::Scenario;
use std::fmt::Write as _;
use std::path::Path;

/// The steady state: the last seconds of each run.
const STEADY_S: f64 = 2.0;

/// One run's verdict.
#[derive(Debug, Clone, serde::Serialize)]
struct Outcome {
    seed: u64,
    law: String,
    speed_m_s: f64,
    yaw_rad_s: f64,
    profile: String,
    /// Converged relative to the face and held to the end, stripe on the
    /// face throughout (method.md §8 on the moving face).
    success: bool,
    failure: Option<String>,
    steady: TrackingError,
    /// The plain law's expected lag nᵀV/λ_t at the end, m (signed).
    expected_lag_m: f64,
    /// Straightness in the object's frame towards the pose it converged
    /// to (start of the servo phase to its last sample).
    straightness_to_final: f64,
    /// And towards the taught goal pose (centring moves the end off it).
    straightness_to_goal: f64,
    unreachable_steps: u64,
    filter_resets: u64,
    error: Option<String>,
}

/// The case with its part moving only along the face's normal, at the
/// velocity's component there, and not turning: a face the plain law keeps
/// under the stripe, so that its lag nᵀV/λ_t shows.
fn along_normal(s: &Scenario) -> Scenario {
    let mut s = s.clone();
    let n = nalgebra::Vector3::from(s.goal.normal_in_goal).normalize();
    if let Some(m) = s.object.motion.as_mut() {
        let v = nalgebra::Vector3::from(m.velocity_m_s);
        m.velocity_m_s = (n * n.dot(&v)).into();
        m.angular_velocity_rad_s = [0.0; 3];
    }
    s
}

/// How much of the tracking a run uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Tracking {
    /// Feed-forward of the whole motion, and centring.
    Full,
    /// Neither: the plain law.
    None,
}

/// What each law's centring drives, the better of the two for it by
/// success over these cases (docs/moving.md, "Centring"): IBVS the
/// crossing, which keeps its stripe on the face (its own motion carries the
/// crossing across the face faster than a camera-centre target takes it
/// back); the quaternion law and IBVS with the Kalman-filter matrix the
/// camera centre.
const fn centring_for(law: ControllerKind) -> Centring {
    match law {
        ControllerKind::Ibvs => Centring::Crossing,
        ControllerKind::Quaternion | ControllerKind::IbvsKf => Centring::Camera,
    }
}

fn config(s: &Scenario, law: ControllerKind, track: Tracking) -> Result<ServoConfig, String> {
    let mut cfg = reach_launcher::daemon_config::servo_config(s, law, IntrinsicsMode::Known)
        .map_err(|e| e.to_string())?;
    cfg.motion.feedforward = track != Tracking::None;
    cfg.motion.feedforward_normal = track == Tracking::Full;
    cfg.goal.centre_on_face = track != Tracking::None;
    cfg.goal.centring = centring_for(law);
    Ok(cfg)
}

/// The plain law's steady lag, nᵀV/λ_t, at a truth sample (n the face
/// normal in the world, away from the camera; V the object's velocity).
fn expected_lag(s: &Scenario, t: &SimTruth) -> f64 {
    let [w, x, y, z] = t.camera_in_world.orientation_wxyz;
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
    let n_w = q * nalgebra::Vector3::from(t.normal_in_camera);
    n_w.dot(&nalgebra::Vector3::from(t.object_velocity.linear_m_s))
        / s.control.gains.translation_per_s
}

fn run_case(s: &Scenario, law: ControllerKind, track: Tracking, label: &str) -> Outcome {
    let m = s.object.motion.clone().unwrap_or_default();
    let speed = nalgebra::Vector3::from(m.velocity_m_s).norm();
    let mut out = Outcome {
        seed: s.seed,
        law: label.to_owned(),
        speed_m_s: speed,
        yaw_rad_s: m.angular_velocity_rad_s[1],
        profile: m.profile.clone(),
        success: false,
        failure: None,
        steady: TrackingError::default(),
        expected_lag_m: f64::NAN,
        straightness_to_final: f64::NAN,
        straightness_to_goal: f64::NAN,
        unreachable_steps: 0,
        filter_resets: 0,
        error: None,
    };
    let cfg = match config(s, law, track) {
        Ok(c) => c,
        Err(e) => {
            out.error = Some(e);
            return out;
        }
    };
    let limits = Limits::for_scenario(s);
    let mut truth = Vec::with_capacity((s.duration_s * s.control.rate_hz) as usize + 1);
    let mut servo_start = None;
    let result = lockstep::run_observed(s, &cfg, &limits, false, false, |step| {
        truth.push(*step.truth);
        let m = &step.output.report.motion;
        out.unreachable_steps = m.unreachable_steps;
        out.filter_resets = m.resets;
        if servo_start.is_none()
            && matches!(
                step.output.state,
                ipc_types::ServoState::Servoing | ipc_types::ServoState::Converged
            )
        {
            servo_start = Some(truth.len() - 1);
        }
    });
    let eval: Evaluation = match result {
        Ok(e) => e,
        Err(e) => {
            out.error = Some(e.to_string());
            return out;
        }
    };
    out.success = eval.success;
    out.failure = eval
        .failure
        .map(|f| format!("{} at {:.2} s", f.cause.name(), f.at_s));
    let n_goal = nalgebra::Vector3::from(s.goal.normal_in_goal).normalize();
    let end_s = truth
        .last()
        .map_or(0.0, |t| t.header.sim_time_ns as f64 * 1e-9);
    out.steady = metrics::tracking_error(&truth, s.goal.distance_m, &n_goal, end_s - STEADY_S);
    if let Some(last) = truth.last() {
        out.expected_lag_m = expected_lag(s, last);
    }
    let servo = &truth[servo_start.unwrap_or(truth.len())..];
    if let Some(last) = servo.last() {
        out.straightness_to_final =
            metrics::straightness_towards(servo, &metrics::position_in_object(last));
        out.straightness_to_goal =
            metrics::straightness_towards(servo, &nalgebra::Vector3::zeros());
    }
    out
}

/// The stop-and-go transients: after each step of the object's speed, the
/// largest |r − r*| and the time until it stays within 1 mm.
#[derive(Debug, Clone, serde::Serialize)]
struct Transient {
    seed: u64,
    speed_m_s: f64,
    /// Per step (start or stop) after the first convergence: (sim time of
    /// the step, peak |r − r*| m, settling time s or null).
    steps: Vec<(f64, f64, Option<f64>)>,
    success: bool,
}

fn transient(s: &Scenario) -> Result<Transient, String> {
    let cfg = config(s, ControllerKind::Quaternion, Tracking::Full)?;
    let limits = Limits::for_scenario(s);
    let mut truth = Vec::new();
    let eval = lockstep::run_observed(s, &cfg, &limits, false, false, |step| {
        truth.push(*step.truth);
    })
    .map_err(|e| e.to_string())?;
    let m = s.object.motion.clone().unwrap_or_default();
    let half = 0.5 * m.period_s;
    let mut steps = Vec::new();
    let end_s = s.duration_s;
    let mut at = m.start_s + half;
    while at + half <= end_s + 1e-9 {
        let window: Vec<&SimTruth> = truth
            .iter()
            .filter(|t| {
                let ts = t.header.sim_time_ns as f64 * 1e-9;
                ts >= at && ts < at + half
            })
            .collect();
        let err = |t: &SimTruth| (t.distance_m - s.goal.distance_m).abs();
        let peak = window.iter().map(|t| err(t)).fold(0.0, f64::max);
        let settle = window
            .iter()
            .rposition(|t| err(t) > 1e-3)
            .map_or(Some(0.0), |i| {
                window
                    .get(i + 1)
                    .map(|t| t.header.sim_time_ns as f64 * 1e-9 - at)
            });
        steps.push((at, peak, settle));
        at += half;
    }
    Ok(Transient {
        seed: s.seed,
        speed_m_s: nalgebra::Vector3::from(m.velocity_m_s).norm(),
        steps,
        success: eval.success,
    })
}

/// `Servo::step`'s time (ns, per step) with the estimators, feed-forward
/// and centring, and with the estimators off (the servo as before issue
/// 26), [`ROUNDS`] runs of each interleaved in the same process. On the case's
/// part standing still, so that both servos make the same reach: on a
/// moving part the servo without them loses the stripe and its steps turn
/// into cheap refusals.
fn step_times(s: &Scenario) -> Result<StepTimes, String> {
    let mut s = s.clone();
    s.object.motion = None;
    let s = &s;
    let mut t = StepTimes::default();
    for _round in 0..ROUNDS {
        for tracked in [true, false] {
            let track = if tracked {
                Tracking::Full
            } else {
                Tracking::None
            };
            let mut cfg = config(s, ControllerKind::Quaternion, track)?;
            cfg.motion.estimate = tracked;
            let limits = Limits::for_scenario(s);
            let mut run = Vec::new();
            lockstep::run_observed(s, &cfg, &limits, false, true, |step| {
                if let Some(ns) = step.step_ns {
                    run.push(ns);
                }
            })
            .map_err(|e| e.to_string())?;
            run.sort_unstable();
            let (all, medians) = if tracked {
                (&mut t.with, &mut t.with_runs)
            } else {
                (&mut t.without, &mut t.without_runs)
            };
            medians.push(percentile(&run, 0.5));
            all.extend(run);
        }
    }
    t.with.sort_unstable();
    t.without.sort_unstable();
    Ok(t)
}

/// Interleaved runs of each servo.
const ROUNDS: usize = 8;

/// `Servo::step`'s times: every step of every run pooled, and each run's
/// median. This machine (a shared VM) runs the same servo at one of two
/// speeds from run to run (medians near 12 µs or 20 µs), so the pooled
/// median depends on how many runs of each land in the slow mode; the
/// fastest run of each is the least disturbed.
#[derive(Debug, Default)]
struct StepTimes {
    with: Vec<u64>,
    without: Vec<u64>,
    with_runs: Vec<u64>,
    without_runs: Vec<u64>,
}

fn pct_mm(v: &[f64], p: f64) -> f64 {
    percentile(v, p) * 1e3
}

fn finite_sorted(v: impl Iterator<Item = f64>) -> Vec<f64> {
    let mut v: Vec<f64> = v.filter(|x| x.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    v
}

/// Runs the benchmark: `cases` random moving cases from `seed`, written to
/// `out/moving.md` and `out/moving.json`.
pub fn run(cases: usize, seed: u64, out: &Path) -> Result<(), String> {
    std::fs::create_dir_all(out).map_err(|e| e.to_string())?;
    let scenarios: Vec<Scenario> = (0..cases as u64)
        .map(|i| Scenario::random_moving(seed + i))
        .collect();
    let laws: [(ControllerKind, Tracking, &str); 5] = [
        (
            ControllerKind::Quaternion,
            Tracking::Full,
            "quaternion + feed-forward + centring",
        ),
        (
            ControllerKind::Ibvs,
            Tracking::Full,
            "ibvs + feed-forward + centring",
        ),
        (
            ControllerKind::IbvsKf,
            Tracking::Full,
            "ibvs-kf + feed-forward + centring",
        ),
        (
            ControllerKind::Quaternion,
            Tracking::None,
            "quaternion, plain law, the case's motion along the normal only",
        ),
        (
            ControllerKind::Quaternion,
            Tracking::None,
            "quaternion, plain law",
        ),
    ];
    let jobs: Vec<(usize, usize)> = (0..laws.len())
        .flat_map(|l| (0..scenarios.len()).map(move |c| (l, c)))
        .collect();
    let started = std::time::Instant::now();
    let missing = None;
    let results: Vec<Option<Outcome>> = crate::pool::map(&jobs, &missing, |&(l, c)| {
        let (law, track, label) = laws[l];
        if l == 3 {
            Some(run_case(&along_normal(&scenarios[c]), law, track, label))
        } else {
            Some(run_case(&scenarios[c], law, track, label))
        }
    });
    let outcomes: Vec<Outcome> = results.into_iter().flatten().collect();

    // Stop-and-go: ten of the cases with their speed stepping every 4 s.
    let stop_go: Vec<Scenario> = scenarios
        .iter()
        .take(10)
        .map(|s| {
            let mut s = s.clone();
            s.duration_s = 20.0;
            if let Some(m) = s.object.motion.as_mut() {
                m.profile = "stop_and_go".into();
                m.period_s = 8.0;
                m.start_s = 6.0;
                m.angular_velocity_rad_s = [0.0; 3];
            }
            s
        })
        .collect();
    let missing_t = None;
    let transients: Vec<Transient> = crate::pool::map(&stop_go, &missing_t, |s| transient(s).ok())
        .into_iter()
        .flatten()
        .collect();
    let steps = step_times(&scenarios[0])?;
    let wall_s = started.elapsed().as_secs_f64();

    let mut md = String::new();
    let _ = writeln!(
        md,
        "# reach-bench moving ({cases} random-moving cases from seed {seed})\n\n\
         Lockstep, judged by the emulator's truth relative to the moving face \
         (docs/moving.md). Steady state: the last {STEADY_S} s of each 15 s run. \
         The baselines run the comparison's shipped settings with the same \
         feed-forward and centring options as the quaternion law; each law's \
         centring drives the better of the two for it by success on these \
         cases (`servo.goal.centring`): IBVS's the crossing, which keeps its \
         stripe on the face; the quaternion law's and IBVS-KF's the camera \
         centre (docs/moving.md, \"Centring\"). \
         Wall time {wall_s:.0} s.\n"
    );
    let _ = writeln!(
        md,
        "| law | success | steady |r−r*| p50 / p95 / max (mm) | normal max p95 / max (°) | centre offset, last: p50 / p95 / max (mm) | straightness to the end p95 / max | unreachable runs |\n|---|---|---|---|---|---|---|"
    );
    for (_, _, label) in laws {
        let rows: Vec<&Outcome> = outcomes.iter().filter(|o| o.law == label).collect();
        let ok: Vec<&&Outcome> = rows.iter().filter(|o| o.success).collect();
        let dist = finite_sorted(ok.iter().map(|o| o.steady.distance_max_m));
        let normal = finite_sorted(ok.iter().map(|o| o.steady.normal_max_rad.to_degrees()));
        let centre = finite_sorted(ok.iter().map(|o| o.steady.centre_offset_last_m));
        let straight = finite_sorted(ok.iter().map(|o| o.straightness_to_final));
        let unreachable = rows.iter().filter(|o| o.unreachable_steps > 0).count();
        let _ = writeln!(
            md,
            "| {label} | {}/{} | {:.3} / {:.3} / {:.3} | {:.3} / {:.3} | {:.2} / {:.2} / {:.2} | {:.4} / {:.4} | {unreachable} |",
            ok.len(),
            rows.len(),
            pct_mm(&dist, 0.5),
            pct_mm(&dist, 0.95),
            pct_mm(&dist, 1.0),
            percentile(&normal, 0.95),
            percentile(&normal, 1.0),
            pct_mm(&centre, 0.5),
            pct_mm(&centre, 0.95),
            pct_mm(&centre, 1.0),
            percentile(&straight, 0.95),
            percentile(&straight, 1.0),
        );
    }
    // The plain law's lag against nᵀV/λ_t, on the cases' motion along the
    // normal, where it held the face to the end.
    let lagging: Vec<&Outcome> = outcomes
        .iter()
        .filter(|o| {
            // Held to the end: lagging, it never converges (timed out),
            // but neither lost the stripe nor diverged.
            o.law == laws[3].2
                && o.steady.samples > 0
                && o.failure
                    .as_deref()
                    .is_none_or(|f| f.starts_with("timed-out"))
        })
        .collect();
    let lag_ratio = finite_sorted(
        lagging
            .iter()
            .filter(|o| o.expected_lag_m.abs() > 0.005)
            .map(|o| o.steady.distance_mean_m / o.expected_lag_m),
    );
    let lag_mm = finite_sorted(lagging.iter().map(|o| o.steady.distance_mean_m.abs()));
    let plain_lost = outcomes
        .iter()
        .filter(|o| {
            o.law == laws[4].2
                && o.failure
                    .as_deref()
                    .is_some_and(|f| f.starts_with("stripe-lost"))
        })
        .count();
    let _ = writeln!(
        md,
        "\nThe plain law's lag, on the same cases with the part moving along the face's normal \
         only (the velocity's component there, no yaw): its steady \
         |mean r − r*| p50 {:.1} mm, p95 {:.1} mm, max {:.1} mm over the {} cases it held to the end \
         without losing the stripe or diverging; \
         over nᵀV/λ_t where that is over 5 mm ({} cases): p5 {:.3}, p50 {:.3}, p95 {:.3}. \
         The plain law (no feed-forward, no centring) lost the stripe on {plain_lost} of {cases} \
         cases (a face sliding sideways carries it off).\n",
        percentile(&lag_mm, 0.5) * 1e3,
        percentile(&lag_mm, 0.95) * 1e3,
        percentile(&lag_mm, 1.0) * 1e3,
        lagging.len(),
        lag_ratio.len(),
        percentile(&lag_ratio, 0.05),
        percentile(&lag_ratio, 0.5),
        percentile(&lag_ratio, 0.95),
    );
    let failures: Vec<String> = outcomes
        .iter()
        .filter(|o| !o.success && o.law != laws[3].2 && o.law != laws[4].2)
        .map(|o| {
            format!(
                "- seed {} ({}, {:.3} m/s, yaw {:.3} rad/s, {}): {}",
                o.seed,
                o.law,
                o.speed_m_s,
                o.yaw_rad_s,
                o.profile,
                o.failure
                    .clone()
                    .or_else(|| o.error.clone())
                    .unwrap_or_default()
            )
        })
        .collect();
    if !failures.is_empty() {
        let _ = writeln!(
            md,
            "Failures of the tracking laws:\n\n{}\n",
            failures.join("\n")
        );
    }
    let _ = writeln!(
        md,
        "## Stop-and-go (quaternion + feed-forward + centring)\n\n\
         Ten of the cases with the speed on for 4 s and off for 4 s from 6 s (no yaw). \
         Per step: the peak |r − r*| in the 4 s after it and the time until it stays within 1 mm.\n\n\
         | seed | speed (m/s) | success | steps: peak (mm) / settling (s) |\n|---|---|---|---|"
    );
    for t in &transients {
        let steps: Vec<String> = t
            .steps
            .iter()
            .map(|(at, peak, settle)| {
                format!(
                    "{at:.0} s: {:.2} / {}",
                    peak * 1e3,
                    settle.map_or("not settled".into(), |s| format!("{s:.2}"))
                )
            })
            .collect();
        let _ = writeln!(
            md,
            "| {} | {:.3} | {} | {} |",
            t.seed,
            t.speed_m_s,
            t.success,
            steps.join("; ")
        );
    }
    let (with, without) = (&steps.with, &steps.without);
    let (m_with, m_without) = (percentile(with, 0.5), percentile(without, 0.5));
    let best = |runs: &[u64]| runs.iter().copied().min().unwrap_or(0);
    let (b_with, b_without) = (best(&steps.with_runs), best(&steps.without_runs));
    let _ = writeln!(
        md,
        "\n## `Servo::step` with the estimators\n\n\
         Seed {}'s case with its part standing still (both servos then make the same reach), \
         {ROUNDS} interleaved lockstep runs each, {} and {} steps, with the estimators, \
         feed-forward and centring against without them (`servo.motion.estimate = false`, \
         the servo as before issue 26). Fastest run's median: {} ns against {} ns, ratio {:.3}. \
         All steps pooled: median {} ns against {} ns, ratio {:.3}; p99 {} ns / {} ns. \
         Each run's median (ns), with: {:?}; without: {:?} (this shared machine runs the same \
         servo at one of two speeds from run to run, so the pooled median depends on how \
         many runs land in the slow one).",
        scenarios[0].seed,
        with.len(),
        without.len(),
        b_with,
        b_without,
        b_with as f64 / b_without.max(1) as f64,
        m_with,
        m_without,
        m_with as f64 / m_without.max(1) as f64,
        percentile(with, 0.99),
        percentile(without, 0.99),
        steps.with_runs,
        steps.without_runs,
    );
    std::fs::write(out.join("moving.md"), &md).map_err(|e| e.to_string())?;
    let json = serde_json::json!({
        "cases": cases,
        "seed": seed,
        "wall_s": wall_s,
        "outcomes": outcomes,
        "stop_and_go": transients,
        "step_ns": {
            "with_estimators": {"p50": m_with, "p99": percentile(with, 0.99), "n": with.len(), "run_p50": steps.with_runs, "fastest_run_p50": b_with},
            "without": {"p50": m_without, "p99": percentile(without, 0.99), "n": without.len(), "run_p50": steps.without_runs, "fastest_run_p50": b_without},
        },
    });
    std::fs::write(
        out.join("moving.json"),
        serde_json::to_string_pretty(&json).map_err(|e| e.to_string())?,
    )
    .map_err(|e| e.to_string())?;
    print!("{md}");
    Ok(())
}
