//! `reach-bench soak --minutes M`: the whole cell at 1 kHz in realtime with
//! the recorder for M minutes (issue 11). Reports each process's RSS at the
//! start (after a warm-up) and the end, reachd's deadline misses, rejected
//! samples and loop allocations, and the recorder's gaps per stream.
//! Targets over 10 minutes: RSS growth ≤ 1 MiB per process, 0 recorder
//! gaps, 0 loop heap allocations.

use ipc_types::ServoStatus;
use reach_bench::cell::{Launch, err, realtime_workcell, status_subscriber, stop};
use std::fmt::Write as _;
use std::path::Path;
use std::process::Child;
use std::time::{Duration, Instant};

const NAMES: [&str; 3] = ["reachd", "reach-sim", "reach-rec"];

/// VmRSS of a process, KiB.
fn rss_kib(child: &Child) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{}/status", child.id())).ok()?;
    text.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
}

/// `stream=X count=N gaps=G` lines of the recorder's log.
fn recorder_gaps(log: &Path) -> Vec<(String, u64, u64)> {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    text.lines()
        .filter(|l| l.contains("recorded") && l.contains("gaps="))
        .filter_map(|l| {
            let field = |k: &str| {
                l.split_whitespace()
                    .find_map(|w| w.strip_prefix(k))
                    .map(|v| v.trim_matches('"').to_string())
            };
            Some((
                field("stream=")?,
                field("count=")?.parse().ok()?,
                field("gaps=")?.parse().ok()?,
            ))
        })
        .collect()
}

pub fn run(minutes: f64, out: &Path) -> Result<(), String> {
    let dir = std::env::temp_dir().join(format!("reach-soak-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| err("run dir", e))?;
    std::fs::create_dir_all(out).map_err(|e| err("out dir", e))?;
    let ns = format!("soak{}", std::process::id());
    let config_path = crate::latency::workcell_config_file(&dir, &ns)?;
    let node = reach_rt::ipc::node("soak-probe").map_err(|e| e.to_string())?;
    let status = status_subscriber(&node, &ns)?;
    let launch = Launch { dir: &dir };
    let start = |name: &str, args: &[&str]| launch.start(name, name, args);
    let mcap = dir.join("soak.mcap");
    let seconds = minutes * 60.0;
    let mut recorder = start(
        "reach-rec",
        &[
            "--namespace",
            &ns,
            "--out",
            mcap.to_str().unwrap_or_default(),
        ],
    )?;
    let mut daemon = start(
        "reachd",
        &["--config", config_path.to_str().unwrap_or_default()],
    )?;
    let duration = format!("{}", seconds + 30.0);
    let mut sim = start("reach-sim", &realtime_workcell(&ns, &duration))?;
    let newest = |status: &iceoryx2::port::subscriber::Subscriber<_, ServoStatus, ()>| {
        let mut last = None;
        while let Ok(Some(s)) = status.receive() {
            last = Some(*s.payload());
        }
        last
    };
    // Warm-up: the reach converges and every buffer has been touched.
    let t0 = Instant::now();
    let mut last = None;
    while t0.elapsed() < Duration::from_secs(15) {
        last = newest(&status).or(last);
        std::thread::sleep(Duration::from_millis(50));
    }
    let children = [&daemon, &sim, &recorder];
    let rss0: Vec<Option<u64>> = children.iter().map(|c| rss_kib(c)).collect();
    let first = last.ok_or("no status from reachd")?;
    println!("soak: {minutes} min from now (warm-up done)");
    let soak = Instant::now();
    while soak.elapsed() < Duration::from_secs_f64(seconds) {
        last = newest(&status).or(last);
        std::thread::sleep(Duration::from_millis(200));
    }
    let children = [&daemon, &sim, &recorder];
    let rss1: Vec<Option<u64>> = children.iter().map(|c| rss_kib(c)).collect();
    let end = last.ok_or("no status from reachd")?;
    stop(&mut sim);
    stop(&mut daemon);
    std::thread::sleep(Duration::from_millis(300));
    stop(&mut recorder);
    let gaps = recorder_gaps(&dir.join("reach-rec.log"));

    let (c0, c1) = (first.counters, end.counters);
    let total_gaps: u64 = gaps.iter().map(|g| g.2).sum();
    let json = serde_json::json!({
        "minutes": minutes,
        "rss_kib": NAMES.iter().zip(rss0.iter().zip(&rss1)).map(|(n, (a, b))| {
            (n.to_string(), serde_json::json!({ "start": a, "end": b,
                "growth": a.zip(*b).map(|(a, b)| b as i64 - a as i64) }))
        }).collect::<serde_json::Map<_, _>>(),
        "ticks": c1.ticks - c0.ticks,
        "deadline_misses": c1.deadline_misses - c0.deadline_misses,
        "rejected_samples": c1.rejected_samples() - c0.rejected_samples(),
        "loop_heap_allocations": c1.loop_heap_allocations,
        "recorder": gaps.iter().map(|(s, n, g)| (s.clone(), serde_json::json!({ "count": n, "gaps": g })))
            .collect::<serde_json::Map<_, _>>(),
        "recorder_gaps": total_gaps,
        "final_state": ipc_types::ServoState::from_u32(end.state).name(),
    });
    let mut md =
        format!("# Soak: {minutes} min, realtime 1 kHz, reachd + reach-sim + reach-rec\n\n");
    let _ = writeln!(
        md,
        "| process | RSS start KiB | RSS end KiB | growth KiB |\n|---|---|---|---|"
    );
    for (n, (a, b)) in NAMES.iter().zip(rss0.iter().zip(&rss1)) {
        let growth = a
            .zip(*b)
            .map_or("?".into(), |(a, b)| (b as i64 - a as i64).to_string());
        let kib = |x: &Option<u64>| x.map_or("?".into(), |v| v.to_string());
        let _ = writeln!(md, "| {n} | {} | {} | {growth} |", kib(a), kib(b));
    }
    let _ = writeln!(
        md,
        "\nticks {}, deadline misses {}, rejected samples {}, loop heap allocations {}, recorder gaps {total_gaps}, final state {}",
        c1.ticks - c0.ticks,
        c1.deadline_misses - c0.deadline_misses,
        c1.rejected_samples() - c0.rejected_samples(),
        c1.loop_heap_allocations,
        json["final_state"]
    );
    std::fs::write(
        out.join("soak.json"),
        serde_json::to_string_pretty(&json).unwrap_or_default(),
    )
    .map_err(|e| err("soak.json", e))?;
    std::fs::write(out.join("soak.md"), &md).map_err(|e| err("soak.md", e))?;
    print!("{md}");
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
