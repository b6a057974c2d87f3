//! The latency distributions at a glance: one CDF per series on a
//! logarithmic time axis.

use crate::stats::Series;
use plotters::prelude::*;
use std::path::Path;

const COLORS: [RGBColor; 10] = [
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
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(|x| e(&x))?;
    }
    root.present().map_err(|x| e(&x))
}
