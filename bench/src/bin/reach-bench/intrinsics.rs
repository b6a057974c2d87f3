//! `reach-bench intrinsics [--cases N] [--seed S]`: unknown intrinsics, the
//! second round (method.md §6). On the `paper` scenario and N seeded
//! workcell-like cases with every intrinsic 30 % off, in lockstep on all
//! cores, each case flown three ways: the intrinsics known, self-calibrated
//! (`ekf`: designed excitation, multi-start solver, stop by the bound), and
//! the paper's adaptive law. For every self-calibration it reports the
//! acquisition time, σ̂'s error against the truth, the solver's own bound,
//! and, independently, the Cramér–Rao bound of the trajectory actually
//! flown, evaluated at the true intrinsics and the true face from the
//! measured line covariances, so a miss reads as the estimator's or the
//! trajectory's. Final errors are the ground truth's, averaged over the
//! last second of the same servo duration after acquisition in every mode.
//! Writes bench/results/intrinsics.{md,json}.

use ipc_types::{MAX_SHEETS, ServoState};
use nalgebra::{UnitQuaternion, Vector3};
use reach_core::camera::Intrinsics;
use reach_core::control::ControllerKind;
use reach_core::intrinsics::Verdict;
use reach_core::intrinsics::excitation::Excitation;
use reach_core::intrinsics::model::{
    Face, Information, Pose, accumulate, intrinsics_bound, predict_with_jacobian,
    relative_eigenvalues, tangent_basis,
};
use reach_core::servo::IntrinsicsMode;
use reach_core::sheet::LightSheet;
use reach_launcher::lockstep::{self, Limits};
use reach_sim::Simulator;
use reach_sim::metrics;
use reach_sim::rng::Rng;
use reach_sim::scenario::Scenario;
use serde_json::json;
use std::fmt::Write as _;
use std::path::Path;

/// What one run of one mode gave.
#[derive(Debug, Clone, Default)]
struct Outcome {
    /// Self-calibration: from the designed motion's start to its verdict, s.
    acquisition_s: Option<f64>,
    verdict: Option<&'static str>,
    /// σ̂ when the servo phase began (or at the verdict), and at the end.
    sigma_at_servo: Option<[f64; 4]>,
    sigma_final: [f64; 4],
    /// The solver's bound at its verdict, relative, worst intrinsic.
    solver_bound: Option<f64>,
    /// The trajectory's Cramér–Rao bound at the truth, relative, per intrinsic.
    truth_bound: Option<[f64; 4]>,
    /// Smallest eigenvalue of the trajectory's relative information.
    min_eigenvalue: Option<f64>,
    chi2_per_dof: Option<f64>,
    excitation: Option<Excitation>,
    /// Times the flight shrank the motion (a stripe nearing an edge).
    shrinks: u32,
    servo_start_s: Option<f64>,
    converged_s: Option<f64>,
    /// Mean over the last second of the servo window: position (m), normal
    /// angle (rad), |τ − 1|, |θ − θ*| (rad), |ρ − ρ*| (px).
    final_errors: Option<[f64; 5]>,
    success: bool,
}

/// The true face and sheets of a scenario, for the trajectory's bound.
struct TruthModel {
    k: Intrinsics,
    face: Face,
    sheets: Vec<LightSheet>,
}

fn truth_model(s: &Scenario) -> Result<TruthModel, String> {
    let w = s.world().map_err(|e| e.to_string())?;
    let sheets = s
        .sheets
        .iter()
        .enumerate()
        .map(|(i, c)| {
            reach_core::sheet::LightSheet::from_spec(c, &format!("sheets[{i}]"))
                .map_err(|e| e.to_string())
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(TruthModel {
        k: Intrinsics::from_array(s.camera.intrinsics),
        face: Face {
            normal: w.face_normal,
            offset: w.face_offset,
        },
        sheets,
    })
}

fn pose_of(p: &ipc_types::Pose) -> Pose {
    let q = p.orientation_wxyz;
    Pose {
        orientation: UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            q[0], q[1], q[2], q[3],
        )),
        centre: Vector3::from(p.position_m),
    }
}

/// Servo duration after acquisition over which every mode is judged.
fn servo_window_s(s: &Scenario) -> f64 {
    // Nine time constants of the translation law: convergence and the
    // settle after it (the workcell's λ = 0.5: 18 s; the paper's 0.1: 90 s).
    (9.0 / s.control.gains.translation_per_s).clamp(12.0, 100.0)
}

fn run_mode(s: &Scenario, mode: IntrinsicsMode) -> Result<Outcome, String> {
    let cfg = reach_launcher::daemon_config::servo_config(s, ControllerKind::Quaternion, mode)
        .map_err(|e| e.to_string())?;
    let model = truth_model(s)?;
    let basis = tangent_basis(&model.face.normal);
    let window = servo_window_s(s);
    let limits = Limits {
        time_limit_s: cfg.ekf.max_acquire_s + 10.0 + window,
        ..Limits::for_scenario(s)
    };
    let n_goal = Vector3::from(s.goal.normal_in_goal).normalize();
    let mut o = Outcome::default();
    let mut info = Information::zeros();
    let mut acquiring_since: Option<f64> = None;
    let mut sums = [0.0; 5];
    let mut count = 0usize;
    let evaluation = lockstep::run_observed(s, &cfg, &limits, false, false, |step| {
        let (t, out) = (step.truth, step.output);
        let now = t.header.sim_time_ns as f64 * 1e-9;
        let calibration = step.servo.self_calibration();
        if let Some((_, Some(flight))) = calibration {
            if o.excitation.is_none() {
                o.excitation = Some(flight.excitation);
                acquiring_since = Some(flight.started_s);
            }
            o.shrinks = flight.shrinks;
        }
        let collecting = calibration.is_some_and(|(c, _)| c.verdict() == Verdict::Collecting);
        if collecting && out.rejection.is_none() {
            let pose = pose_of(&t.camera_in_world);
            for (sheet, cov) in model.sheets.iter().zip(&out.report.line_covariance) {
                if let (Some(w), Some((_, row))) = (
                    cov.try_inverse(),
                    predict_with_jacobian(&model.k, &model.face, &basis, sheet, &pose),
                ) {
                    accumulate(&mut info, &row, &w, 1.0);
                }
            }
        }
        let done = calibration
            .map(|(c, _)| c.verdict())
            .filter(|v| *v != Verdict::Collecting);
        if let (Some(v), None) = (done, o.verdict) {
            let (c, _) = calibration.expect("a verdict has a calibration");
            o.verdict = Some(match v {
                Verdict::Identified => "identified",
                _ => "not identifiable",
            });
            o.acquisition_s = acquiring_since.map(|a| now - a);
            o.solver_bound = Some(c.bound().iter().fold(0.0, |m, b| f64::max(m, *b)));
            o.chi2_per_dof = Some(c.chi2_per_dof());
            o.sigma_at_servo = Some(c.intrinsics().to_array());
            o.truth_bound = Some(intrinsics_bound(&info, &model.k));
            let r = model
                .face
                .in_camera(&pose_of(&t.camera_in_world))
                .map_or(1.0, |x| x.1);
            o.min_eigenvalue = Some(relative_eigenvalues(&info, &model.k, r)[0]);
        }
        if o.servo_start_s.is_none()
            && matches!(out.state, ServoState::Servoing | ServoState::Converged)
        {
            o.servo_start_s = Some(now);
            if o.sigma_at_servo.is_none() {
                o.sigma_at_servo = Some(out.report.intrinsics);
            }
        }
        if let Some(start) = o.servo_start_s
            && now > start + window - 1.0
            && now <= start + window
        {
            let e = metrics::final_error(t, &n_goal);
            let n = t.sheet_count as usize;
            let worst = |off: usize| {
                (0..n.min(MAX_SHEETS))
                    .map(|i| (t.features[2 * i + off] - t.features_goal[2 * i + off]).abs())
                    .fold(0.0, f64::max)
            };
            for (acc, v) in sums.iter_mut().zip([
                e.position_m,
                e.normal_angle_rad,
                e.tau.abs(),
                worst(0),
                worst(1),
            ]) {
                *acc += v;
            }
            count += 1;
        }
        o.sigma_final = out.report.intrinsics;
    })
    .map_err(|e| e.to_string())?;
    o.converged_s = evaluation.convergence_time_s;
    o.success = evaluation.success;
    if count > 0 {
        o.final_errors = Some(sums.map(|x| x / count as f64));
    }
    Ok(o)
}

fn worst_relative(est: &[f64; 4], truth: &[f64; 4]) -> f64 {
    est.iter()
        .zip(truth)
        .map(|(e, t)| ((e - t) / t).abs())
        .fold(0.0, f64::max)
}

/// The cases: `paper` first, then N random workcell-like ones with every
/// intrinsic 30 % off (each way at random).
fn cases(n: usize, seed: u64) -> Result<Vec<Scenario>, String> {
    let paper = Scenario::from_toml(Scenario::bundled("paper").ok_or("no paper scenario")?)
        .map_err(|e| e.to_string())?;
    // The paper's rig twice: at its configured tolerance (a 1 % one-sigma
    // bound, for the 2 % target), and at the loosest the 2 % target admits
    // (a 2 % one-sigma bound): the best reach its motion allows.
    let mut loose = paper.clone();
    loose.name = "paper-tolerance-2pct".into();
    loose.control.intrinsics_tolerance_fraction = 0.02;
    let mut out = vec![paper, loose];
    for s in (seed..)
        .map(Scenario::random_workcell)
        .filter(|s| Simulator::new(s.clone()).is_ok())
        .take(n)
    {
        let mut s = s;
        let mut rng = Rng::new(s.seed + 1000);
        let mut nominal = s.camera.intrinsics;
        for v in &mut nominal {
            *v *= if rng.uniform() < 0.5 { 0.7 } else { 1.3 };
        }
        s.camera.nominal_intrinsics = nominal;
        out.push(s);
    }
    Ok(out)
}

const MODES: [IntrinsicsMode; 3] = [
    IntrinsicsMode::Known,
    IntrinsicsMode::Ekf,
    IntrinsicsMode::Paper,
];

fn run_all(
    jobs: &[(usize, IntrinsicsMode)],
    scenarios: &[Scenario],
) -> Vec<Result<Outcome, String>> {
    crate::pool::map(jobs, &Err("not run".into()), |&(case, mode)| {
        run_mode(&scenarios[case], mode)
    })
}

fn pct(x: Option<f64>) -> String {
    x.map_or("–".into(), |v| {
        if v.is_finite() {
            format!("{:.3}", 100.0 * v)
        } else {
            "∞".into()
        }
    })
}

fn errors_text(e: Option<[f64; 5]>) -> String {
    e.map_or("–".into(), |e| {
        format!(
            "{:.3} / {:.4} / {:.1e}",
            1e3 * e[0],
            e[1].to_degrees(),
            e[2]
        )
    })
}

fn excitation_text(e: Option<Excitation>) -> String {
    e.map_or("–".into(), |e| {
        format!(
            "roll {:.0}°, tilt {:.0}°/{:.0}°, {:.2} Hz",
            e.roll_rad.to_degrees(),
            e.tilt_rad[0].to_degrees(),
            e.tilt_rad[1].to_degrees(),
            e.rate_hz
        )
    })
}

/// Whether `ekf`'s final errors (position, normal, τ) are within 2× the
/// known run's. A floor of a tenth of the scene's tolerances keeps noise at
/// the 1e-5 level from deciding: position 1 % of the goal distance × 0.1,
/// normal 0.01°, τ 1e-4.
fn within_twice(ekf: &[f64; 5], known: &[f64; 5], goal_distance_m: f64) -> bool {
    let floors = [1e-3 * goal_distance_m, 0.01f64.to_radians(), 1e-4];
    (0..3).all(|i| ekf[i] <= 2.0 * known[i].max(floors[i]))
}

fn json_outcome(o: &Outcome, truth: &[f64; 4]) -> serde_json::Value {
    json!({
        "acquisition_s": o.acquisition_s,
        "verdict": o.verdict,
        "sigma_at_servo": o.sigma_at_servo,
        "sigma_error_at_servo": o.sigma_at_servo.map(|s| worst_relative(&s, truth)),
        "sigma_final": o.sigma_final,
        "sigma_error_final": worst_relative(&o.sigma_final, truth),
        "solver_bound": o.solver_bound.filter(|b| b.is_finite()),
        "truth_bound": o.truth_bound.map(|b| b.map(|x| if x.is_finite() { x } else { -1.0 })),
        "min_relative_eigenvalue": o.min_eigenvalue,
        "chi2_per_dof": o.chi2_per_dof,
        "excitation": o.excitation.map(|e| json!({
            "roll_rad": e.roll_rad, "tilt_rad": e.tilt_rad, "rate_hz": e.rate_hz,
            "predicted_bound_one_period": e.predicted_bound,
        })),
        "excitation_shrinks": o.shrinks,
        "servo_start_s": o.servo_start_s,
        "converged_s": o.converged_s,
        "success": o.success,
        "final_errors": o.final_errors.map(|e| json!({
            "position_m": e[0], "normal_rad": e[1], "tau": e[2], "theta_rad": e[3], "rho_px": e[4],
        })),
    })
}

/// Runs the benchmark and writes intrinsics.{md,json} into `out`.
///
/// # Errors
/// When a case cannot be built or the results cannot be written.
pub fn run(n: usize, seed: u64, out: &Path) -> Result<(), String> {
    let scenarios = cases(n, seed)?;
    let jobs: Vec<(usize, IntrinsicsMode)> = (0..scenarios.len())
        .flat_map(|c| MODES.map(|m| (c, m)))
        .collect();
    // (The loose paper case runs all three modes too, to keep the indices
    // simple; only its `ekf` row is reported.)
    let began = std::time::Instant::now();
    let results = run_all(&jobs, &scenarios);
    let elapsed = began.elapsed().as_secs_f64();
    let get = |c: usize, m: usize| -> Result<&Outcome, String> {
        results[3 * c + m]
            .as_ref()
            .map_err(|e| format!("{} {}: {e}", scenarios[c].name, MODES[m].name()))
    };
    let mut md = String::from("# Unknown intrinsics, second round (`reach-bench intrinsics`)\n\n");
    let _ = writeln!(
        md,
        "{} runs in lockstep on all cores, {elapsed:.0} s. Every case flown three ways: the \
         intrinsics known, self-calibrated (`ekf`: Ds-optimal excitation, multi-start solver, \
         acquisition ended by the Cramér–Rao bound), and the paper's adaptive law. \
         \"CRB at truth\" is the bound of the trajectory actually flown during acquisition, \
         evaluated at the true intrinsics and face from the measured line covariances \
         (independent of the estimator); \"solver bound\" is the estimator's own at its \
         verdict. Final errors: ground truth, mean over the last second of {:.0} s \
         (workcell; `paper`: {:.0} s) of servoing after acquisition, in every mode; \
         position mm / normal ° / |τ − 1|. Percentages are the worst intrinsic, relative \
         to its true value.\n",
        jobs.len(),
        servo_window_s(&scenarios[scenarios.len().min(3) - 1]),
        servo_window_s(&scenarios[0]),
    );
    let mut json_cases = Vec::new();
    // The paper scenario.
    let paper = &scenarios[0];
    let truth = paper.camera.intrinsics;
    let _ = writeln!(
        md,
        "## `paper` (true {truth:?}, nominal {:?}, noise-free, 20 × 20 image)\n",
        paper.camera.nominal_intrinsics
    );
    let _ = writeln!(
        md,
        "| mode | verdict | acquisition s | σ̂ error % | solver bound % | CRB at truth % | excitation | converged s | final pos / normal / τ |\n|---|---|---|---|---|---|---|---|---|"
    );
    for (c, label) in [(0, "1 %"), (1, "2 %")] {
        for (m, mode) in MODES.iter().enumerate() {
            if c == 1 && *mode != IntrinsicsMode::Ekf {
                continue;
            }
            let o = get(c, m)?;
            let _ = writeln!(
                md,
                "| {}{} | {} | {} | {} | {} | {} | {} | {} | {} |",
                mode.name(),
                if *mode == IntrinsicsMode::Ekf {
                    format!(" (tolerance {label})")
                } else {
                    String::new()
                },
                o.verdict.unwrap_or("–"),
                o.acquisition_s.map_or("–".into(), |a| format!("{a:.2}")),
                pct(Some(worst_relative(
                    &o.sigma_at_servo.unwrap_or(o.sigma_final),
                    &truth
                ))),
                pct(o.solver_bound),
                pct(o
                    .truth_bound
                    .map(|b| b.iter().fold(0.0, |m, x| f64::max(m, *x)))),
                excitation_text(o.excitation),
                o.converged_s.map_or("–".into(), |c| format!("{c:.1}")),
                errors_text(o.final_errors),
            );
        }
    }
    json_cases.push(json!({
        "name": paper.name, "truth": truth, "nominal": paper.camera.nominal_intrinsics,
        "known": json_outcome(get(0, 0)?, &truth),
        "ekf": json_outcome(get(0, 1)?, &truth),
        "ekf_tolerance_2pct": json_outcome(get(1, 1)?, &truth),
        "paper_law": json_outcome(get(0, 2)?, &truth),
    }));
    // The random cases.
    let _ = writeln!(
        md,
        "\n## {n} workcell-like cases, every intrinsic 30 % off\n\n| case | verdict | acquisition s | σ̂ error % | solver bound % | CRB at truth % | min eig | excitation | ekf final | known final | ≤ 2× known | paper law σ̂ error % / final pos mm |\n|---|---|---|---|---|---|---|---|---|---|---|---|"
    );
    let (mut sigma_ok, mut both_ok, mut acq) = (0usize, 0usize, Vec::new());
    for c in 2..scenarios.len() {
        let s = &scenarios[c];
        let truth = s.camera.intrinsics;
        let (known, ekf, law) = (get(c, 0)?, get(c, 1)?, get(c, 2)?);
        let err = ekf.sigma_at_servo.map(|x| worst_relative(&x, &truth));
        let ok_sigma = ekf.verdict == Some("identified") && err.is_some_and(|e| e <= 0.02);
        let ok_reach = matches!((ekf.final_errors, known.final_errors),
            (Some(e), Some(k)) if within_twice(&e, &k, s.goal.distance_m));
        sigma_ok += usize::from(ok_sigma);
        both_ok += usize::from(ok_sigma && ok_reach);
        if let Some(a) = ekf.acquisition_s {
            acq.push(a);
        }
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} / {} |",
            s.name,
            ekf.verdict.unwrap_or("–"),
            ekf.acquisition_s.map_or("–".into(), |a| format!("{a:.2}")),
            pct(err),
            pct(ekf.solver_bound),
            pct(ekf
                .truth_bound
                .map(|b| b.iter().fold(0.0, |m, x| f64::max(m, *x)))),
            ekf.min_eigenvalue
                .map_or("–".into(), |v| format!("{v:.1e}")),
            excitation_text(ekf.excitation),
            errors_text(ekf.final_errors),
            errors_text(known.final_errors),
            if ok_sigma && ok_reach { "yes" } else { "no" },
            pct(Some(worst_relative(&law.sigma_final, &truth))),
            law.final_errors
                .map_or("–".into(), |e| format!("{:.2}", 1e3 * e[0])),
        );
        json_cases.push(json!({
            "name": s.name, "truth": truth, "nominal": s.camera.nominal_intrinsics,
            "sigma_within_2pct": ok_sigma, "within_2x_known": ok_reach,
            "known": json_outcome(known, &truth),
            "ekf": json_outcome(ekf, &truth),
            "paper_law": json_outcome(law, &truth),
        }));
    }
    acq.sort_by(f64::total_cmp);
    let median = acq.get(acq.len() / 2).copied();
    let worst = acq.last().copied();
    let _ = writeln!(
        md,
        "\n**Targets.** σ̂ within 2 % of the truth (and identified): {sigma_ok}/{n} (target ≥ 19/{n}); \
         of those, final errors within 2× the known run's: {both_ok}/{n}. Acquisition time: \
         median {} s, worst {} s ({} cases with a verdict).",
        median.map_or("–".into(), |m| format!("{m:.2}")),
        worst.map_or("–".into(), |m| format!("{m:.2}")),
        acq.len()
    );
    let summary = json!({
        "cases": n, "seed": seed, "runs": jobs.len(), "elapsed_s": elapsed,
        "sigma_within_2pct": sigma_ok, "within_2pct_and_2x_known": both_ok,
        "acquisition_s": { "median": median, "worst": worst },
        "results": json_cases,
    });
    print!("{md}");
    std::fs::create_dir_all(out).map_err(|e| e.to_string())?;
    std::fs::write(out.join("intrinsics.md"), md).map_err(|e| e.to_string())?;
    std::fs::write(
        out.join("intrinsics.json"),
        serde_json::to_string_pretty(&summary).map_err(|e| e.to_string())?,
    )
    .map_err(|e| e.to_string())
}
