//! PNG plots of a demo run for people without Foxglove: τ, θ, ρ with their
//! goals, ‖v‖ and ‖ω‖ over sim time, and the camera path projected on two
//! planes next to the straight line from start to goal.
//!
//! Text needs a TrueType font; the first of a few usual system paths is
//! used. Without one the plots are still drawn, with a note on stdout.

use ipc_types::{ServoState, ServoStatus, SimTruth};
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// How a line is drawn: the truth wide and light underneath, the servo's
/// thin and dark on top of it (so it shows where it lies on the truth),
/// goals thin and dashed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Style {
    Truth,
    Servo,
    Goal,
}

/// One line of a time plot: runs of points, with a gap wherever the
/// source has no value (the servo before it has measured one).
#[derive(Debug, Clone)]
struct Line {
    name: &'static str,
    segments: Vec<Vec<(f64, f64)>>,
    color: RGBColor,
    style: Style,
}

/// A time plot ready to draw: its file, title, lines and the run's span.
#[derive(Debug, Clone)]
struct TimePlot {
    file: &'static str,
    title: &'static str,
    lines: Vec<Line>,
    /// The run's first and last sim time, s: the x axis.
    span_s: (f64, f64),
}

/// At most this many points per line (every `n`-th, and always the last).
const MAX_POINTS: usize = 4000;

/// The values of `items` at (sim time, value), `None` where there is none,
/// decimated to about [`MAX_POINTS`] keeping the last, split into runs at
/// the gaps.
fn segments<T>(
    items: &[T],
    time_ns: impl Fn(&T) -> u64,
    value: impl Fn(&T) -> Option<f64>,
) -> Vec<Vec<(f64, f64)>> {
    let step = (items.len() / MAX_POINTS).max(1);
    let last = items.len().saturating_sub(1);
    let mut out: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut open = false;
    for (i, item) in items.iter().enumerate() {
        if i % step != 0 && i != last {
            continue;
        }
        match value(item).filter(|v| v.is_finite()) {
            Some(v) => {
                let point = (time_ns(item) as f64 * 1e-9, v);
                if open {
                    out.last_mut().expect("an open run").push(point);
                } else {
                    out.push(vec![point]);
                    open = true;
                }
            }
            None => open = false,
        }
    }
    out
}

/// Whether a status carries the servo's own measurement: not before the
/// first sample was taken (Starting, WaitingForSensor).
fn measured(s: &ServoStatus) -> bool {
    !matches!(
        ServoState::from_u32(s.state),
        ServoState::Starting | ServoState::WaitingForSensor
    ) && s.sheet_count > 0
}

/// The servo's τ where it has one: measured, and a ratio of distances
/// (positive; 0 is what a servo without a distance reports, e.g. while
/// acquiring).
fn servo_tau(s: &ServoStatus) -> Option<f64> {
    (measured(s) && s.tau > 0.0).then_some(s.tau)
}

/// The time plots of a run, from the ground truth and reachd's statuses.
fn prepare(truth: &[SimTruth], status: &[ServoStatus]) -> Vec<TimePlot> {
    let t_ns = |s: &ServoStatus| s.header.sim_time_ns;
    let tt_ns = |s: &SimTruth| s.header.sim_time_ns;
    let first = |ns: Option<u64>| ns.map_or(f64::NAN, |n| n as f64 * 1e-9);
    let start_s = first(truth.first().map(tt_ns)).min(first(status.first().map(t_ns)));
    let end_s = first(truth.last().map(tt_ns)).max(first(status.last().map(t_ns)));
    let span_s = (start_s, end_s);
    let norm = |v: [f64; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    let servo = |name, f: fn(&ServoStatus) -> Option<f64>| Line {
        name,
        segments: segments(status, t_ns, f),
        color: BLUE,
        style: Style::Servo,
    };
    let goal = |name, f: fn(&ServoStatus) -> Option<f64>| Line {
        name,
        segments: segments(status, t_ns, f),
        color: BLACK,
        style: Style::Goal,
    };
    let real = |name, f: fn(&SimTruth) -> Option<f64>| Line {
        name,
        segments: segments(truth, tt_ns, f),
        color: RGBColor(255, 140, 120),
        style: Style::Truth,
    };
    vec![
        TimePlot {
            file: "tau.png",
            title: "distance ratio τ",
            lines: vec![
                real("τ (truth)", |t| Some(t.tau)),
                servo("τ (servo)", servo_tau),
                goal("τ*", |s| Some(s.tau_goal)),
            ],
            span_s,
        },
        TimePlot {
            file: "theta.png",
            title: "stripe angle θ (rad), sheet 1",
            lines: vec![
                real("θ (truth)", |t| {
                    (t.sheet_count > 0).then_some(t.features[0])
                }),
                servo("θ (servo)", |s| measured(s).then_some(s.features[0])),
                goal("θ*", |s| Some(s.features_goal[0])),
            ],
            span_s,
        },
        TimePlot {
            file: "rho.png",
            title: "stripe distance ρ (px), sheet 1",
            lines: vec![
                real("ρ (truth)", |t| {
                    (t.sheet_count > 0).then_some(t.features[1])
                }),
                servo("ρ (servo)", |s| measured(s).then_some(s.features[1])),
                goal("ρ*", |s| Some(s.features_goal[1])),
            ],
            span_s,
        },
        TimePlot {
            file: "speed.png",
            title: "‖v‖ (m/s) and ‖ω‖ (rad/s) commanded",
            lines: vec![
                Line {
                    name: "‖v‖",
                    segments: segments(status, t_ns, |s| Some(norm(s.twist_in_camera.linear_m_s))),
                    color: BLUE,
                    style: Style::Servo,
                },
                Line {
                    name: "‖ω‖",
                    segments: segments(status, t_ns, |s| {
                        Some(norm(s.twist_in_camera.angular_rad_s))
                    }),
                    color: RED,
                    style: Style::Servo,
                },
            ],
            span_s,
        },
    ]
}

fn time_plot(path: &Path, plot: &TimePlot, text: bool) -> Result<(), String> {
    let root = BitMapBackend::new(path, (900, 360)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let (mut y0, mut y1) = (f64::MAX, f64::MIN);
    for (_, y) in plot.lines.iter().flat_map(|l| l.segments.iter().flatten()) {
        y0 = y0.min(*y);
        y1 = y1.max(*y);
    }
    if y0 > y1 {
        (y0, y1) = (0.0, 1.0);
    }
    let (x0, mut x1) = plot.span_s;
    if x0.is_nan() || x1.is_nan() {
        return Err("a run without sim time".into());
    }
    if x0 >= x1 {
        x1 = x0 + 1.0;
    }
    let pad = ((y1 - y0) * 0.05).max(1e-9);
    let mut builder = ChartBuilder::on(&root);
    builder
        .margin(12)
        .x_label_area_size(if text { 32 } else { 8 })
        .y_label_area_size(if text { 64 } else { 8 });
    if text {
        builder.caption(plot.title, ("sans-serif", 20));
    }
    let mut chart = builder
        .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
        .map_err(|e| e.to_string())?;
    let mut mesh = chart.configure_mesh();
    if text {
        mesh.x_desc("sim time (s)");
    } else {
        mesh.disable_x_mesh()
            .disable_y_mesh()
            .x_labels(0)
            .y_labels(0);
    }
    mesh.draw().map_err(|e| e.to_string())?;
    // The truth first, so the servo's line is drawn over it.
    let mut order: Vec<&Line> = plot.lines.iter().collect();
    order.sort_by_key(|l| l.style != Style::Truth);
    for line in order {
        let style = match line.style {
            Style::Truth => line.color.stroke_width(6),
            Style::Servo => line.color.stroke_width(2),
            Style::Goal => line.color.stroke_width(1),
        };
        let mut labelled = false;
        for run in &line.segments {
            let drawn = if line.style == Style::Goal {
                chart
                    .draw_series(DashedLineSeries::new(run.iter().copied(), 8, 6, style))
                    .map_err(|e| e.to_string())?
            } else {
                chart
                    .draw_series(LineSeries::new(run.iter().copied(), style))
                    .map_err(|e| e.to_string())?
            };
            if text && !labelled {
                labelled = true;
                drawn
                    .label(line.name)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], style));
            }
        }
    }
    if text {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| e.to_string())?;
    }
    root.present().map_err(|e| e.to_string())
}

fn path_plot(path: &Path, truth: &[SimTruth], text: bool) -> Result<(), String> {
    let root = BitMapBackend::new(path, (900, 450)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let (left, right) = root.split_horizontally(450);
    let start = truth[0].start_in_world.position_m;
    let goal = truth[0].goal_in_world.position_m;
    for (area, (a, b), name) in [
        (left, (0usize, 2usize), "x–z plane (m)"),
        (right, (1, 2), "y–z plane (m)"),
    ] {
        let pts: Vec<(f64, f64)> = truth
            .iter()
            .map(|t| {
                (
                    t.camera_in_world.position_m[a],
                    t.camera_in_world.position_m[b],
                )
            })
            .collect();
        let (mut lo_a, mut hi_a, mut lo_b, mut hi_b) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for (x, y) in pts
            .iter()
            .chain([(start[a], start[b]), (goal[a], goal[b])].iter())
        {
            lo_a = lo_a.min(*x);
            hi_a = hi_a.max(*x);
            lo_b = lo_b.min(*y);
            hi_b = hi_b.max(*y);
        }
        let span = (hi_a - lo_a).max(hi_b - lo_b).max(1e-6) * 0.55;
        let (ca, cb) = (f64::midpoint(lo_a, hi_a), f64::midpoint(lo_b, hi_b));
        let mut builder = ChartBuilder::on(&area);
        builder
            .margin(12)
            .x_label_area_size(if text { 30 } else { 8 })
            .y_label_area_size(if text { 50 } else { 8 });
        if text {
            builder.caption(format!("camera path, {name}"), ("sans-serif", 18));
        }
        let mut chart = builder
            .build_cartesian_2d((ca - span)..(ca + span), (cb - span)..(cb + span))
            .map_err(|e| e.to_string())?;
        let mut mesh = chart.configure_mesh();
        if !text {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(|e| e.to_string())?;
        chart
            .draw_series(LineSeries::new(
                vec![(start[a], start[b]), (goal[a], goal[b])],
                BLACK.mix(0.5).stroke_width(1),
            ))
            .map_err(|e| e.to_string())?;
        chart
            .draw_series(LineSeries::new(pts, BLUE.stroke_width(2)))
            .map_err(|e| e.to_string())?;
        chart
            .draw_series([Circle::new((goal[a], goal[b]), 5, GREEN.filled())])
            .map_err(|e| e.to_string())?;
        chart
            .draw_series([Circle::new((start[a], start[b]), 5, RED.filled())])
            .map_err(|e| e.to_string())?;
    }
    root.present().map_err(|e| e.to_string())
}

/// Writes the plots into `dir`; returns the files written.
pub fn write_all(
    dir: &Path,
    truth: &[SimTruth],
    status: &[ServoStatus],
) -> Result<Vec<PathBuf>, String> {
    if truth.is_empty() || status.is_empty() {
        return Ok(Vec::new());
    }
    let text = reach_launcher::fonts::register_plot_font();
    if !text {
        println!(
            "reach: no TrueType font found ({}); plots are drawn without labels",
            reach_launcher::fonts::PLOT_FONTS[0]
        );
    }
    let mut files = Vec::new();
    for plot in prepare(truth, status) {
        let p = dir.join(plot.file);
        time_plot(&p, &plot, text)?;
        files.push(p);
    }
    let tr: Vec<&SimTruth> = truth
        .iter()
        .step_by((truth.len() / MAX_POINTS).max(1))
        .chain(truth.last())
        .collect();
    let owned: Vec<SimTruth> = tr.iter().map(|s| **s).collect();
    let p = dir.join("path.png");
    path_plot(&p, &owned, text)?;
    files.push(p);
    Ok(files)
}

/// A moving object's run (docs/moving.md): by the truth, the distance to
/// the moving face less the goal's (mm) and the lines' crossing's offset
/// from the face's centre (mm) of this run, beside the same scenario under
/// the plain law (no feed-forward, no centring; `plain`, a lockstep run).
/// Writes `tracking.png`; returns it.
pub fn write_tracking(
    dir: &Path,
    tracked: &[SimTruth],
    plain: &[SimTruth],
    goal_distance_m: f64,
) -> Result<PathBuf, String> {
    let tt_ns = |s: &SimTruth| s.header.sim_time_ns;
    let secs = |t: Option<&SimTruth>| t.map_or(f64::NAN, |t| t.header.sim_time_ns as f64 * 1e-9);
    let span_s = (
        secs(tracked.first()).min(secs(plain.first())),
        secs(tracked.last()).max(secs(plain.last())),
    );
    let distance = |truth: &[SimTruth]| {
        segments(truth, tt_ns, |t| {
            Some((t.distance_m - goal_distance_m) * 1e3)
        })
    };
    let offset = |truth: &[SimTruth]| {
        segments(truth, tt_ns, |t| {
            let c = t.centre_offset_m;
            Some((c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt() * 1e3)
        })
    };
    let plot = TimePlot {
        file: "tracking.png",
        title: "moving face, by the truth: r − r* and the offset from the face centre (mm)",
        lines: vec![
            Line {
                name: "r − r*, plain law",
                segments: distance(plain),
                color: RGBColor(255, 140, 120),
                style: Style::Truth,
            },
            Line {
                name: "offset from centre, plain law",
                segments: offset(plain),
                color: RGBColor(150, 200, 150),
                style: Style::Truth,
            },
            Line {
                name: "r − r*, this run",
                segments: distance(tracked),
                color: BLUE,
                style: Style::Servo,
            },
            Line {
                name: "offset from centre, this run",
                segments: offset(tracked),
                color: RGBColor(0, 120, 0),
                style: Style::Servo,
            },
        ],
        span_s,
    };
    let text = reach_launcher::fonts::register_plot_font();
    let p = dir.join(plot.file);
    time_plot(&p, &plot, text)?;
    Ok(p)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 120 s run at 10 ms: reachd waits for the sensor for 1 s, acquires
    /// (τ reported as 0) until 5 s, then servoes with τ = 2 - t/120.
    fn run() -> (Vec<SimTruth>, Vec<ServoStatus>) {
        let (mut truth, mut status) = (Vec::new(), Vec::new());
        for k in 0..=12_000u64 {
            let t_s = k as f64 * 0.01;
            let ns = k * 10_000_000;
            let mut t = SimTruth::default();
            t.header.sim_time_ns = ns;
            t.tau = 2.0 - t_s / 120.0;
            t.sheet_count = 2;
            t.features[0] = 0.1;
            t.features[1] = 50.0;
            truth.push(t);
            let mut s = ServoStatus::default();
            s.header.sim_time_ns = ns;
            s.tau_goal = 1.0;
            let state = if t_s < 1.0 {
                ServoState::WaitingForSensor
            } else if t_s < 5.0 {
                ServoState::Acquiring
            } else {
                ServoState::Servoing
            };
            s.state = state as u32;
            if state != ServoState::WaitingForSensor {
                s.sheet_count = 2;
                s.features[0] = 0.1;
                s.features[1] = 50.0;
            }
            if state == ServoState::Servoing {
                s.tau = t.tau;
            }
            status.push(s);
        }
        (truth, status)
    }

    fn line<'a>(plots: &'a [TimePlot], file: &str, name: &str) -> &'a Line {
        plots
            .iter()
            .find(|p| p.file == file)
            .and_then(|p| p.lines.iter().find(|l| l.name == name))
            .unwrap_or_else(|| panic!("{file}: no line {name}"))
    }

    fn last_x(l: &Line) -> f64 {
        l.segments.last().and_then(|r| r.last()).expect("points").0
    }

    fn first_x(l: &Line) -> f64 {
        l.segments
            .first()
            .and_then(|r| r.first())
            .expect("points")
            .0
    }

    #[test]
    fn every_line_ends_where_the_run_ends_even_decimated() {
        let (truth, status) = run();
        let plots = prepare(&truth, &status);
        for p in &plots {
            assert!(
                p.span_s.0.abs() < 1e-9 && (p.span_s.1 - 120.0).abs() < 1e-9,
                "{}: x axis {:?}",
                p.file,
                p.span_s
            );
            for l in &p.lines {
                // 12001 points decimated by 3: 11999 is not a multiple of 3,
                // the last must be kept anyway.
                assert!(
                    (last_x(l) - 120.0).abs() < 1e-9,
                    "{} {} ends at {}",
                    p.file,
                    l.name,
                    last_x(l)
                );
                let n: usize = l.segments.iter().map(Vec::len).sum();
                assert!(n <= MAX_POINTS + 2, "{} {}: {n} points", p.file, l.name);
            }
        }
    }

    #[test]
    fn no_servo_value_before_the_servo_has_one() {
        let (truth, status) = run();
        let plots = prepare(&truth, &status);
        let tau = line(&plots, "tau.png", "τ (servo)");
        // τ from the first Servoing status (5 s), never the 0 of acquiring.
        assert!((first_x(tau) - 5.0).abs() < 0.03 + 1e-9, "{}", first_x(tau));
        assert!(tau.segments.iter().flatten().all(|(_, y)| *y > 0.0));
        // θ and ρ from the first measured status (1 s), not the waiting zeros.
        for (file, name) in [("theta.png", "θ (servo)"), ("rho.png", "ρ (servo)")] {
            let l = line(&plots, file, name);
            assert!(
                (first_x(l) - 1.0).abs() < 0.03 + 1e-9,
                "{name} {}",
                first_x(l)
            );
            assert!(l.segments.iter().flatten().all(|(_, y)| *y != 0.0));
        }
        // The truth is there from the start.
        assert!(first_x(line(&plots, "tau.png", "τ (truth)")).abs() < 1e-12);
    }

    #[test]
    fn a_servo_without_a_value_in_the_middle_leaves_a_gap() {
        let (truth, mut status) = run();
        for s in &mut status[6000..6100] {
            s.tau = 0.0;
        }
        let plots = prepare(&truth, &status);
        let tau = line(&plots, "tau.png", "τ (servo)");
        assert_eq!(tau.segments.len(), 2, "one gap");
        let end_of_first = tau.segments[0].last().unwrap().0;
        let start_of_second = tau.segments[1][0].0;
        assert!(end_of_first < 60.0 && start_of_second >= 61.0 - 1e-9);
    }

    #[test]
    fn the_servo_is_drawn_over_the_truth() {
        let (truth, status) = run();
        let plots = prepare(&truth, &status);
        let p = plots.iter().find(|p| p.file == "tau.png").unwrap();
        let truth_line = line(&plots, "tau.png", "τ (truth)");
        let servo_line = line(&plots, "tau.png", "τ (servo)");
        assert_eq!(
            (truth_line.style, servo_line.style),
            (Style::Truth, Style::Servo)
        );
        assert_ne!(truth_line.color, servo_line.color);
        let dir = std::env::temp_dir().join(format!("reach-plots-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("tau.png");
        time_plot(&path, p, false).unwrap();
        assert!(std::fs::metadata(&path).unwrap().len() > 1000);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
