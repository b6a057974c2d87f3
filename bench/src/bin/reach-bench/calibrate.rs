//! `reach-bench calibrate` (issue 27): `reach calibrate` on random rigs,
//! graded against the emulator's true rig here (not by the procedure's own
//! report), then `reach demo` reaches on each rig with the calibrated
//! geometry, the true one and the nominal one a user would have without it.
//!
//! Every number comes from the shipped binaries: `reach calibrate` writes
//! `calibration.toml` and `report.json` (the bounds), `reach demo` writes
//! `summary.json` (success and final errors by the emulator's truth).

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use reach_bench::cell::sibling;
use reach_rt::config::Calibration;
use reach_sim::scenario::Scenario;
use serde_json::{Value, json};
use std::fmt::Write as _;
use std::path::Path;
use std::process::Command;

fn quat(q: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
}

/// A sheet's `a = n_s / z0` from its config entry.
fn sheet_a(spec: &reach_config::SheetSpec) -> Option<Vector3<f64>> {
    let s = reach_core::sheet::LightSheet::from_spec(spec, "sheet").ok()?;
    Some(s.normal / s.z0)
}

/// One rig's calibration against its truth.
#[derive(Debug, Default, Clone, serde::Serialize)]
struct Graded {
    seed: u64,
    calibrated: bool,
    why_not: Option<String>,
    duration_s: f64,
    wall_s: f64,
    poses_used: u64,
    sheet_normal_deg: Vec<f64>,
    sheet_z0_percent: Vec<f64>,
    hand_eye_deg: f64,
    hand_eye_mm: f64,
    intrinsics_percent: f64,
    /// The worst |error| / bound over the parameters the report bounds.
    worst_in_bounds: f64,
    targets_met: bool,
}

/// Grades `dir`'s calibration of `scenario` against its truth.
fn grade(seed: u64, scenario: &Scenario, dir: &Path) -> Result<Graded, String> {
    let report: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("report.json"))
            .map_err(|e| format!("report.json: {e}"))?,
    )
    .map_err(|e| format!("report.json: {e}"))?;
    let procedure = &report["procedure"];
    let mut g = Graded {
        seed,
        duration_s: procedure["duration_s"].as_f64().unwrap_or(f64::NAN),
        wall_s: procedure["wall_s"].as_f64().unwrap_or(f64::NAN),
        poses_used: procedure["poses_used"].as_u64().unwrap_or(0),
        ..Graded::default()
    };
    let Ok(text) = std::fs::read_to_string(dir.join("calibration.toml")) else {
        g.why_not = Some(report["error"].as_str().map_or_else(
            || format!("undetermined: {}", report["undetermined"]),
            str::to_string,
        ));
        return Ok(g);
    };
    let cal = Calibration::from_toml(&text).map_err(|e| e.to_string())?;
    g.calibrated = true;
    let bound = |name: &str| -> Option<f64> {
        report["parameters"]
            .as_array()?
            .iter()
            .find(|p| p["name"] == name)?["bound"]
            .as_f64()
    };
    let mut worst: f64 = 0.0;
    let mut check = |name: String, err: f64| {
        if let Some(b) = bound(&name) {
            worst = worst.max(err.abs() / b);
        }
    };
    for (j, (est, truth)) in cal
        .servo
        .sheets
        .iter()
        .zip(scenario.true_sheets())
        .enumerate()
    {
        let (a, t) = (
            sheet_a(est).ok_or("sheet")?,
            sheet_a(&truth).ok_or("sheet")?,
        );
        g.sheet_normal_deg.push(a.angle(&t).to_degrees());
        g.sheet_z0_percent
            .push(((1.0 / a.norm()) / (1.0 / t.norm()) - 1.0).abs() * 100.0);
        for (c, axis) in ["a_x", "a_y", "a_z"].iter().enumerate() {
            check(format!("sheets[{j}].{axis}"), a[c] - t[c]);
        }
    }
    let he = scenario.true_hand_eye();
    let (r_e, r_t) = (quat(cal.rig.hand_eye.rotation_wxyz), quat(he.rotation_wxyz));
    // The bound is on the right increment: R_true = R_est exp(δ).
    let d = (r_e.inverse() * r_t).scaled_axis();
    let dp = Vector3::from(cal.rig.hand_eye.translation_m) - Vector3::from(he.translation_m);
    g.hand_eye_deg = d.norm().to_degrees();
    g.hand_eye_mm = dp.norm() * 1e3;
    for (c, axis) in ["x", "y", "z"].iter().enumerate() {
        check(format!("hand_eye.rotation_{axis}"), d[c]);
        check(format!("hand_eye.translation_{axis}"), dp[c]);
    }
    let k = scenario.camera.intrinsics;
    for (c, name) in ["alpha_u", "alpha_v", "u0", "v0"].iter().enumerate() {
        let e = cal.servo.intrinsics[c] - k[c];
        g.intrinsics_percent = g.intrinsics_percent.max((e / k[c]).abs() * 100.0);
        check(format!("intrinsics.{name}"), e);
    }
    g.worst_in_bounds = worst;
    g.targets_met = worst <= 3.0
        && g.sheet_normal_deg.iter().all(|e| *e <= 0.05)
        && g.sheet_z0_percent.iter().all(|e| *e <= 0.1)
        && g.hand_eye_deg <= 0.05
        && g.hand_eye_mm <= 0.2
        && g.intrinsics_percent <= 0.2;
    Ok(g)
}

/// One `reach demo` reach: its summary's verdict and final errors.
fn reach(reach_bin: &Path, seed: u64, calibration: &str, dir: &Path) -> Value {
    let out = Command::new(reach_bin)
        .args(["demo", "--scenario", "random", "--seed", &seed.to_string()])
        .args(["--calibration", calibration, "--out"])
        .arg(dir)
        .output();
    let stderr = out
        .as_ref()
        .map(|o| String::from_utf8_lossy(&o.stderr).trim().to_string())
        .unwrap_or_default();
    let summary: Option<Value> = std::fs::read_to_string(dir.join("summary.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    match summary {
        Some(s) => json!({
            "ran": true,
            "success": s["success"],
            "position_err_m": s["final"]["position_err_m"],
            "normal_angle_err_rad": s["final"]["normal_angle_err_rad"],
            "straightness": s["straightness"],
        }),
        None => {
            json!({ "ran": false, "success": false, "why": stderr.lines().last().unwrap_or_default() })
        }
    }
}

fn median_and_max(mut v: Vec<f64>) -> (f64, f64) {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    v.sort_by(f64::total_cmp);
    (v[v.len() / 2], v[v.len() - 1])
}

/// `reach-bench calibrate --rigs N --seed S`.
pub fn run(rigs: usize, first_seed: u64, out: &Path) -> Result<(), String> {
    let reach_bin = sibling("reach")?;
    let work = out.join("calibrate-runs");
    let _ = std::fs::create_dir_all(&work);
    let mut rows = Vec::new();
    let mut skipped = Vec::new();
    let mut seed = first_seed;
    while rows.len() < rigs {
        let this = seed;
        seed += 1;
        // A case whose scene shows no stripe at the start (for any rig) is
        // not a rig to calibrate: skipped, and said.
        let scenario = Scenario::load("random", Some(this)).map_err(|e| e.to_string())?;
        if let Err(e) = reach_sim::Simulator::new(scenario.clone()) {
            eprintln!("case {this} skipped: {e}");
            skipped.push(json!({ "seed": this, "why": e.to_string() }));
            continue;
        }
        let seed = this;
        let dir = work.join(format!("rig{seed}"));
        let _ = std::fs::remove_dir_all(&dir);
        let status = Command::new(&reach_bin)
            .args([
                "calibrate",
                "--scenario",
                "random",
                "--seed",
                &seed.to_string(),
                "--out",
            ])
            .arg(&dir)
            .stderr(std::process::Stdio::null())
            .status();
        let graded = grade(seed, &scenario, &dir).unwrap_or_else(|e| Graded {
            seed,
            why_not: Some(format!("{e} (exit {status:?})")),
            ..Graded::default()
        });
        let calibrated_reach = if graded.calibrated {
            reach(
                &reach_bin,
                seed,
                dir.join("calibration.toml").to_str().unwrap_or_default(),
                &dir.join("reach-calibrated"),
            )
        } else {
            json!({ "ran": false, "success": false, "why": "no calibration" })
        };
        let true_reach = reach(&reach_bin, seed, "true", &dir.join("reach-true"));
        let nominal_reach = reach(&reach_bin, seed, "nominal", &dir.join("reach-nominal"));
        eprintln!(
            "rig {seed}: calibrated {} worst {:.2}σ, reach calibrated {} true {} nominal {}",
            graded.calibrated,
            graded.worst_in_bounds,
            calibrated_reach["success"],
            true_reach["success"],
            nominal_reach["success"]
        );
        rows.push(json!({
            "calibration": graded,
            "reach_calibrated": calibrated_reach,
            "reach_true": true_reach,
            "reach_nominal": nominal_reach,
        }));
    }
    let n = rows.len();
    let count = |f: &dyn Fn(&Value) -> bool| rows.iter().filter(|r| f(r)).count();
    let calibrated = count(&|r| r["calibration"]["calibrated"] == true);
    let within_bounds = count(&|r| {
        r["calibration"]["calibrated"] == true
            && r["calibration"]["worst_in_bounds"]
                .as_f64()
                .is_some_and(|w| w <= 3.0)
    });
    let targets = count(&|r| r["calibration"]["targets_met"] == true);
    let reached = count(&|r| r["reach_calibrated"]["success"] == true);
    let reached_true = count(&|r| r["reach_true"]["success"] == true);
    let reached_nominal = count(&|r| r["reach_nominal"]["success"] == true);
    let nominal_ran = count(&|r| r["reach_nominal"]["ran"] == true);
    let within_15 = count(&|r| {
        let (c, t) = (
            r["reach_calibrated"]["position_err_m"].as_f64(),
            r["reach_true"]["position_err_m"].as_f64(),
        );
        let (cn, tn) = (
            r["reach_calibrated"]["normal_angle_err_rad"].as_f64(),
            r["reach_true"]["normal_angle_err_rad"].as_f64(),
        );
        r["reach_calibrated"]["success"] == true
            && matches!((c, t, cn, tn), (Some(c), Some(t), Some(cn), Some(tn)) if c <= 1.5 * t.max(1e-5) && cn <= 1.5 * tn.max(1e-5))
    });
    // A per-rig figure (the largest of a list, e.g. over sheets).
    let pick = |key: &str| -> Vec<f64> {
        rows.iter()
            .filter_map(|r| {
                let v = &r["calibration"][key];
                v.as_array()
                    .map(|a| a.iter().filter_map(Value::as_f64).fold(0.0, f64::max))
                    .or_else(|| v.as_f64())
            })
            .collect()
    };
    let (dur_med, dur_max) = median_and_max(pick("duration_s"));
    let (wall_med, wall_max) = median_and_max(pick("wall_s"));
    let worst = |key: &str| median_and_max(pick(key)).1;
    let summary = json!({
        "rigs": n,
        "skipped_cases": skipped,
        "calibrated": calibrated,
        "within_3_bounds": within_bounds,
        "all_targets_met": targets,
        "worst": {
            "sheet_normal_deg": worst("sheet_normal_deg"),
            "sheet_z0_percent": worst("sheet_z0_percent"),
            "hand_eye_deg": worst("hand_eye_deg"),
            "hand_eye_mm": worst("hand_eye_mm"),
            "intrinsics_percent": worst("intrinsics_percent"),
            "in_bounds": worst("worst_in_bounds"),
        },
        "duration_s": { "median": dur_med, "worst": dur_max },
        "wall_s": { "median": wall_med, "worst": wall_max },
        "reaches": {
            "calibrated_success": reached,
            "calibrated_within_1_5x_of_true": within_15,
            "true_success": reached_true,
            "nominal_started": nominal_ran,
            "nominal_success": reached_nominal,
        },
        "rows": rows,
    });
    let mut md = String::from("# reach-bench calibrate (issue 27)\n\n");
    let _ = writeln!(
        md,
        "`reach-bench calibrate --rigs {n} --seed {first_seed}`: `reach calibrate --scenario random --seed k` \
         on {n} random rigs (sheets ±5° and ±10 % z0, hand–eye ±3° and ±10 mm, intrinsics ±10 %), graded \
         here against the emulator's true rig; then `reach demo --scenario random --seed k` with \
         `--calibration` the written file, `true` and `nominal`.\n"
    );
    if !skipped.is_empty() {
        let _ = writeln!(
            md,
            "Cases skipped (their scene shows no stripe at the start, on any rig): {}.\n",
            skipped
                .iter()
                .map(|c| c["seed"].to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let _ = writeln!(md, "| | result | target |\n|---|---|---|");
    let _ = writeln!(
        md,
        "| calibrated (a `calibration.toml` written) | {calibrated}/{n} | |"
    );
    let _ = writeln!(
        md,
        "| every bounded parameter within 3 bounds of the truth | {within_bounds}/{n} | ≥ 19/20 |"
    );
    let _ = writeln!(md, "| every absolute target met too | {targets}/{n} | |");
    let w = &summary["worst"];
    let _ = writeln!(
        md,
        "| worst sheet normal error | {:.4}° | ≤ 0.05° |",
        w["sheet_normal_deg"].as_f64().unwrap_or(f64::NAN)
    );
    let _ = writeln!(
        md,
        "| worst sheet z0 error | {:.4} % | ≤ 0.1 % |",
        w["sheet_z0_percent"].as_f64().unwrap_or(f64::NAN)
    );
    let _ = writeln!(
        md,
        "| worst hand–eye rotation error | {:.4}° | ≤ 0.05° |",
        w["hand_eye_deg"].as_f64().unwrap_or(f64::NAN)
    );
    let _ = writeln!(
        md,
        "| worst hand–eye translation error | {:.4} mm | ≤ 0.2 mm |",
        w["hand_eye_mm"].as_f64().unwrap_or(f64::NAN)
    );
    let _ = writeln!(
        md,
        "| worst intrinsic error | {:.4} % | ≤ 0.2 % |",
        w["intrinsics_percent"].as_f64().unwrap_or(f64::NAN)
    );
    let _ = writeln!(
        md,
        "| worst error in bounds | {:.2} | ≤ 3 |",
        w["in_bounds"].as_f64().unwrap_or(f64::NAN)
    );
    let _ = writeln!(
        md,
        "| procedure duration (sim time), median / worst | {dur_med:.1} s / {dur_max:.1} s | |"
    );
    let _ = writeln!(
        md,
        "| wall time here (lockstep), median / worst | {wall_med:.1} s / {wall_max:.1} s | |"
    );
    let _ = writeln!(
        md,
        "| reaches on the calibrated rig, success by truth | {reached}/{n} | ≥ 19/20 |"
    );
    let _ = writeln!(
        md,
        "| ... final errors within 1.5× of the true-geometry reach | {within_15}/{n} | |"
    );
    let _ = writeln!(
        md,
        "| reaches with the true geometry | {reached_true}/{n} | |"
    );
    let _ = writeln!(
        md,
        "| reaches with the nominal (uncalibrated) config: started / succeeded | {nominal_ran}/{n} / {reached_nominal}/{n} | |"
    );
    md += "\nA nominal reach that did not start was refused by reachd at its config: the nominal sheets \
           and intrinsics cannot explain the goal taught at the goal pose (no face shows those lines \
           through them). Per rig:\n\n| seed | worst σ | normal ° | z0 % | hand–eye ° / mm | K % | reach cal / true / nominal (position error mm) |\n|---|---|---|---|---|---|---|\n";
    for r in summary["rows"].as_array().into_iter().flatten() {
        let c = &r["calibration"];
        let mm = |v: &Value| {
            if v["success"] == true {
                format!(
                    "{:.3}",
                    v["position_err_m"].as_f64().unwrap_or(f64::NAN) * 1e3
                )
            } else if v["ran"] == true {
                "failed".to_string()
            } else {
                "refused".to_string()
            }
        };
        let maxf = |v: &Value| {
            v.as_array().map_or(f64::NAN, |a| {
                a.iter().filter_map(Value::as_f64).fold(0.0, f64::max)
            })
        };
        let _ = writeln!(
            md,
            "| {} | {:.2} | {:.4} | {:.4} | {:.4} / {:.3} | {:.4} | {} / {} / {} |",
            c["seed"],
            c["worst_in_bounds"].as_f64().unwrap_or(f64::NAN),
            maxf(&c["sheet_normal_deg"]),
            maxf(&c["sheet_z0_percent"]),
            c["hand_eye_deg"].as_f64().unwrap_or(f64::NAN),
            c["hand_eye_mm"].as_f64().unwrap_or(f64::NAN),
            c["intrinsics_percent"].as_f64().unwrap_or(f64::NAN),
            mm(&r["reach_calibrated"]),
            mm(&r["reach_true"]),
            mm(&r["reach_nominal"]),
        );
    }
    std::fs::write(out.join("calibrate.md"), &md).map_err(|e| format!("calibrate.md: {e}"))?;
    std::fs::write(
        out.join("calibrate.json"),
        serde_json::to_string_pretty(&summary).unwrap_or_default(),
    )
    .map_err(|e| format!("calibrate.json: {e}"))?;
    print!("{md}");
    Ok(())
}
