//! `reach-bench compare`: the paper's Table 3, fairly (method.md §8). Every
//! controller runs the same cases in lockstep (reach_launcher::lockstep:
//! the simulator and `Servo::step` as reachd runs it), judged from the
//! ground truth; a failed run is counted as failed, never averaged in.
//! `--tune` sweeps each baseline's settings on tuning seeds that are never
//! evaluated, so the defaults the comparison uses were chosen fairly.

use ipc_types::SimTruth;
use reach_core::control::{ControllerKind, IbvsVariant, KfConfig};
use reach_core::servo::{IntrinsicsMode, RotationError, ServoConfig};
use reach_launcher::lockstep::{self, Limits, RunRecord};
use reach_sim::Simulator;
use reach_sim::metrics::{Evaluation, percentile};
use reach_sim::scenario::Scenario;
use std::fmt::Write as _;
use std::path::Path;

/// Which cases belong to a set of the report.
type CaseFilter = dyn Fn(&str) -> bool;

/// One row of the table: a controller with its settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Variant {
    /// Name in reports.
    pub name: &'static str,
    controller: ControllerKind,
    rotation_error: RotationError,
    ibvs: IbvsVariant,
    /// IBVS gain relative to λ_t (1: the same gain as the quaternion law).
    gain_factor: f64,
    kf: Option<KfConfig>,
}

impl Variant {
    const fn new(name: &'static str, controller: ControllerKind) -> Self {
        Self {
            name,
            controller,
            rotation_error: RotationError::RangeCompensated,
            ibvs: IbvsVariant::Desired,
            gain_factor: 1.0,
            kf: None,
        }
    }

    /// The rows of the comparison, with the shipped defaults.
    #[must_use]
    pub const fn rows() -> [Self; 5] {
        let mut paper = Self::new(
            "quaternion (paper's rotation error)",
            ControllerKind::Quaternion,
        );
        paper.rotation_error = RotationError::Paper;
        let mut current = Self::new("ibvs (current L)", ControllerKind::Ibvs);
        current.ibvs = IbvsVariant::Current;
        [
            Self::new("quaternion", ControllerKind::Quaternion),
            paper,
            Self::new("ibvs (desired L*)", ControllerKind::Ibvs),
            current,
            Self::new("ibvs-kf", ControllerKind::IbvsKf),
        ]
    }

    /// The servo config of this row for `scenario`.
    fn config(&self, scenario: &Scenario) -> Result<ServoConfig, String> {
        let mut cfg = reach_launcher::daemon_config::servo_config(
            scenario,
            self.controller,
            IntrinsicsMode::Known,
        )
        .map_err(|e| e.to_string())?;
        cfg.rotation_error = self.rotation_error;
        cfg.ibvs_variant = self.ibvs;
        if self.controller != ControllerKind::Quaternion {
            cfg.gains.translation_per_s *= self.gain_factor;
        }
        if let Some(kf) = self.kf {
            cfg.kf = kf;
        }
        Ok(cfg)
    }
}

/// The cases: `paper`, `workcell`, then seeded random workcell cases the
/// simulator accepts (a start whose stripe is on the face), from `seed`.
fn cases(n: usize, seed: u64) -> Vec<Scenario> {
    let mut out = vec![
        Scenario::load("paper", None).expect("bundled"),
        Scenario::load("workcell", None).expect("bundled"),
    ];
    out.extend(random_cases(n, seed));
    out
}

fn random_cases(n: usize, seed: u64) -> Vec<Scenario> {
    (seed..)
        .map(Scenario::random_workcell)
        .filter(|s| Simulator::new(s.clone()).is_ok())
        .take(n)
        .collect()
}

/// Runs every (case, variant) job on all cores; results in job order.
fn run_all(
    jobs: &[(Scenario, Variant)],
    keep: impl Fn(&Scenario) -> bool + Sync,
) -> Vec<Result<(Evaluation, Option<RunRecord>), String>> {
    crate::pool::map(jobs, &Err("not run".into()), |(scenario, variant)| {
        let r = variant.config(scenario).and_then(|cfg| {
            lockstep::run(scenario, &cfg, &Limits::for_scenario(scenario), false)
                .map_err(|e| e.to_string())
        });
        r.map(|rec| (rec.evaluation, keep(scenario).then_some(rec)))
    })
}

/// Mean, sample standard deviation and worst (largest) of `x`.
fn stats(x: &[f64]) -> (f64, f64, f64) {
    if x.is_empty() {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    let n = x.len() as f64;
    let mean = x.iter().sum::<f64>() / n;
    let var = if x.len() > 1 {
        x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (mean, var.sqrt(), x.iter().copied().fold(f64::MIN, f64::max))
}

/// The figures of one variant over a set of cases.
#[derive(Debug, Clone, serde::Serialize)]
struct Aggregate {
    variant: String,
    cases: usize,
    successes: usize,
    failures: std::collections::BTreeMap<&'static str, usize>,
    /// (mean, sd, worst) over the successful runs.
    convergence_time_s: (f64, f64, f64),
    servo_time_s: (f64, f64, f64),
    straightness: (f64, f64, f64),
    tracking_error_m: (f64, f64, f64),
    final_position_err_m: (f64, f64, f64),
    final_orientation_err_deg: (f64, f64, f64),
    final_normal_err_deg: (f64, f64, f64),
}

fn aggregate(name: &str, runs: &[&Evaluation]) -> Aggregate {
    let ok: Vec<&&Evaluation> = runs.iter().filter(|e| e.success).collect();
    let pick = |f: &dyn Fn(&Evaluation) -> f64| -> (f64, f64, f64) {
        stats(&ok.iter().map(|e| f(e)).collect::<Vec<_>>())
    };
    let mut failures = std::collections::BTreeMap::new();
    for e in runs {
        if let Some(f) = e.failure {
            *failures.entry(f.cause.name()).or_insert(0) += 1;
        }
    }
    Aggregate {
        variant: name.to_string(),
        cases: runs.len(),
        successes: ok.len(),
        failures,
        convergence_time_s: pick(&|e| e.convergence_time_s.unwrap_or(f64::NAN)),
        servo_time_s: pick(&|e| {
            e.convergence_time_s.unwrap_or(f64::NAN) - e.servo_start_s.unwrap_or(0.0)
        }),
        straightness: pick(&|e| e.path.straightness),
        tracking_error_m: pick(&|e| e.path.mean_deviation_m),
        final_position_err_m: pick(&|e| e.final_error.position_m),
        final_orientation_err_deg: pick(&|e| e.final_error.orientation_rad.to_degrees()),
        final_normal_err_deg: pick(&|e| e.final_error.normal_angle_rad.to_degrees()),
    }
}

/// `Servo::step` time per controller on `workcell`, one thread, nothing
/// else running: (median, p99, max) in µs.
fn step_times(rows: &[Variant]) -> Result<Vec<(f64, f64, f64)>, String> {
    let scenario = Scenario::load("workcell", None).map_err(|e| e.to_string())?;
    let mut out = Vec::new();
    for v in rows {
        let cfg = v.config(&scenario)?;
        let mut ns = Vec::new();
        // Three runs, so one scheduling hiccup does not decide the p99.
        for _ in 0..3 {
            let rec = lockstep::run(&scenario, &cfg, &Limits::for_scenario(&scenario), true)
                .map_err(|e| e.to_string())?;
            ns.extend(rec.step_ns);
        }
        ns.sort_unstable();
        let us = |p: f64| percentile(&ns, p) as f64 * 1e-3;
        out.push((us(0.5), us(0.99), us(1.0)));
    }
    Ok(out)
}

fn fmt3((m, sd, w): (f64, f64, f64), scale: f64, digits: usize) -> String {
    if m.is_nan() {
        return "–".into();
    }
    format!(
        "{:.d$} ± {:.d$} (worst {:.d$})",
        m * scale,
        sd * scale,
        w * scale,
        d = digits
    )
}

fn failures_text(a: &Aggregate) -> String {
    if a.failures.is_empty() {
        return "none".into();
    }
    a.failures
        .iter()
        .map(|(k, n)| format!("{n} {k}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// `reach-bench compare`.
pub fn run(n: usize, seed: u64, out: &Path) -> Result<(), String> {
    let rows = Variant::rows();
    let scenarios = cases(n, seed);
    let jobs: Vec<(Scenario, Variant)> = scenarios
        .iter()
        .flat_map(|s| rows.iter().map(move |v| (s.clone(), *v)))
        .collect();
    let started = std::time::Instant::now();
    eprintln!(
        "compare: {} cases × {} controllers…",
        scenarios.len(),
        rows.len()
    );
    let results = run_all(&jobs, |s| s.name == "paper" || s.name == "workcell");
    let wall_s = started.elapsed().as_secs_f64();
    let mut evals: Vec<(&str, &str, Evaluation)> = Vec::new();
    let mut traces: Vec<(&str, &str, RunRecord)> = Vec::new();
    for ((s, v), r) in jobs.iter().zip(results) {
        let (e, rec) = r.map_err(|e| format!("{} / {}: {e}", s.name, v.name))?;
        evals.push((s.name.as_str(), v.name, e));
        if let Some(rec) = &rec {
            let outcome = e.failure.map_or_else(
                || "success".to_string(),
                |f| format!("{} at {:.2} s", f.cause.name(), f.at_s),
            );
            eprintln!(
                "{} / {}: {outcome}; servo refused {:?}",
                s.name, v.name, rec.refused
            );
        }
        if let Some(rec) = rec {
            traces.push((s.name.as_str(), v.name, rec));
        }
    }
    eprintln!("compare: runs done in {wall_s:.0} s; timing the controllers…");
    let times = step_times(&rows)?;
    let sets: [(&str, &CaseFilter); 3] = [
        ("paper", &|c: &str| c == "paper"),
        ("workcell", &|c: &str| c == "workcell"),
        ("random", &|c: &str| c.starts_with("workcell-seed")),
    ];
    let mut json_sets = serde_json::Map::new();
    let mut random_aggs: Vec<Aggregate> = Vec::new();
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# The paper's comparison, fairly (`reach-bench compare --cases {n} --seed {seed}`)\n\n\
         In lockstep, in-process (the simulator and `Servo::step` as reachd runs it), {} runs on {} \
         cores in {wall_s:.0} s. Judged from the ground truth over the servo phase (method.md §8): \
         success = converged (|τ−τ*| < 2 % of |τ0−τ*|, every |θ−θ*|, |ρ−ρ*| within the scenario's \
         tolerance, held to the end) without the stripe leaving the face, without diverging, before \
         the scenario's time limit. Final errors are taken 5/λ_t after convergence (or at the time \
         limit). Failed runs are counted, never averaged. Figures are mean ± sd (worst) over the \
         successful runs. The stripe fixes the face's normal and distance only, so rotation about \
         the normal is neither observed nor servoed by any controller: the orientation error \
         against the goal pose about that axis is in compare.json, not judged here; the final \
         normal error is the orientation that is servoed.\n",
        jobs.len(),
        std::thread::available_parallelism().map_or(1, std::num::NonZero::get),
    );
    for (set, member) in sets {
        let mut aggs = Vec::new();
        for v in &rows {
            let runs: Vec<&Evaluation> = evals
                .iter()
                .filter(|(c, name, _)| member(c) && *name == v.name)
                .map(|(_, _, e)| e)
                .collect();
            aggs.push(aggregate(v.name, &runs));
        }
        let _ = writeln!(
            md,
            "## {set} ({} case{})\n\n| controller | success | failures | convergence (s) | straightness (%) | tracking error (mm) | final position (mm) | final normal (°) |\n|---|---|---|---|---|---|---|---|",
            aggs.first().map_or(0, |a| a.cases),
            if aggs.first().map_or(0, |a| a.cases) == 1 {
                ""
            } else {
                "s"
            }
        );
        for a in &aggs {
            let _ = writeln!(
                md,
                "| {} | {}/{} | {} | {} | {} | {} | {} | {} |",
                a.variant,
                a.successes,
                a.cases,
                failures_text(a),
                fmt3(a.convergence_time_s, 1.0, 2),
                fmt3(a.straightness, 100.0, 2),
                fmt3(a.tracking_error_m, 1e3, 3),
                fmt3(a.final_position_err_m, 1e3, 3),
                fmt3(a.final_normal_err_deg, 1.0, 3),
            );
        }
        let _ = writeln!(md);
        json_sets.insert(
            set.to_string(),
            serde_json::to_value(&aggs).unwrap_or_default(),
        );
        if set == "random" {
            random_aggs = aggs;
        }
    }
    let q = times
        .first()
        .copied()
        .unwrap_or((f64::NAN, f64::NAN, f64::NAN));
    let _ = writeln!(
        md,
        "## Routine run time: `Servo::step` on `workcell`, one thread, 3 runs each\n\n| controller | median (µs) | p99 (µs) | max (µs) | quaternion / this (median) |\n|---|---|---|---|---|"
    );
    let mut json_times = Vec::new();
    for (v, t) in rows.iter().zip(&times) {
        let _ = writeln!(
            md,
            "| {} | {:.1} | {:.1} | {:.1} | {:.2} |",
            v.name,
            t.0,
            t.1,
            t.2,
            q.0 / t.0
        );
        json_times.push(serde_json::json!({
            "variant": v.name, "median_us": t.0, "p99_us": t.1, "max_us": t.2,
            "quaternion_over_this": q.0 / t.0,
        }));
    }
    let _ = writeln!(md, "\n{}", paper_table());
    let _ = writeln!(md, "{}", claims(&random_aggs, &times));
    let _ = writeln!(md, "{}", settings_text(&rows));
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    std::fs::write(out.join("compare.md"), &md).map_err(|e| e.to_string())?;
    let runs: Vec<serde_json::Value> = evals
        .iter()
        .map(|(c, v, e)| serde_json::json!({ "case": c, "variant": v, "evaluation": e }))
        .collect();
    let json = serde_json::json!({
        "cases": n, "seed": seed, "wall_s": wall_s,
        "sets": json_sets, "step_time": json_times, "runs": runs,
    });
    std::fs::write(
        out.join("compare.json"),
        serde_json::to_string_pretty(&json).unwrap_or_default(),
    )
    .map_err(|e| e.to_string())?;
    for case in ["paper", "workcell"] {
        let series: Vec<(&str, &RunRecord)> = traces
            .iter()
            .filter(|(c, _, _)| *c == case)
            .map(|(_, v, r)| (*v, r))
            .collect();
        crate::plot::comparison(out, case, &series)?;
    }
    print!("{md}");
    Ok(())
}

fn paper_table() -> String {
    "## Beside the paper's Table 3\n\n\
     | method | paper: tracking error (m) | paper: run time (s) |\n|---|---|---|\n\
     | conventional IBVS | 0.0162 | 0.266 |\n| IBVS with KF | 0.0155 | 0.284 |\n| ours (quaternion) | 0.0138 | 0.235 |\n\n\
     The paper does not define its tracking error or its run time. Here tracking error is the mean \
     distance of the camera centre from the straight start→goal segment over path length in the \
     servo phase, and run time is the controller's compute time per tick (the paper's ratios: \
     ours/IBVS 0.88, ours/KF 0.83). Scene differences: the paper simulates one stripe on a plane \
     with a 20×20 image and does not state its noise, rate or saturation; the `workcell` cases \
     here have two sheets on the front face of a box (the stripe can leave the face), a 640×480 \
     image with peak noise, 1 kHz, |v| ≤ 0.25 m/s and |ω| ≤ 1 rad/s saturation applied alike to \
     every controller, and a 2 ms robot delay.\n"
        .into()
}

/// The paper's comparative claims, each beside what the random set shows.
fn claims(random: &[Aggregate], times: &[(f64, f64, f64)]) -> String {
    let mut s = String::from("## The paper's claims, checked (random set)\n\n");
    let (Some(q), Some(ibvs), Some(current), Some(kf)) =
        (random.first(), random.get(2), random.get(3), random.get(4))
    else {
        return s;
    };
    let rate = |a: &Aggregate| 100.0 * a.successes as f64 / a.cases.max(1) as f64;
    let better = |ours: f64, theirs: f64| 100.0 * (1.0 - ours / theirs);
    let _ = writeln!(
        s,
        "- *Smaller tracking error than IBVS (14.1 %) and KF (11.0 %)*: mean path deviation \
         {:.3} mm (quaternion) against {:.3} mm (IBVS with L*) and {:.3} mm (ibvs-kf), i.e. \
         {:.1} % and {:.1} % smaller, over each controller's own successful runs: {}.",
        q.tracking_error_m.0 * 1e3,
        ibvs.tracking_error_m.0 * 1e3,
        kf.tracking_error_m.0 * 1e3,
        better(q.tracking_error_m.0, ibvs.tracking_error_m.0),
        better(q.tracking_error_m.0, kf.tracking_error_m.0),
        verdict(
            q.tracking_error_m.0 < ibvs.tracking_error_m.0
                && q.tracking_error_m.0 < kf.tracking_error_m.0
        ),
    );
    let _ = writeln!(
        s,
        "- *Only the quaternion law keeps translation straight*: {}. IBVS with the current \
         interaction matrix has straightness {:.3} % against the quaternion law's {:.3} % (the \
         features depend on (n, r) only, so L has rank 3 with null space {{v ⊥ n, ω ∥ n}} and \
         L⁺ gives v ∥ n).",
        verdict(current.straightness.0 > 0.01),
        100.0 * current.straightness.0,
        100.0 * q.straightness.0,
    );
    let _ = writeln!(
        s,
        "- *A larger convergence range*: {}: success {:.0} % (quaternion), {:.0} % (IBVS with \
         L*), {:.0} % (IBVS with L), {:.0} % (ibvs-kf); failures per cause are listed above.",
        verdict(rate(q) > rate(ibvs) && rate(q) > rate(current) && rate(q) > rate(kf)),
        rate(q),
        rate(ibvs),
        rate(current),
        rate(kf),
    );
    if let (Some(tq), Some(ti), Some(tk)) = (times.first(), times.get(2), times.get(4)) {
        let _ = writeln!(
            s,
            "- *Shorter routine run time (ours/IBVS 0.88, ours/KF 0.83)*: {}. Per tick the \
             quaternion law takes {:.1} µs (median) against {:.1} µs (IBVS with L*) and {:.1} µs \
             (ibvs-kf), ratios {:.2} and {:.2} (the quaternion law evaluates the stripe model \
             every tick, at r and, range compensated, at r*; IBVS with L* multiplies by a fixed \
             matrix after the shared measurement stage). All are far below the 1 ms tick.",
            verdict(tq.0 < ti.0 && tq.0 < tk.0),
            tq.0,
            ti.0,
            tk.0,
            tq.0 / ti.0,
            tq.0 / tk.0,
        );
    }
    s
}

const fn verdict(reproduced: bool) -> &'static str {
    if reproduced { "reproduced" } else { "refuted" }
}

fn settings_text(rows: &[Variant]) -> String {
    let kf = KfConfig::default();
    let mut s = String::from("## Settings\n\n");
    let _ = writeln!(
        s,
        "Every controller gets the scenario's λ_t (IBVS's single gain), the same saturation and \
         the same acquisition. ibvs-kf (shipped defaults, chosen by `reach-bench compare --tune` \
         on seeds never evaluated, see tuning.md): P0 = {:e}·‖L*_i‖², Q = {:e}/s·Δt·‖L*_i‖², \
         R_θ = {:e} rad², R_ρ = {:e} px², R_τ = {:e}, started at L*.",
        kf.initial_variance,
        kf.process_variance_per_s,
        kf.theta_variance,
        kf.rho_variance,
        kf.tau_variance
    );
    for v in rows {
        let what = match (v.controller, v.rotation_error, v.ibvs) {
            (ControllerKind::Quaternion, RotationError::RangeCompensated, _) => {
                "controller quaternion, rotation_error range-compensated (the shipped default)"
            }
            (ControllerKind::Quaternion, RotationError::Paper, _) => {
                "controller quaternion, rotation_error paper (eq. 30–35 literally)"
            }
            (ControllerKind::Ibvs, _, IbvsVariant::Desired) => {
                "controller ibvs, ibvs_variant desired (L* fixed at the goal)"
            }
            (ControllerKind::Ibvs, _, IbvsVariant::Current) => {
                "controller ibvs, ibvs_variant current (L at the estimate, each tick)"
            }
            (ControllerKind::IbvsKf, ..) => "controller ibvs-kf, L estimated online from L*",
        };
        let _ = writeln!(s, "- {}: {what}, λ = {}·λ_t", v.name, v.gain_factor);
    }
    s
}

/// Ground-truth series of a run, for the plots: (t, τ, θ−θ*, ρ−ρ*, |v|, |ω|, position).
pub struct PlotSeries {
    /// Sim time, s.
    pub t: Vec<f64>,
    /// τ.
    pub tau: Vec<f64>,
    /// θ − θ* of sheet 0, degrees.
    pub theta_deg: Vec<f64>,
    /// ρ − ρ* of sheet 0, px.
    pub rho_px: Vec<f64>,
    /// |v| commanded, m/s.
    pub v: Vec<f64>,
    /// |ω| commanded, rad/s.
    pub w: Vec<f64>,
    /// Camera centre in the world, m.
    pub position: Vec<[f64; 3]>,
}

impl PlotSeries {
    /// At most ~2000 points of `rec`.
    #[must_use]
    pub fn of(rec: &RunRecord) -> Self {
        let stride = (rec.truth.len() / 2000).max(1);
        let mut s = Self {
            t: Vec::new(),
            tau: Vec::new(),
            theta_deg: Vec::new(),
            rho_px: Vec::new(),
            v: Vec::new(),
            w: Vec::new(),
            position: Vec::new(),
        };
        for (k, (t, tick)) in rec.truth.iter().zip(&rec.ticks).enumerate() {
            if k % stride != 0 && k + 1 != rec.truth.len() {
                continue;
            }
            let t: &SimTruth = t;
            s.t.push(tick.t_s);
            s.tau.push(t.tau);
            s.theta_deg.push(
                reach_sim::metrics::wrap_angle(t.features[0] - t.features_goal[0]).to_degrees(),
            );
            s.rho_px.push(t.features[1] - t.features_goal[1]);
            s.v.push(tick.v_m_s);
            s.w.push(tick.w_rad_s);
            s.position.push(t.camera_in_world.position_m);
        }
        s
    }
}

/// `reach-bench compare --tune`: each baseline's settings swept on `n`
/// tuning seeds (from 10 000, never evaluated); the table ranks them by
/// successes, then mean convergence time.
pub fn tune(n: usize, out: &Path) -> Result<(), String> {
    let scenarios = random_cases(n, 10_000);
    let base = Variant::rows();
    let mut candidates: Vec<(String, Variant)> = Vec::new();
    for p0 in [1e-3, 1e-2, 1e-1, 1.0] {
        for q in [0.0, 1e-2, 1e-1, 1.0] {
            for r_scale in [1.0, 1e2, 1e3, 1e4] {
                let d = KfConfig::default();
                let kf = KfConfig {
                    initial_variance: p0,
                    process_variance_per_s: q,
                    theta_variance: 1e-6 * r_scale,
                    rho_variance: 1e-2 * r_scale,
                    tau_variance: 1e-6 * r_scale,
                    ..d
                };
                let mut v = base[4];
                v.kf = Some(kf);
                candidates.push((format!("ibvs-kf P0 {p0:e} Q {q:e}/s R×{r_scale:e}"), v));
            }
        }
    }
    for i in [2, 3] {
        for g in [0.5, 1.0, 2.0, 4.0] {
            let mut v = base[i];
            v.gain_factor = g;
            candidates.push((format!("{} λ = {g}·λ_t", v.name), v));
        }
    }
    let jobs: Vec<(Scenario, Variant)> = candidates
        .iter()
        .flat_map(|(_, v)| scenarios.iter().map(move |s| (s.clone(), *v)))
        .collect();
    eprintln!(
        "tune: {} settings × {} seeds…",
        candidates.len(),
        scenarios.len()
    );
    let results = run_all(&jobs, |_| false);
    let mut rows = Vec::new();
    for (k, (name, _)) in candidates.iter().enumerate() {
        let evals: Vec<&Evaluation> = results[k * scenarios.len()..(k + 1) * scenarios.len()]
            .iter()
            .filter_map(|r| r.as_ref().ok().map(|(e, _)| e))
            .collect();
        rows.push((name.clone(), aggregate(name, &evals)));
    }
    rows.sort_by(|a, b| {
        b.1.successes.cmp(&a.1.successes).then(
            a.1.convergence_time_s
                .0
                .partial_cmp(&b.1.convergence_time_s.0)
                .unwrap_or(std::cmp::Ordering::Equal),
        )
    });
    let mut md = format!(
        "# Baseline tuning (`reach-bench compare --tune --cases {n}`): seeds 10000…, never evaluated\n\n\
         Ranked by successes, then mean convergence time. ibvs-kf: P0 and Q relative to each \
         row's ‖L*_i‖², R× scales the measurement variances (1e-6 rad², 1e-2 px², 1e-6); \
         settings with the same P0/R and Q/R give the same filter, hence the repeated rows. \
         IBVS: its single gain λ against the scenario's λ_t (a higher gain converges sooner \
         but does not change which cases succeed, so the comparison gives IBVS the quaternion \
         law's λ_t).\n\n\
         | setting | success | failures | convergence (s) | straightness (%) | final position (mm) |\n|---|---|---|---|---|---|\n"
    );
    for (name, a) in &rows {
        let _ = writeln!(
            md,
            "| {name} | {}/{} | {} | {} | {} | {} |",
            a.successes,
            a.cases,
            failures_text(a),
            fmt3(a.convergence_time_s, 1.0, 2),
            fmt3(a.straightness, 100.0, 2),
            fmt3(a.final_position_err_m, 1e3, 3)
        );
    }
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    std::fs::write(out.join("tuning.md"), &md).map_err(|e| e.to_string())?;
    print!("{md}");
    Ok(())
}
