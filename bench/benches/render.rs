//! reach-sim's renderer: time per sample, 480 rows, a 6-face box, one and
//! two sheets (the second sheet scans 640 columns). Percentiles over
//! 20 000 samples along a moving camera.

use ipc_types::StripeSample;
use reach_bench::percentile;
use reach_sim::Simulator;
use reach_sim::scenario::Scenario;
use std::time::Instant;

fn main() {
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    for sheets in [1usize, 2] {
        let mut s = Scenario::from_toml(Scenario::bundled("workcell").unwrap()).unwrap();
        s.sheets.truncate(sheets);
        let mut sim = Simulator::new(s).unwrap();
        let mut sample = Box::new(StripeSample::default());
        let mut times = Vec::with_capacity(20_000);
        let mut points = 0u64;
        for k in 0..20_000u64 {
            let t = Instant::now();
            sim.sample(k, &mut sample);
            times.push(t.elapsed().as_nanos() as u64);
            std::hint::black_box(&sample);
            // Sway about the start pose so the stripe stays on the box.
            let sign = if (k / 1000) % 2 == 0 { 1.0 } else { -1.0 };
            points += u64::from(
                sample.sheets[..sheets]
                    .iter()
                    .map(|p| p.point_count)
                    .sum::<u32>(),
            );
            sim.command(
                [0.0, 0.0, 0.02 * sign],
                [0.05 * sign, 0.0, 0.2 * sign],
                false,
                k + 1,
            );
            sim.advance();
        }
        times.sort_unstable();
        println!(
            "render/workcell/{sheets}-sheet (6 faces): p50 {:.1} µs, p99 {:.1} µs, max {:.1} µs, {:.0} points per sample on average",
            percentile(&times, 0.5) as f64 / 1e3,
            percentile(&times, 0.99) as f64 / 1e3,
            *times.last().unwrap() as f64 / 1e3,
            points as f64 / 20_000.0
        );
    }
}
