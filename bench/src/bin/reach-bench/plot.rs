//! The latency distributions at a glance: one CDF per series on a
//! logarithmic time axis.

use crate::stats::Series;
use plotters::prelude::*;
use std::path::Path;

pub const COLORS: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// Draws the series labels of `chart` in one style for every plot.
fn legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
    font_px: u32,
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", font_px))
        .draw()
        .map_err(|x| x.to_string())
}

/// One line per series in the plots' colours, in turn; labelled for the
/// legend when the plot has text.
fn draw_lines<'a, 'n, DB, CT, L>(
    chart: &mut ChartContext<'a, DB, CT>,
    lines: impl Iterator<Item = (&'n str, L)>,
    text: bool,
) -> Result<(), String>
where
    DB: DrawingBackend + 'a,
    DB::ErrorType: 'static,
    CT: CoordTranslate<From = (f64, f64)>,
    L: IntoIterator<Item = (f64, f64)>,
{
    for (i, (name, points)) in lines.enumerate() {
        let color = COLORS[i % COLORS.len()];
        let drawn = chart
            .draw_series(LineSeries::new(points, color.stroke_width(2)))
            .map_err(|x| x.to_string())?;
        if text {
            drawn.label(name).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(3))
            });
        }
    }
    Ok(())
}

/// Writes a PNG with the empirical CDF of each series (x: µs, log scale).
pub fn cdf(path: &Path, series: &[&Series]) -> Result<(), String> {
    let text = reach_launcher::fonts::register_plot_font();
    let e = |e: &dyn std::fmt::Display| e.to_string();
    let root = BitMapBackend::new(path, (1200, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(&x))?;
    let mut chart = ChartBuilder::on(&root);
    chart.margin(16).x_label_area_size(44).y_label_area_size(56);
    if text {
        chart.caption(
            "reachd latency: CDF per series (log time axis)",
            ("sans-serif", 24),
        );
    }
    let mut chart = chart
        .build_cartesian_2d((0.5f64..20_000f64).log_scale(), 0f64..1f64)
        .map_err(|x| e(&x))?;
    let mut mesh = chart.configure_mesh();
    mesh.x_desc("latency (µs)")
        .y_desc("fraction of samples ≤ x");
    if !text {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw().map_err(|x| e(&x))?;
    for (i, s) in series.iter().enumerate() {
        let mut v: Vec<f64> = s
            .values_ns
            .iter()
            .map(|x| (*x as f64 / 1e3).max(0.5))
            .collect();
        v.sort_by(f64::total_cmp);
        if v.is_empty() {
            continue;
        }
        let n = v.len() as f64;
        // At most ~2000 points per curve, always including the tail.
        let stride = (v.len() / 2000).max(1);
        let points: Vec<(f64, f64)> = v
            .iter()
            .enumerate()
            .filter(|(k, _)| k % stride == 0 || *k + 1 == v.len())
            .map(|(k, x)| (*x, (k + 1) as f64 / n))
            .collect();
        let color = COLORS[i % COLORS.len()];
        let drawn = chart
            .draw_series(LineSeries::new(points, color.stroke_width(2)))
            .map_err(|x| e(&x))?;
        if text {
            let s = s.summary();
            drawn
                .label(format!(
                    "{} (p50 {:.0}, p99 {:.0} µs)",
                    series[i].name, s.p50, s.p99
                ))
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(3))
                });
        }
    }
    if text {
        legend(&mut chart, SeriesLabelPosition::LowerRight, 14)?;
    }
    root.present().map_err(|x| e(&x))
}

/// One signal of a run, for a panel.
type Pick = fn(&crate::compare::PlotSeries) -> &Vec<f64>;

/// The comparison's plots for one case: `compare-{case}-signals.png` (τ,
/// θ−θ*, ρ−ρ*, |v|, |ω| over time, one colour per controller) and
/// `compare-{case}-paths.png` (the camera paths seen from the side and from
/// above, with the straight segment to the goal).
pub fn comparison(
    dir: &Path,
    case: &str,
    runs: &[(&str, &reach_launcher::lockstep::RunRecord)],
) -> Result<(), String> {
    use crate::compare::PlotSeries;
    let text = reach_launcher::fonts::register_plot_font();
    let e = |e: &dyn std::fmt::Display| e.to_string();
    let series: Vec<(&str, PlotSeries)> =
        runs.iter().map(|(n, r)| (*n, PlotSeries::of(r))).collect();
    let signals = dir.join(format!("compare-{case}-signals.png"));
    let root = BitMapBackend::new(&signals, (1400, 1500)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(&x))?;
    let panels = root.split_evenly((5, 1));
    let picks: [(&str, Pick); 5] = [
        ("τ", |s| &s.tau),
        ("θ − θ* (°), sheet 0", |s| &s.theta_deg),
        ("ρ − ρ* (px), sheet 0", |s| &s.rho_px),
        ("|v| commanded (m/s)", |s| &s.v),
        ("|ω| commanded (rad/s)", |s| &s.w),
    ];
    let t_max = series
        .iter()
        .filter_map(|(_, s)| s.t.last().copied())
        .fold(1e-3, f64::max);
    for (panel, (label, pick)) in panels.iter().zip(picks) {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for (_, s) in &series {
            for v in pick(s) {
                lo = lo.min(*v);
                hi = hi.max(*v);
            }
        }
        if !(lo.is_finite() && hi.is_finite()) {
            continue;
        }
        let pad = ((hi - lo) * 0.05).max(1e-9);
        let mut chart = ChartBuilder::on(panel);
        chart.margin(10).x_label_area_size(30).y_label_area_size(70);
        if text {
            chart.caption(format!("{case}: {label}"), ("sans-serif", 18));
        }
        let mut chart = chart
            .build_cartesian_2d(0f64..t_max, (lo - pad)..(hi + pad))
            .map_err(|x| e(&x))?;
        let mut mesh = chart.configure_mesh();
        if text {
            mesh.x_desc("sim time (s)");
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(|x| e(&x))?;
        let lines = series
            .iter()
            .map(|(name, s)| (*name, s.t.iter().copied().zip(pick(s).iter().copied())));
        draw_lines(&mut chart, lines, text)?;
        if text {
            legend(&mut chart, SeriesLabelPosition::UpperRight, 13)?;
        }
    }
    root.present().map_err(|x| e(&x))?;
    let paths = dir.join(format!("compare-{case}-paths.png"));
    let root = BitMapBackend::new(&paths, (1400, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(&x))?;
    let halves = root.split_evenly((1, 2));
    for (half, (axes, label)) in halves
        .iter()
        .zip([((0, 2), "x–z (side)"), ((0, 1), "x–y (above)")])
    {
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for (_, s) in &series {
            for p in s.position.iter().chain(std::iter::once(&[0.0; 3])) {
                for (k, a) in [axes.0, axes.1].into_iter().enumerate() {
                    lo[k] = lo[k].min(p[a]);
                    hi[k] = hi[k].max(p[a]);
                }
            }
        }
        let span = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(1e-3) * 0.55;
        let centre = [(hi[0] + lo[0]) * 0.5, (hi[1] + lo[1]) * 0.5];
        let mut chart = ChartBuilder::on(half);
        chart.margin(12).x_label_area_size(36).y_label_area_size(60);
        if text {
            chart.caption(
                format!("{case}: camera paths, {label} (m)"),
                ("sans-serif", 18),
            );
        }
        let mut chart = chart
            .build_cartesian_2d(
                (centre[0] - span)..(centre[0] + span),
                (centre[1] - span)..(centre[1] + span),
            )
            .map_err(|x| e(&x))?;
        let mut mesh = chart.configure_mesh();
        if !text {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(|x| e(&x))?;
        let lines = series
            .iter()
            .map(|(name, s)| (*name, s.position.iter().map(|p| (p[axes.0], p[axes.1]))));
        draw_lines(&mut chart, lines, text)?;
        // The straight segment from the start of the first run to the goal.
        if let Some(start) = series.first().and_then(|(_, s)| s.position.first()) {
            chart
                .draw_series(DashedLineSeries::new(
                    [(start[axes.0], start[axes.1]), (0.0, 0.0)],
                    6,
                    4,
                    BLACK.stroke_width(1),
                ))
                .map_err(|x| e(&x))?;
        }
        if text {
            legend(&mut chart, SeriesLabelPosition::UpperLeft, 13)?;
        }
    }
    root.present().map_err(|x| e(&x))
}
