//! PNG plots of a demo run for people without Foxglove: τ, θ, ρ with their
//! goals, ‖v‖ and ‖ω‖ over sim time, and the camera path projected on two
//! planes next to the straight line from start to goal.
//!
//! Text needs a TrueType font; the first of a few usual system paths is
//! used. Without one the plots are still drawn, with a note on stdout.

use ipc_types::{ServoStatus, SimTruth};
use plotters::prelude::*;
use std::path::{Path, PathBuf};

type Series<'a> = (&'a str, Vec<(f64, f64)>, RGBColor);

fn time_plot(path: &Path, title: &str, series: &[Series<'_>], text: bool) -> Result<(), String> {
    let root = BitMapBackend::new(path, (900, 360)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let points = || series.iter().flat_map(|(_, s, _)| s.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (x, y) in points() {
        if y.is_finite() {
            x0 = x0.min(*x);
            x1 = x1.max(*x);
            y0 = y0.min(*y);
            y1 = y1.max(*y);
        }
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
        builder.caption(title, ("sans-serif", 20));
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
    for (name, s, color) in series {
        let drawn = chart
            .draw_series(LineSeries::new(
                s.iter().copied().filter(|(_, y)| y.is_finite()),
                color.stroke_width(2),
            ))
            .map_err(|e| e.to_string())?;
        if text {
            let c = *color;
            drawn.label(*name).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2))
            });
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
    // Decimate to at most ~4000 points per series.
    let step = (status.len() / 4000).max(1);
    let st: Vec<&ServoStatus> = status
        .iter()
        .step_by(step)
        .filter(|s| s.header.sim_time_ns > 0)
        .collect();
    let tr: Vec<&SimTruth> = truth.iter().step_by((truth.len() / 4000).max(1)).collect();
    let t = |ns: u64| ns as f64 * 1e-9;
    let series = |f: &dyn Fn(&ServoStatus) -> f64| {
        st.iter()
            .map(|s| (t(s.header.sim_time_ns), f(s)))
            .collect::<Vec<_>>()
    };
    let truth_series = |f: &dyn Fn(&SimTruth) -> f64| {
        tr.iter()
            .map(|s| (t(s.header.sim_time_ns), f(s)))
            .collect::<Vec<_>>()
    };
    let norm = |v: [f64; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    let mut files = Vec::new();
    let mut plot = |name: &str, title: &str, s: Vec<Series<'_>>| -> Result<(), String> {
        let p = dir.join(name);
        time_plot(&p, title, &s, text)?;
        files.push(p);
        Ok(())
    };
    plot(
        "tau.png",
        "distance ratio τ",
        vec![
            ("τ (servo)", series(&|s| s.tau), BLUE),
            ("τ (truth)", truth_series(&|s| s.tau), RED),
            ("τ*", series(&|s| s.tau_goal), BLACK),
        ],
    )?;
    plot(
        "theta.png",
        "stripe angle θ (rad), sheet 1",
        vec![
            ("θ (servo)", series(&|s| s.features[0]), BLUE),
            ("θ*", series(&|s| s.features_goal[0]), BLACK),
        ],
    )?;
    plot(
        "rho.png",
        "stripe distance ρ (px), sheet 1",
        vec![
            ("ρ (servo)", series(&|s| s.features[1]), BLUE),
            ("ρ*", series(&|s| s.features_goal[1]), BLACK),
        ],
    )?;
    plot(
        "speed.png",
        "‖v‖ (m/s) and ‖ω‖ (rad/s) commanded",
        vec![
            ("‖v‖", series(&|s| norm(s.twist_in_camera.linear_m_s)), BLUE),
            (
                "‖ω‖",
                series(&|s| norm(s.twist_in_camera.angular_rad_s)),
                RED,
            ),
        ],
    )?;
    let owned: Vec<SimTruth> = tr.iter().map(|s| **s).collect();
    let p = dir.join("path.png");
    path_plot(&p, &owned, text)?;
    files.push(p);
    Ok(files)
}
