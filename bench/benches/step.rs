//! `Servo::step` on the workcell profile: one sheet (480 rows) and two sheets
//! (480 rows + 640 columns). Criterion gives the median; a second pass times
//! 100 000 single calls for p50/p99/max.
//!
//! With `REACH_STEP_CALLS=N` (and optionally `REACH_STEP_SHEETS=1|2`) it only
//! runs N steps per sheet count and exits: the mode to run under
//! `valgrind --tool=callgrind --toggle-collect='*Servo*step*'`, whose
//! instruction counts, unlike wall time, do not depend on the machine's load.

use criterion::Criterion;
use reach_bench::{percentile, workcell_inputs};
use reach_core::servo::Inputs;
use std::hint::black_box;
use std::time::Instant;

fn bench_step(c: &mut Criterion) {
    for sheets in [1usize, 2] {
        let (mut servo, _, mut inputs) = workcell_inputs(sheets, 256);
        let mut k = 0u64;
        c.bench_function(&format!("step/workcell/{sheets}-sheet"), |b| {
            b.iter(|| {
                k += 1;
                let i = (k % 256) as usize;
                // Time must advance, or the servo would reject the sample.
                inputs[i].0.header.sim_time_ns = k * 1_000_000;
                let (sample, robot) = &inputs[i];
                black_box(servo.step(&Inputs { sample, robot }))
            });
        });
    }
}

fn percentiles() {
    for sheets in [1usize, 2] {
        let (mut servo, _, mut inputs) = workcell_inputs(sheets, 256);
        let mut times = Vec::with_capacity(100_000);
        for k in 0..100_000u64 {
            let i = (k % 256) as usize;
            inputs[i].0.header.sim_time_ns = (k + 1) * 1_000_000;
            let (sample, robot) = &inputs[i];
            let start = Instant::now();
            let out = servo.step(&Inputs { sample, robot });
            times.push(start.elapsed().as_nanos() as u64);
            assert!(out.rejection.is_none(), "{:?}", out.rejection);
            black_box(out);
        }
        times.sort_unstable();
        println!(
            "step/workcell/{sheets}-sheet single calls: p50 {:.2} µs, p99 {:.2} µs, max {:.2} µs over {} calls",
            percentile(&times, 0.5) as f64 / 1e3,
            percentile(&times, 0.99) as f64 / 1e3,
            *times.last().unwrap_or(&0) as f64 / 1e3,
            times.len()
        );
    }
}

/// N steps per sheet count, nothing timed (for callgrind).
fn profile_only(calls: u64) {
    let only = std::env::var("REACH_STEP_SHEETS").ok();
    for sheets in [1usize, 2] {
        if only.as_deref().is_some_and(|o| o != sheets.to_string()) {
            continue;
        }
        let (mut servo, _, mut inputs) = workcell_inputs(sheets, 256);
        for k in 0..calls {
            let i = (k % 256) as usize;
            inputs[i].0.header.sim_time_ns = (k + 1) * 1_000_000;
            let (sample, robot) = &inputs[i];
            let out = servo.step(&Inputs { sample, robot });
            assert!(out.rejection.is_none(), "{:?}", out.rejection);
            black_box(out);
        }
        println!("step/workcell/{sheets}-sheet: {calls} steps");
    }
}

fn main() {
    if let Some(calls) = std::env::var("REACH_STEP_CALLS")
        .ok()
        .and_then(|n| n.parse().ok())
    {
        profile_only(calls);
        return;
    }
    percentiles();
    let mut c = Criterion::default().configure_from_args();
    bench_step(&mut c);
    c.final_summary();
}
