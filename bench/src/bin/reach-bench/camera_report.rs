//! `reach-bench camera`: runs the parts in order (accuracy, extraction
//! time, realtime latency, the closed loop case by case) and rewrites
//! `camera.md` / `camera.json` after each part and each case, so a long
//! run that is stopped still leaves what it measured. Targets (issue 24)
//! are judged here and only here.

use crate::camera::{self, Accuracy, Condition, RegionTiming};
use crate::camera_cell::{self, Flight, LatencyPhase, Mode};
use crate::camera_gige::{self, GigeRun};
use crate::stats::{Series, TABLE_HEADER};
use plotters::prelude::*;
use reach_rt::control_loop::Trigger;
use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

/// Issue 24's targets.
const RMS_TARGET_PX: f64 = 0.03;
const TIME_RATIO_TARGET: f64 = 3.0;
const SUCCESS_TARGET: f64 = 0.99;
const ERROR_RATIO_TARGET: f64 = 1.5;

/// What `reach-bench camera` is asked to do.
#[derive(Debug, Clone)]
pub struct Options {
    pub cases: usize,
    pub seed: u64,
    pub frames: usize,
    pub latency_seconds: f64,
    pub skip_loop: bool,
}

/// Everything measured so far.
#[derive(Default)]
struct Report {
    command: String,
    accuracy: Option<Accuracy>,
    timing: Vec<RegionTiming>,
    latency: Vec<LatencyPhase>,
    gige: Option<GigeRun>,
    /// (peaks, camera) per case.
    flights: Vec<(Flight, Flight)>,
    cases_planned: usize,
    seconds: Vec<(&'static str, f64)>,
}

pub fn run(opts: &Options, out: &Path) -> Result<(), String> {
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let runs = std::env::temp_dir().join(format!("reach-bench-camera-{}", std::process::id()));
    std::fs::create_dir_all(&runs).map_err(|e| format!("{}: {e}", runs.display()))?;
    let config = camera::shipped_config()?;
    let mut report = Report {
        command: format!(
            "reach-bench camera --cases {} --seed {} --frames {} --latency-seconds {}{}",
            opts.cases,
            opts.seed,
            opts.frames,
            opts.latency_seconds,
            if opts.skip_loop { " --skip-loop" } else { "" }
        ),
        ..Report::default()
    };

    let t = Instant::now();
    eprintln!("camera: accuracy, {} frames per condition…", opts.frames);
    report.accuracy = Some(camera::accuracy(opts.frames, &config)?);
    report.seconds.push(("accuracy", t.elapsed().as_secs_f64()));
    if let Some(a) = &report.accuracy {
        plot(&out.join("camera.png"), a)?;
    }
    write(&report, out)?;

    let t = Instant::now();
    eprintln!("camera: extraction time…");
    report.timing = camera::timing(200, 10, &config)?;
    report
        .seconds
        .push(("extraction time", t.elapsed().as_secs_f64()));
    write(&report, out)?;

    let t = Instant::now();
    for trigger in [Trigger::Timer, Trigger::Sample] {
        for mode in [Mode::Peaks, Mode::Camera] {
            eprintln!("camera: realtime latency, {} …", mode.name());
            report.latency.push(camera_cell::latency(
                mode,
                trigger,
                opts.latency_seconds,
                &runs,
            )?);
            write(&report, out)?;
        }
    }
    report.seconds.push(("latency", t.elapsed().as_secs_f64()));

    let t = Instant::now();
    eprintln!("camera: the GigE Vision path, realtime…");
    report.gige = Some(camera_gige::run(&runs));
    report.seconds.push(("gige", t.elapsed().as_secs_f64()));
    write(&report, out)?;

    if !opts.skip_loop {
        let t = Instant::now();
        let cases = camera_cell::cases(opts.cases, opts.seed)?;
        report.cases_planned = cases.len();
        for (k, case) in cases.iter().enumerate() {
            let peaks = camera_cell::fly(case, Mode::Peaks, &runs);
            let cam = camera_cell::fly(case, Mode::Camera, &runs);
            eprintln!(
                "camera: case {}/{} {}: peaks {} ({:.0} s), camera {} ({:.0} s)",
                k + 1,
                cases.len(),
                case.name,
                outcome(&peaks),
                peaks.wall_s,
                outcome(&cam),
                cam.wall_s
            );
            report.flights.push((peaks, cam));
            write(&report, out)?;
        }
        report
            .seconds
            .push(("closed loop", t.elapsed().as_secs_f64()));
        write(&report, out)?;
    }
    // Logs of the runs are kept only when something failed to run.
    if report
        .flights
        .iter()
        .all(|(p, c)| p.error.is_none() && c.error.is_none())
    {
        let _ = std::fs::remove_dir_all(&runs);
    } else {
        eprintln!("camera: logs of the runs in {}", runs.display());
    }
    print!("{}", markdown(&report));
    Ok(())
}

fn outcome(f: &Flight) -> String {
    if let Some(e) = &f.error {
        return format!("error: {e}");
    }
    match f.evaluation {
        Some(e) if e.success => "success".into(),
        Some(e) => e.failure.map_or("failed".into(), |x| {
            format!("{} at {:.2} s", x.cause.name(), x.at_s)
        }),
        None => "no truth".into(),
    }
}

fn write(report: &Report, out: &Path) -> Result<(), String> {
    std::fs::write(out.join("camera.md"), markdown(report)).map_err(|e| e.to_string())?;
    std::fs::write(
        out.join("camera.json"),
        serde_json::to_string_pretty(&json(report)).unwrap_or_default(),
    )
    .map_err(|e| e.to_string())
}

fn verdict(ok: bool) -> &'static str {
    if ok { "met" } else { "NOT met" }
}

fn accuracy_table(md: &mut String, title: &str, conditions: &[Condition], by_snr: bool) {
    let Some(first) = conditions.first() else {
        return;
    };
    let names: Vec<&str> = first.errors.iter().map(|(n, _)| *n).collect();
    let _ = writeln!(
        md,
        "{title}\n\n| {} | {} |\n|---|{}",
        if by_snr {
            "read noise σ (DN) | SNR (peak/σ)"
        } else {
            "line σ (px)"
        },
        names
            .iter()
            .map(|n| format!("{n} RMS (px)"))
            .collect::<Vec<_>>()
            .join(" | "),
        "---|".repeat(names.len() + usize::from(by_snr))
    );
    for c in conditions {
        let lead = if by_snr {
            format!("{} | {:.0}", c.read_noise_dn, c.snr)
        } else {
            format!("{}", c.width_px)
        };
        let cells: Vec<String> = c
            .errors
            .iter()
            .map(|(_, e)| format!("{:.4}", e.rms_px))
            .collect();
        let _ = writeln!(md, "| {lead} | {} |", cells.join(" | "));
    }
    let _ = writeln!(md);
}

fn markdown(r: &Report) -> String {
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# reach-cam from images (issue 24): `{}`\n\n\
         One run on this {}-core machine; every figure below is from that run. \
         Parts finished: {}.\n",
        r.command,
        std::thread::available_parallelism().map_or(1, std::num::NonZero::get),
        r.seconds
            .iter()
            .map(|(n, s)| format!("{n} ({s:.0} s)"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    if let Some(a) = &r.accuracy {
        let d = &a.default_condition;
        let shipped = d.errors.first().map(|(_, e)| *e).unwrap_or_default();
        let _ = writeln!(
            md,
            "## 1. Sub-pixel accuracy against the renderer's truth\n\n\
             {} frames of the workcell per condition, at random poses around the goal (±0.05 rad \
             tilt, ±0.3 rad about the axis, ±2 cm, ±3 cm in depth), rendered by reach-sim's \
             `FrameRenderer` (pixel-integrated Gaussian line, ambient, read noise, 8-bit \
             rounding); each peak against the centre the renderer drew on its scan line, scan \
             lines within the crossing mask + 2 px left out. Every estimator extracts the same \
             frames, with `config/cam.toml`'s settings (the shipped estimator is `{}`; the others \
             change only `estimator`).\n\n\
             **Default SNR** (line σ {} px, peak {} DN over {} DN ambient, read noise {} DN): \
             shipped `{}` RMS **{:.4} px** (p50 {:.4}, p95 {:.4}, max {:.4}; {} peaks, {:.1} % of \
             drawn scan lines found, {} spurious): target ≤ {RMS_TARGET_PX} px **{}**. \
             \"Phase bias\" is the largest mean signed error over tenths of the drawn centre's \
             sub-pixel phase: the error that does not average away over frames (pixel locking) \
             and so stays in the pose a servo converges to.\n\n\
             | estimator | RMS (px) | p50 | p95 | max | phase bias (px) | peaks | found | spurious |\n|---|---|---|---|---|---|---|---|---|",
            d.frames,
            a.shipped,
            d.width_px,
            d.peak_dn,
            d.ambient_dn,
            d.read_noise_dn,
            a.shipped,
            shipped.rms_px,
            shipped.p50_px,
            shipped.p95_px,
            shipped.max_px,
            shipped.peaks,
            100.0 * shipped.found_fraction,
            shipped.spurious,
            verdict(shipped.rms_px <= RMS_TARGET_PX),
        );
        for (n, e) in &d.errors {
            let _ = writeln!(
                md,
                "| {n} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} | {} | {:.1} % | {} |",
                e.rms_px,
                e.p50_px,
                e.p95_px,
                e.max_px,
                e.phase_bias_px,
                e.peaks,
                100.0 * e.found_fraction,
                e.spurious
            );
        }
        let _ = writeln!(md);
        accuracy_table(
            &mut md,
            "RMS error against SNR (line σ 1.5 px, peak 200 DN over 10 DN):",
            &a.snr_sweep,
            true,
        );
        accuracy_table(
            &mut md,
            "RMS error against line width (read noise 2 DN); the shipped support is ±`half_width_px` = 6 px and lines wider than `max_width_px` = 5 px σ are dropped:",
            &a.width_sweep,
            false,
        );
        let _ = writeln!(md, "Plot: `camera.png` (both curves, log scales).\n");
    }
    if !r.timing.is_empty() {
        let _ = writeln!(
            md,
            "## 2. Extraction time per Mono8 frame, one core\n\n\
             200 frames along a smooth path near the goal (played forwards and backwards, so \
             reach-cam's tracking windows always come from the neighbouring frame), 10 timed \
             rounds after a warm-up; each series its own pass over all frames (60 MB, more than \
             the caches), the passes interleaved. \"Tracked\" is the shipped extractor as \
             reach-cam calls it (`Image::new`, `Extractor::extract`, `check::peaks`); \"windows \
             reset\" is its worst case, the whole ROI searched (a first frame, or after a \
             rejected one). The floor reads every byte of the ROI once (a vectorised sum).\n\n{TABLE_HEADER}"
        );
        for t in &r.timing {
            for s in [&t.tracked, &t.untracked, &t.floor] {
                let _ = writeln!(md, "{}", s.row());
            }
        }
        let _ = writeln!(
            md,
            "\n| ROI | tracked / floor (p50) | target ≤ {TIME_RATIO_TARGET}× | reset / floor (p50) | fps tracked | fps windows reset | fps floor | peaks per frame |\n|---|---|---|---|---|---|---|---|"
        );
        for t in &r.timing {
            let (tr, un, fl) = (
                t.tracked.summary(),
                t.untracked.summary(),
                t.floor.summary(),
            );
            let _ = writeln!(
                md,
                "| {} | {:.2}× | {} | {:.2}× | {:.0} | {:.0} | {:.0} | {:.0} |",
                t.name,
                tr.p50 / fl.p50,
                verdict(tr.p50 / fl.p50 <= TIME_RATIO_TARGET),
                un.p50 / fl.p50,
                t.fps_tracked,
                t.fps_untracked,
                t.fps_floor,
                t.peaks_per_frame
            );
        }
        let _ = writeln!(
            md,
            "\nfps: frames per second of each pass back to back (per-frame clock reads included). \
             The tracked extractor reads only ±`window_px` around last frame's peaks, so it can be \
             faster than a pass over the whole frame.\n"
        );
    }
    if !r.latency.is_empty() {
        let _ = writeln!(
            md,
            "## 4. End-to-end latency in realtime: exposure mid-time → command\n\n\
             The workcell, `reach-sim --realtime`, reachd armed from the start, one phase per \
             (trigger, path) in turn. Camera path: reach-sim renders 640×480 frames at 100 Hz \
             (1 ms exposure, stamped end = readout), reach-cam stamps each sample at the \
             exposure mid-time. Peaks path: reach-sim publishes peaks at 1 kHz, stamped at \
             publish. \"Outside\": this process subscribes to `{{ns}}/command`, woken by \
             `{{ns}}/command_ready`, and stamps arrival on CLOCK_MONOTONIC minus the command's \
             `source_stamp_ns`. reach-sim refuses `--latency-log` with `--camera shm`, so only the \
             peaks path also has reach-sim's own log (the robot side) to check the outside \
             measurement against.\n\n{TABLE_HEADER}"
        );
        for p in &r.latency {
            let _ = writeln!(md, "{}", p.outside.row());
            if let Some(s) = &p.at_robot {
                let _ = writeln!(md, "{}", s.row());
            }
        }
        let _ = writeln!(
            md,
            "\n| path | trigger | commands | reachd deadline misses | rejected samples | converged |\n|---|---|---|---|---|---|"
        );
        for p in &r.latency {
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {} | {} |",
                p.mode.name(),
                p.trigger,
                p.commands,
                p.deadline_misses,
                p.rejected_samples,
                p.converged
            );
        }
        let _ = writeln!(md);
    }
    if let Some(g) = &r.gige {
        gige_md(&mut md, g);
    }
    if r.cases_planned > 0 || !r.flights.is_empty() {
        closed_loop_md(&mut md, r);
    }
    md
}

/// Camera / peaks of the steady-state errors (RMS over the last second
/// before the final instant): what the 1.5× target judges.
fn gige_md(md: &mut String, g: &GigeRun) {
    let _ = writeln!(
        md,
        "## 5. The GigE Vision path, real time\n\n\
         The workcell: `reach-sim --camera gige --gige-address 127.0.0.1` serves its rendered \
         frames as a GigE Vision device (Aravis's fake camera), `reach-cam --source \
         gige:127.0.0.1` with the shipped `config/cam.toml` discovers it (GVCP), sets its \
         GenICam features and streams it (GVSP); both inside one private network namespace with \
         only loopback (`unshare -n`, joined with `nsenter`); reachd on its 1 kHz timer outside \
         it. Judged by the truth with the rule of part 3; the run stops after the settle time \
         inside the tolerance.\n"
    );
    if let Some(why) = &g.skipped {
        let _ = writeln!(md, "**Not run here**: {why}\n");
        return;
    }
    if let Some(e) = &g.error {
        let _ = writeln!(md, "**Failed**: {e}\n");
    }
    let e = g.evaluation.as_ref();
    let _ = writeln!(
        md,
        "- converged by truth: **{}** at {} s of real time (time limit {} s); steady-state \
         errors (RMS over the last second): position {:.3} mm, normal {:.4}°\n\
         - frame rate: the camera reports **{} Hz** (`AcquisitionFrameRate` read back; {} Hz \
         configured); the samples' exposure stamps come at {:.2} Hz (interval p50 {:.0} µs, p99 \
         {:.0} µs)\n\
         - reach-cam: {} frames, {} samples published, {} incomplete, {} dropped, {} features \
         refused, {} heap allocations in its loop; reachd: {} deadline misses over {:.1} s\n",
        e.is_some_and(|e| e.success),
        e.and_then(|e| e.convergence_time_s)
            .map_or("–".into(), |t| format!("{t:.2}")),
        g.time_limit_s,
        g.steady.map_or(f64::NAN, |s| s.position_m * 1e3),
        g.steady
            .map_or(f64::NAN, |s| s.normal_angle_rad.to_degrees()),
        g.reported_rate_hz
            .map_or("(not in reach-cam's log)".into(), |r| format!("{r}")),
        g.configured_rate_hz,
        g.measured_rate_hz,
        g.interval_p50_us,
        g.interval_p99_us,
        g.frames,
        g.samples_published,
        g.incomplete_frames,
        g.dropped_frames,
        g.feature_refused,
        g.loop_heap_allocations,
        g.deadline_misses,
        g.sim_time_s,
    );
}

fn final_ratio(p: &Flight, c: &Flight) -> Option<(f64, f64)> {
    let (ps, cs) = (p.steady?, c.steady?);
    Some((
        cs.position_m / ps.position_m,
        cs.normal_angle_rad / ps.normal_angle_rad,
    ))
}

/// Camera / peaks of the errors at the final instant alone.
fn instant_ratio(p: &Flight, c: &Flight) -> Option<(f64, f64)> {
    let (pe, ce) = (p.evaluation?, c.evaluation?);
    Some((
        ce.final_error.position_m / pe.final_error.position_m,
        ce.final_error.normal_angle_rad / pe.final_error.normal_angle_rad,
    ))
}

fn closed_loop_md(md: &mut String, r: &Report) {
    let n = r.flights.len();
    let ok = |f: &Flight| f.evaluation.is_some_and(|e| e.success);
    let cam_ok = r.flights.iter().filter(|(_, c)| ok(c)).count();
    let peaks_ok = r.flights.iter().filter(|(p, _)| ok(p)).count();
    let random: Vec<&(Flight, Flight)> = r
        .flights
        .iter()
        .filter(|(p, _)| p.case != "workcell")
        .collect();
    let random_cam_ok = random.iter().filter(|(_, c)| ok(c)).count();
    let both: Vec<(f64, f64)> = r
        .flights
        .iter()
        .filter(|(p, c)| ok(p) && ok(c))
        .filter_map(|(p, c)| final_ratio(p, c))
        .collect();
    let within = both
        .iter()
        .filter(|(a, b)| *a <= ERROR_RATIO_TARGET && *b <= ERROR_RATIO_TARGET)
        .count();
    let instant_within = r
        .flights
        .iter()
        .filter(|(p, c)| ok(p) && ok(c))
        .filter_map(|(p, c)| instant_ratio(p, c))
        .filter(|(a, b)| *a <= ERROR_RATIO_TARGET && *b <= ERROR_RATIO_TARGET)
        .count();
    let mut pos: Vec<f64> = both.iter().map(|x| x.0).collect();
    let mut nrm: Vec<f64> = both.iter().map(|x| x.1).collect();
    pos.sort_by(f64::total_cmp);
    nrm.sort_by(f64::total_cmp);
    let q = |v: &[f64], p: f64| {
        if v.is_empty() {
            f64::NAN
        } else {
            v[((v.len() - 1) as f64 * p).round() as usize]
        }
    };
    let wall: f64 = r.flights.iter().map(|(p, c)| p.wall_s + c.wall_s).sum();
    let cam_wall: Vec<f64> = r.flights.iter().map(|(_, c)| c.wall_s).collect();
    let _ = writeln!(
        md,
        "## 3. Closed loop from images, real processes, lockstep\n\n\
         Per case two runs: reachd + `reach-sim --camera peaks` (the baseline), and reachd + \
         `reach-sim --camera shm` + `reach-cam --source shm --config config/cam.toml`; lockstep, \
         reachd `trigger = \"sample\"`, quaternion law, known intrinsics. Judged by the emulator's \
         truth (`{{ns}}/truth`) with the rule of `reach demo`/`reach-bench compare` \
         (`reach_sim::metrics::evaluate`, `Limits::for_scenario`): converged and held, not \
         diverged, before the scenario's time limit; the run stops after the settle time (5/λ_t) \
         inside the tolerance. The stripe-lost cause needs the simulator's face hits, which the \
         processes do not publish: a lost stripe shows as a time-out or divergence. The final \
         error of a run is its steady state: the RMS, by truth, of the position error and of the \
         normal's angle over the last second before the instant 5/λ_t after convergence (1000 \
         samples at rest on the goal). The error at that instant alone is a single draw of the \
         noise (normal angles of 0.001–0.02°) and is listed beside it.\n\n\
         **{} of {} cases done** (workcell + random seeds from {}), {:.0} s of wall time \
         (camera runs: {:.0} s each on average).\n\n\
         - camera path succeeded: **{cam_ok}/{n}** (random cases {random_cam_ok}/{}): target ≥ 99/100 **{}**{}\n\
         - peaks path succeeded: {peaks_ok}/{n}\n\
         - final (steady-state) errors, camera / peaks, over the {} cases both paths succeeded: \
         position p50 {:.2}×, p90 {:.2}×, max {:.2}×; normal angle p50 {:.2}×, p90 {:.2}×, max \
         {:.2}×; both within {ERROR_RATIO_TARGET}×: **{within}/{}** ({}); at the final instant \
         alone: {instant_within}/{}\n",
        n,
        r.cases_planned,
        r.flights.get(1).map_or("–".into(), |(p, _)| p
            .case
            .trim_start_matches("workcell-seed")
            .to_string()),
        wall,
        cam_wall.iter().sum::<f64>() / cam_wall.len().max(1) as f64,
        random.len(),
        verdict(
            random.len() >= 100 && random_cam_ok as f64 >= SUCCESS_TARGET * random.len() as f64
        ),
        if random.len() < 100 {
            " (fewer than 100 cases were run: not judged)"
        } else {
            ""
        },
        both.len(),
        q(&pos, 0.5),
        q(&pos, 0.9),
        q(&pos, 1.0),
        q(&nrm, 0.5),
        q(&nrm, 0.9),
        q(&nrm, 1.0),
        both.len(),
        verdict(within == both.len() && !both.is_empty()),
        both.len(),
    );
    let _ = writeln!(
        md,
        "| case | peaks | camera | steady position peaks / camera (mm RMS) | steady normal peaks / camera (° RMS) | ratio pos | ratio normal | at the instant: position (mm), normal (°) peaks / camera | convergence peaks / camera (s) | camera wall (s) |\n|---|---|---|---|---|---|---|---|---|---|"
    );
    for (p, c) in &r.flights {
        let fe = |f: &Flight| {
            f.evaluation.map_or((f64::NAN, f64::NAN, f64::NAN), |e| {
                (
                    e.final_error.position_m * 1e3,
                    e.final_error.normal_angle_rad.to_degrees(),
                    e.convergence_time_s.unwrap_or(f64::NAN),
                )
            })
        };
        let st = |f: &Flight| {
            f.steady.map_or((f64::NAN, f64::NAN), |s| {
                (s.position_m * 1e3, s.normal_angle_rad.to_degrees())
            })
        };
        let (pp, pn, pt) = fe(p);
        let (cp, cn, ct) = fe(c);
        let ((sp, sn), (tp, tn)) = (st(p), st(c));
        let (rp, rn) = final_ratio(p, c).unwrap_or((f64::NAN, f64::NAN));
        let _ = writeln!(
            md,
            "| {} | {} | {} | {sp:.3} / {tp:.3} | {sn:.4} / {tn:.4} | {rp:.2} | {rn:.2} | {pp:.3}, {pn:.4} / {cp:.3}, {cn:.4} | {pt:.2} / {ct:.2} | {:.0} |",
            p.case,
            outcome(p),
            outcome(c),
            c.wall_s
        );
    }
    let gaps: u64 = r
        .flights
        .iter()
        .map(|(p, c)| p.truth_gaps + c.truth_gaps)
        .sum();
    let _ = writeln!(
        md,
        "\nGround-truth samples this process missed over all runs: {gaps} (the judgement is exact when 0).\n"
    );
}

fn series_json(s: &Series) -> serde_json::Value {
    let mut v = s.json();
    v["name"] = serde_json::Value::String(s.name.clone());
    v
}

fn json(r: &Report) -> serde_json::Value {
    let timing: Vec<serde_json::Value> = r
        .timing
        .iter()
        .map(|t| {
            serde_json::json!({
                "roi": t.name,
                "region": [t.region.x0, t.region.x1, t.region.y0, t.region.y1],
                "tracked": series_json(&t.tracked),
                "windows_reset": series_json(&t.untracked),
                "floor": series_json(&t.floor),
                "tracked_over_floor_p50": t.tracked.summary().p50 / t.floor.summary().p50,
                "fps_tracked": t.fps_tracked,
                "fps_windows_reset": t.fps_untracked,
                "fps_floor": t.fps_floor,
                "peaks_per_frame": t.peaks_per_frame,
            })
        })
        .collect();
    let latency: Vec<serde_json::Value> = r
        .latency
        .iter()
        .map(|p| {
            serde_json::json!({
                "path": p.mode.name(), "trigger": p.trigger,
                "outside": series_json(&p.outside),
                "at_reach_sim": p.at_robot.as_ref().map(series_json),
                "commands": p.commands, "deadline_misses": p.deadline_misses,
                "rejected_samples": p.rejected_samples, "converged": p.converged,
            })
        })
        .collect();
    let flights: Vec<serde_json::Value> = r
        .flights
        .iter()
        .map(|(p, c)| serde_json::json!({ "case": p.case, "peaks": p, "camera": c }))
        .collect();
    serde_json::json!({
        "command": r.command,
        "targets": {
            "rms_px": RMS_TARGET_PX, "time_ratio": TIME_RATIO_TARGET,
            "success": SUCCESS_TARGET, "final_error_ratio": ERROR_RATIO_TARGET,
        },
        "seconds": r.seconds.iter().map(|(n, s)| serde_json::json!({ "part": n, "s": s })).collect::<Vec<_>>(),
        "accuracy": r.accuracy,
        "extraction_time": timing,
        "latency": latency,
        "gige": r.gige,
        "closed_loop": { "cases_planned": r.cases_planned, "runs": flights },
    })
}

/// One panel of `camera.png`: title, x label, the sweep, its x value.
type Panel<'a> = (&'a str, &'a str, &'a [Condition], fn(&Condition) -> f64);

/// `camera.png`: RMS error against SNR and against line width, one line
/// per estimator, the target dashed.
fn plot(path: &Path, a: &Accuracy) -> Result<(), String> {
    let text = reach_launcher::fonts::register_plot_font();
    let e = |e: &dyn std::fmt::Display| e.to_string();
    let root = BitMapBackend::new(path, (1400, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(&x))?;
    let halves = root.split_evenly((1, 2));
    let panels: [Panel; 2] = [
        (
            "RMS peak error against SNR (line σ 1.5 px)",
            "SNR: peak / read noise σ",
            &a.snr_sweep,
            |c| c.snr,
        ),
        (
            "RMS peak error against line width (2 DN noise)",
            "line σ (px)",
            &a.width_sweep,
            |c| c.width_px,
        ),
    ];
    for (half, (title, x_desc, conds, x_of)) in halves.iter().zip(panels) {
        let xs: Vec<f64> = conds.iter().map(x_of).collect();
        let (x_lo, x_hi) = (
            xs.iter().copied().fold(f64::INFINITY, f64::min) * 0.9,
            xs.iter().copied().fold(f64::NEG_INFINITY, f64::max) * 1.1,
        );
        let ys = conds
            .iter()
            .flat_map(|c| c.errors.iter().map(|(_, e)| e.rms_px))
            .filter(|y| *y > 0.0);
        let (y_lo, y_hi) = ys.fold((f64::INFINITY, 0.0f64), |(lo, hi), y| {
            (lo.min(y), hi.max(y))
        });
        let (y_lo, y_hi) = ((y_lo * 0.7).min(0.01), y_hi * 1.5);
        let mut chart = ChartBuilder::on(half);
        chart.margin(14).x_label_area_size(44).y_label_area_size(64);
        if text {
            chart.caption(title, ("sans-serif", 20));
        }
        let mut chart = chart
            .build_cartesian_2d((x_lo..x_hi).log_scale(), (y_lo..y_hi).log_scale())
            .map_err(|x| e(&x))?;
        let mut mesh = chart.configure_mesh();
        if text {
            mesh.x_desc(x_desc).y_desc("RMS error against truth (px)");
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(|x| e(&x))?;
        let names: Vec<&str> = conds
            .first()
            .map(|c| c.errors.iter().map(|(n, _)| *n).collect())
            .unwrap_or_default();
        for (i, name) in names.iter().enumerate() {
            let color = crate::plot::COLORS[i % crate::plot::COLORS.len()];
            let points: Vec<(f64, f64)> = conds
                .iter()
                .map(|c| (x_of(c), c.errors[i].1.rms_px.max(y_lo)))
                .collect();
            let drawn = chart
                .draw_series(LineSeries::new(points.clone(), color.stroke_width(2)))
                .map_err(|x| e(&x))?;
            if text {
                drawn.label(*name).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(3))
                });
            }
            chart
                .draw_series(points.iter().map(|p| Circle::new(*p, 3, color.filled())))
                .map_err(|x| e(&x))?;
        }
        let drawn = chart
            .draw_series(DashedLineSeries::new(
                [(x_lo, RMS_TARGET_PX), (x_hi, RMS_TARGET_PX)],
                6,
                4,
                BLACK.stroke_width(1),
            ))
            .map_err(|x| e(&x))?;
        if text {
            drawn.label("target 0.03 px").legend(|(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], BLACK.stroke_width(1))
            });
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font(("sans-serif", 14))
                .draw()
                .map_err(|x| e(&x))?;
        }
    }
    root.present().map_err(|x| e(&x))
}
