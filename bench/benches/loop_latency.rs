//! reachd's loop on the wall clock: a realtime run at 1 kHz against
//! reach-sim, read back from the status stream (step time and wake-up
//! lateness, as the daemon measures them in process), with the floor in
//! the same run: a cyclictest-style thread sleeping to absolute 1 kHz
//! deadlines on CLOCK_MONOTONIC in this process. Ends with reachd's RSS.
//!
//! `REACH_BENCH_SECONDS` sets the length (default 60). Needs the release
//! binaries: `cargo build --release` first.

use ipc_types::{ServoStatus, service as leaf};
use reach_bench::cell::{Launch, realtime_workcell, stop as stop_child};
use reach_bench::percentile;
use reach_rt::control_loop::sleep_until;
use reach_rt::ipc::{monotonic_ns, service};
use std::fmt::Write as _;
use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

fn rss_kib(pid: u32, key: &str) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with(key))
                .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        })
        .unwrap_or(0)
}

fn summary(label: &str, mut v: Vec<i64>) -> String {
    v.sort_unstable();
    let as_u: Vec<u64> = v.iter().map(|x| (*x).max(0) as u64).collect();
    format!(
        "| {label} | {} | {:.1} | {:.1} | {:.1} |",
        v.len(),
        percentile(&as_u, 0.5) as f64 / 1e3,
        percentile(&as_u, 0.99) as f64 / 1e3,
        *as_u.last().unwrap_or(&0) as f64 / 1e3
    )
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    let seconds: u64 = std::env::var("REACH_BENCH_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(60);
    let ns = format!("bench{}", std::process::id());
    let config = std::env::temp_dir().join(format!("{ns}.toml"));
    let mut cfg = reach_rt::config::DaemonConfig::defaults();
    cfg.servo.start_armed = true;
    std::fs::write(&config, reach_rt::config::to_toml(&cfg)).unwrap();
    let dir = std::env::temp_dir().join(&ns);
    std::fs::create_dir_all(&dir).expect("run dir");
    let launch = Launch { dir: &dir };
    let mut daemon = launch
        .start(
            "reachd",
            "reachd",
            &["--config", config.to_str().unwrap(), "--namespace", &ns],
        )
        .expect("reachd");
    let duration = (seconds + 10).to_string();
    let mut sim = launch
        .start("reach-sim", "reach-sim", &realtime_workcell(&ns, &duration))
        .expect("reach-sim");

    // The floor: timer wake-up lateness at 1 kHz in this process, same run.
    let stop = Arc::new(AtomicBool::new(false));
    let floor = {
        let stop = Arc::clone(&stop);
        std::thread::spawn(move || {
            let mut late = Vec::with_capacity(100_000);
            let mut deadline = monotonic_ns() + 1_000_000;
            while !stop.load(Ordering::Relaxed) {
                sleep_until(deadline);
                late.push(monotonic_ns() as i64 - deadline as i64);
                deadline += 1_000_000;
            }
            late
        })
    };

    let node = reach_rt::ipc::node("bench-probe").unwrap();
    let sub = service::<ServoStatus>(&node, &ns, leaf::STATUS)
        .unwrap()
        .subscriber_builder()
        .buffer_size(128)
        .create()
        .unwrap();
    std::thread::sleep(Duration::from_secs(1)); // let the loop settle before measuring
    while sub.receive().ok().flatten().is_some() {}
    let (mut step, mut late) = (Vec::new(), Vec::new());
    let mut last = None;
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(seconds) {
        while let Ok(Some(s)) = sub.receive() {
            late.push(s.timing.late_ns);
            if s.timing.step_ns > 0 {
                step.push(s.timing.step_ns as i64);
            }
            last = Some(*s.payload());
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let rss = rss_kib(daemon.id(), "VmRSS:");
    let hwm = rss_kib(daemon.id(), "VmHWM:");
    stop.store(true, Ordering::Relaxed);
    let floor = floor.join().unwrap();
    stop_child(&mut sim);
    stop_child(&mut daemon);
    let last = last.expect("status received");

    let mut report = String::new();
    let _ = write!(
        report,
        "# reachd loop latency ({seconds} s realtime run at 1 kHz, workcell, 2 cores)\n\n"
    );
    report.push_str("| measure | n | p50 µs | p99 µs | max µs |\n|---|---|---|---|---|\n");
    report.push_str(&summary("reachd Servo::step time", step));
    report.push('\n');
    report.push_str(&summary("reachd wake-up lateness", late));
    report.push('\n');
    report.push_str(&summary(
        "floor: clock_nanosleep lateness (bench thread)",
        floor,
    ));
    report.push('\n');
    let _ = write!(
        report,
        "\nreachd RSS {rss} KiB (peak {hwm} KiB); counters at the end: ticks {}, deadline misses {}, rejected samples {}, stale ticks {}.\n",
        last.counters.ticks,
        last.counters.deadline_misses,
        last.counters.rejected_samples(),
        last.counters.stale_ticks
    );
    print!("{report}");
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("reports");
    let _ = std::fs::create_dir_all(&dir);
    if let Ok(mut f) = std::fs::File::create(dir.join("loop_latency.md")) {
        let _ = f.write_all(report.as_bytes());
    }
}
