//! `reach-bench bridge` (issue 17): reachd's status from its publish to a
//! Zenoh subscriber through reach-bridge over loopback TCP, beside the same
//! statuses to an iceoryx2 subscriber in the same run (both stamped against
//! the status header's CLOCK_MONOTONIC stamp, which reachd takes when the
//! tick wakes; same machine, same clock); the bridge's CPU (its /proc
//! utime + stime over wall time) at 50 Hz and at full rate; and reachd's
//! overruns, deadline misses and loop allocations across the whole run,
//! bridges starting, running and stopping included.

use crate::stats::{Series, TABLE_HEADER};
use ipc_types::{ServoStatus, service as leaf};
use reach_bench::cell::{Launch, cpu_seconds, err, realtime_workcell, stop};
use reach_launcher::remote::{ZenohSettings, telemetry_key};
use reach_rt::ipc::{monotonic_ns, service};
use std::fmt::Write as _;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// The status latencies over iceoryx2, measured on a thread of its own,
/// woken by reachd's `status_ready` like the bridge.
type Latest = Arc<std::sync::Mutex<Option<ServoStatus>>>;

fn ipc_side(
    ns: String,
    stop: Arc<AtomicBool>,
    latest: Latest,
) -> std::thread::JoinHandle<(Series, Option<ServoStatus>)> {
    std::thread::spawn(move || {
        let mut series = Series::new("status → iceoryx2 subscriber");
        let Ok(node) = reach_rt::ipc::node("bench-bridge-ipc") else {
            return (series, None);
        };
        let ports = service::<ServoStatus>(&node, &ns, leaf::STATUS)
            .ok()
            .and_then(|s| {
                s.subscriber_builder()
                    .buffer_size(reach_rt::ipc::SUBSCRIBER_MAX_BUFFER)
                    .create()
                    .ok()
            });
        let ready = reach_rt::ipc::event_service(&node, &ns, leaf::STATUS_READY)
            .ok()
            .and_then(|e| e.listener_builder().create().ok());
        let (Some(sub), Some(ready)) = (ports, ready) else {
            return (series, None);
        };
        let mut last = None;
        while !stop.load(Ordering::Acquire) {
            reach_rt::ipc::wait_for_event(&ready, Duration::from_millis(10));
            let _ = ready.try_wait(|_| {});
            while let Ok(Some(s)) = sub.receive() {
                let now = monotonic_ns();
                let st = *s.payload();
                series.push(now as i64 - st.header.stamp_ns as i64);
                last = Some(st);
            }
            if let Ok(mut l) = latest.lock() {
                *l = last;
            }
        }
        (series, last)
    })
}

/// Zenoh's own floor on this machine, measured in the same run: a peer
/// session puts a monotonic stamp at 50 Hz, express, over loopback TCP to
/// a client session's callback (both in this process, each with Zenoh's
/// own threads).
fn zenoh_floor(seconds: f64) -> Result<Series, String> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map_err(|e| err("free port", e))?
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let a = ZenohSettings {
        listen: vec![endpoint.clone()],
        ..ZenohSettings::default()
    }
    .open()
    .map_err(|e| e.to_string())?;
    let b = ZenohSettings {
        mode: "client".into(),
        connect: vec![endpoint],
        ..ZenohSettings::default()
    }
    .open()
    .map_err(|e| e.to_string())?;
    let arrivals: Arc<std::sync::Mutex<Vec<i64>>> = Arc::default();
    let sub = {
        let arrivals = Arc::clone(&arrivals);
        b.declare_subscriber("reach/floor")
            .callback(move |sample| {
                let now = monotonic_ns();
                let bytes = sample.payload().to_bytes();
                if let Ok(stamp) = <[u8; 8]>::try_from(&bytes[..])
                    && let Ok(mut a) = arrivals.lock()
                {
                    a.push(now as i64 - u64::from_le_bytes(stamp) as i64);
                }
            })
            .wait()
            .map_err(|e| err("zenoh subscriber", e))?
    };
    let publisher = a
        .declare_publisher("reach/floor")
        .congestion_control(zenoh::qos::CongestionControl::Drop)
        .express(true)
        .wait()
        .map_err(|e| err("zenoh publisher", e))?;
    std::thread::sleep(Duration::from_secs(1));
    arrivals.lock().map_err(|_| "arrivals")?.clear();
    let t0 = Instant::now();
    let mut next = Instant::now();
    while t0.elapsed() < Duration::from_secs_f64(seconds) {
        next += Duration::from_millis(20);
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
        let _ = publisher.put(monotonic_ns().to_le_bytes().to_vec()).wait();
    }
    std::thread::sleep(Duration::from_millis(100));
    drop(sub);
    let mut series = Series::new("Zenoh floor: put → subscriber, loopback TCP, 50 Hz");
    for v in arrivals.lock().map_err(|_| "arrivals")?.iter() {
        series.push(*v);
    }
    let _ = (a.close().wait(), b.close().wait());
    Ok(series)
}

struct Phase {
    label: &'static str,
    /// reachd's status before the bridge started and after it stopped.
    around: (ServoStatus, ServoStatus),
    zenoh: Series,
    bridge_cpu_pct: f64,
    forwarded: usize,
    seconds: f64,
}

pub fn run(seconds: f64, out: &Path) -> Result<(), String> {
    let dir = std::env::temp_dir().join(format!("reach-bench-bridge-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| err("run dir", e))?;
    std::fs::create_dir_all(out).map_err(|e| err("out dir", e))?;
    let ns = format!("bbridge{}", std::process::id());
    let config_path = crate::latency::workcell_config_file(&dir, &ns)?;
    let launch = Launch { dir: &dir };
    let start = |name: &str, tag: &str, args: &[&str]| launch.start(name, tag, args);
    let mut daemon = start(
        "reachd",
        "reachd",
        &["--config", config_path.to_str().unwrap_or_default()],
    )?;
    let duration = format!("{}", 2.0 * (seconds + 3.0) + 30.0);
    let mut sim = start("reach-sim", "reach-sim", &realtime_workcell(&ns, &duration))?;
    let stop_ipc = Arc::new(AtomicBool::new(false));
    let latest: Latest = Arc::default();
    let ipc = ipc_side(ns.clone(), Arc::clone(&stop_ipc), Arc::clone(&latest));
    // reachd's status now, after `settle` of statuses (its start-up behind).
    let status_after = |settle: Duration| -> Result<ServoStatus, String> {
        std::thread::sleep(settle);
        latest
            .lock()
            .ok()
            .and_then(|l| *l)
            .ok_or_else(|| "no status over iceoryx2".to_string())
    };
    // The same window with no bridge at all: what reachd's counters do by
    // themselves on this machine, to hold the bridge's phases against.
    let quiet_before = status_after(Duration::from_secs(1))?;
    let quiet_after = status_after(Duration::from_secs_f64(seconds + 3.5))?;
    let mut phases = Vec::new();
    for (label, rate) in [("50 Hz", "50.0"), ("full", "\"full\"")] {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .map_err(|e| err("free port", e))?
            .port();
        let cfg = dir.join(format!("bridge-{port}.toml"));
        std::fs::write(
            &cfg,
            format!(
                "cell = \"bench\"\nnamespace = \"{ns}\"\n[zenoh]\nlisten = [\"tcp/127.0.0.1:{port}\"]\n\
                 [telemetry]\nstatus = {rate}\ncommand = {rate}\nrobot_state = {rate}\ntruth = {rate}\n"
            ),
        )
        .map_err(|e| err("bridge config", e))?;
        let before = status_after(Duration::from_secs(1))?;
        let mut bridge = start(
            "reach-bridge",
            &format!("reach-bridge-{port}"),
            &["--config", cfg.to_str().unwrap_or_default()],
        )?;
        let session = ZenohSettings {
            mode: "client".into(),
            connect: vec![format!("tcp/127.0.0.1:{port}")],
            ..ZenohSettings::default()
        }
        .open()
        .map_err(|e| e.to_string())?;
        // Arrival is stamped in the subscriber's callback, as Zenoh delivers
        // it (no hand-over to another thread in the measurement).
        let arrivals: Arc<std::sync::Mutex<Vec<(u64, u64)>>> = Arc::default();
        let sub = {
            let arrivals = Arc::clone(&arrivals);
            session
                .declare_subscriber(telemetry_key("bench", "status"))
                .callback(move |sample| {
                    let now = monotonic_ns();
                    let stamp =
                        serde_json::from_slice::<serde_json::Value>(&sample.payload().to_bytes())
                            .ok()
                            .and_then(|d| d["stamp_ns"].as_u64())
                            .unwrap_or(0);
                    if let Ok(mut a) = arrivals.lock() {
                        a.push((now, stamp));
                    }
                })
                .wait()
                .map_err(|e| err("zenoh subscriber", e))?
        };
        // Warm-up: connections made, first messages through.
        std::thread::sleep(Duration::from_secs(2));
        arrivals.lock().map_err(|_| "arrivals")?.clear();
        let cpu0 = cpu_seconds(bridge.id()).ok_or("bridge CPU")?;
        let t0 = Instant::now();
        std::thread::sleep(Duration::from_secs_f64(seconds));
        let wall = t0.elapsed().as_secs_f64();
        let cpu1 = cpu_seconds(bridge.id()).ok_or("bridge CPU")?;
        drop(sub);
        let mut series = Series::new(&format!(
            "status → Zenoh subscriber via reach-bridge ({label})"
        ));
        for (now, stamp) in arrivals.lock().map_err(|_| "arrivals")?.iter() {
            if *stamp == 0 {
                return Err("a status document without stamp_ns".into());
            }
            series.push(*now as i64 - *stamp as i64);
        }
        let _ = session.close().wait();
        stop(&mut bridge);
        let after = status_after(Duration::from_millis(500))?;
        let forwarded = series.values_ns.len();
        phases.push(Phase {
            label,
            around: (before, after),
            zenoh: series,
            bridge_cpu_pct: 100.0 * (cpu1 - cpu0) / wall,
            forwarded,
            seconds: wall,
        });
    }
    let floor = zenoh_floor(seconds)?;
    stop_ipc.store(true, Ordering::Release);
    let (ipc_series, last) = ipc.join().map_err(|_| "iceoryx2 side panicked")?;
    let last = last.ok_or("no status over iceoryx2")?;
    stop(&mut sim);
    stop(&mut daemon);

    let c = &last.counters;
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# reach-bridge: status latency over Zenoh (loopback TCP) beside iceoryx2, bridge CPU\n\n\
         `reach-bench bridge --seconds {seconds}`: reachd (workcell, 1 kHz, timer) and reach-sim in \
         realtime; reach-bridge forwarding every stream at 50 Hz, then at full rate, each for \
         {seconds} s after a 2 s warm-up; a Zenoh client session in this process subscribed to \
         `reach/bench/status`; an iceoryx2 subscriber woken by `status_ready` on another thread of \
         this process for the whole run. Latency: CLOCK_MONOTONIC at arrival − the status's \
         stamp (taken when reachd's tick woke), so both include the tick's own work.\n"
    );
    let _ = writeln!(md, "{TABLE_HEADER}");
    let _ = writeln!(md, "{}", ipc_series.row());
    for p in &phases {
        let _ = writeln!(md, "{}", p.zenoh.row());
    }
    let _ = writeln!(md, "{}", floor.row());
    let _ = writeln!(
        md,
        "\n| bridge rate | forwarded statuses/s | bridge CPU % of one core | reachd ticks | connection ticks | overruns | deadline misses | loop heap allocations |\n|---|---|---|---|---|---|---|---|"
    );
    {
        let (b, a) = (&quiet_before.counters, &quiet_after.counters);
        let _ = writeln!(
            md,
            "| no bridge (baseline) | – | – | {} | {} | {} | {} | {} |",
            a.ticks - b.ticks,
            a.connection_ticks - b.connection_ticks,
            a.overruns - b.overruns,
            a.deadline_misses - b.deadline_misses,
            a.loop_heap_allocations
        );
    }
    for p in &phases {
        let (b, a) = (&p.around.0.counters, &p.around.1.counters);
        let _ = writeln!(
            md,
            "| {} | {:.0} | {:.2} | {} | {} | {} | {} | {} |",
            p.label,
            p.forwarded as f64 / p.seconds,
            p.bridge_cpu_pct,
            a.ticks - b.ticks,
            a.connection_ticks - b.connection_ticks,
            a.overruns - b.overruns,
            a.deadline_misses - b.deadline_misses,
            a.loop_heap_allocations
        );
    }
    let _ = writeln!(
        md,
        "\nreachd from just before the bridge started to just after it stopped: ticks; \
         connection ticks (the loop thread set up or tore down an iceoryx2 connection: the \
         bridge's command subscription; its status and control are reachd's relay thread's); \
         overruns (a tick's CPU work over the period, whatever the cause: the baseline row shows \
         what happens with no bridge); deadline misses (the unprioritised loop woken late). \
         Longest connection tick of the run: {:.0} µs CPU.",
        last.timing.max_connection_work_cpu_ns as f64 / 1e3
    );
    let _ = writeln!(
        md,
        "\nreachd over the whole run (its own start-up included): {} ticks, {} overruns, {} \
         deadline misses, longest tick {:.0} µs CPU, loop heap allocations {}.\n\n\
         Targets (issue 17): p99 ≤ 1 ms at 50 Hz; bridge CPU ≤ 5 % of one core at 50 Hz; 0 \
         overruns and 0 loop allocations attributable to the bridge.",
        c.ticks,
        c.overruns,
        c.deadline_misses,
        last.timing.max_work_cpu_ns as f64 / 1e3,
        c.loop_heap_allocations
    );
    let json = serde_json::json!({
        "seconds": seconds,
        "iceoryx2": ipc_series.json(),
        "zenoh_floor": floor.json(),
        "baseline_no_bridge": {
            "reachd_ticks": quiet_after.counters.ticks - quiet_before.counters.ticks,
            "reachd_overruns": quiet_after.counters.overruns - quiet_before.counters.overruns,
            "reachd_deadline_misses": quiet_after.counters.deadline_misses - quiet_before.counters.deadline_misses,
        },
        "phases": phases.iter().map(|p| serde_json::json!({
            "rate": p.label,
            "zenoh": p.zenoh.json(),
            "bridge_cpu_pct": p.bridge_cpu_pct,
            "reachd_overruns": p.around.1.counters.overruns - p.around.0.counters.overruns,
            "reachd_deadline_misses": p.around.1.counters.deadline_misses - p.around.0.counters.deadline_misses,
            "reachd_ticks": p.around.1.counters.ticks - p.around.0.counters.ticks,
            "reachd_connection_ticks": p.around.1.counters.connection_ticks - p.around.0.counters.connection_ticks,
            "forwarded_per_s": p.forwarded as f64 / p.seconds,
        })).collect::<Vec<_>>(),
        "reachd": {
            "ticks": c.ticks, "overruns": c.overruns, "deadline_misses": c.deadline_misses,
            "max_work_cpu_ns": last.timing.max_work_cpu_ns,
            "loop_heap_allocations": c.loop_heap_allocations,
        },
    });
    std::fs::write(out.join("bridge.md"), &md).map_err(|e| err("bridge.md", e))?;
    std::fs::write(
        out.join("bridge.json"),
        serde_json::to_string_pretty(&json).unwrap_or_default(),
    )
    .map_err(|e| err("bridge.json", e))?;
    print!("{md}");
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
