//! `reach-bench latency`: reachd between real processes, in realtime, with
//! the recorder running, against the floors measured in the same run.
//!
//! Per trigger mode: reach-rec, reachd (its loop thread's heap watched from
//! outside by `tools/malloc_count.c` when a C compiler is at hand) and
//! reach-sim `--realtime --latency-log`; this process reads reachd's status
//! stream. Joined by command seq, each sample gives: sample publish →
//! daemon wake, `Servo::step`, command publish → reach-sim receive, and end
//! to end. The timer mode runs next to the sleep floor (same load, same
//! moment). Then the iceoryx2 ping-pong (event and spin), the Unix
//! datagram alternative, cyclictest when installed, and `Servo::step` in
//! this process on the same two-sheet input.

use crate::peers;
use crate::plot;
use crate::stats::{Series, TABLE_HEADER};
use iceoryx2::port::update_connections::UpdateConnections;
use ipc_types::{ServoState, ServoStatus};
use reach_bench::cell::{Launch, err, sibling, signal, status_subscriber, stop};
use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// reachd's config for the workcell (quaternion law, known intrinsics) on
/// `namespace`, written to `dir/reachd.toml`: the cell the soak and the
/// bridge bench run.
pub(crate) fn workcell_config_file(dir: &Path, namespace: &str) -> Result<PathBuf, String> {
    let scenario =
        reach_sim::scenario::Scenario::load("workcell", None).map_err(|e| e.to_string())?;
    let config = reach_launcher::daemon_config::daemon_config(
        &scenario,
        reach_core::control::ControllerKind::Quaternion,
        reach_core::servo::IntrinsicsMode::Known,
        namespace,
    )
    .map_err(|e| e.to_string())?;
    let path = dir.join("reachd.toml");
    std::fs::write(&path, reach_rt::config::to_toml(&config)).map_err(|e| err("config", e))?;
    Ok(path)
}

/// Compiles the outside malloc counter; `None` (with a note) without a C compiler.
fn malloc_counter(dir: &Path) -> Option<PathBuf> {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/malloc_count.c");
    let lib = dir.join("malloc_count.so");
    let ok = Command::new("cc")
        .args(["-O2", "-shared", "-fPIC", "-o"])
        .arg(&lib)
        .arg(&src)
        .status()
        .is_ok_and(|s| s.success());
    if ok {
        Some(lib)
    } else {
        println!("note: no C compiler: reachd's heap is not watched from outside");
        None
    }
}

/// Per-thread heap allocation counts of the snapshots malloc_count wrote.
fn snapshots(path: &Path) -> Vec<HashMap<u64, u64>> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let mut out: Vec<HashMap<u64, u64>> = Vec::new();
    for line in text.lines() {
        if line.starts_with("snapshot") {
            out.push(HashMap::new());
        } else if let (Some(map), Some((tid, n))) = (out.last_mut(), line.split_once(' '))
            && let (Ok(tid), Ok(n)) = (tid.parse(), n.parse())
        {
            map.insert(tid, n);
        }
    }
    out
}

/// What one trigger mode measured.
pub struct Phase {
    pub trigger: String,
    pub wake: Series,
    pub step: Series,
    pub to_robot: Series,
    pub end_to_end: Series,
    pub lateness: Series,
    pub ticks: u64,
    pub deadline_misses: u64,
    pub loop_heap: u64,
    pub loop_pool: u64,
    /// Heap allocations of reachd's main (loop) thread between the first
    /// servoing status and the end, counted by malloc_count.
    pub outside_heap: Option<(u64, u64)>,
    pub recorder_gaps_note: String,
}

fn servo_phase(
    trigger: &str,
    seconds: f64,
    rate: f64,
    dir: &Path,
    counter: Option<&Path>,
    floor_out: Option<&Path>,
) -> Result<(Phase, Option<Series>), String> {
    let dir = dir.join(trigger);
    std::fs::create_dir_all(&dir).map_err(|e| err("run dir", e))?;
    let ns = format!("bench{}{trigger}", std::process::id());
    let mut config = reach_rt::config::DaemonConfig::defaults();
    config.servo.start_armed = true;
    config.rate_hz = rate;
    config.trigger = match trigger {
        "sample" => reach_rt::control_loop::Trigger::Sample,
        "spin" => reach_rt::control_loop::Trigger::Spin,
        _ => reach_rt::control_loop::Trigger::Timer,
    };
    let config_path = dir.join("reachd.toml");
    std::fs::write(&config_path, reach_rt::config::to_toml(&config))
        .map_err(|e| err("config", e))?;

    let node = reach_rt::ipc::node("bench-probe").map_err(|e| e.to_string())?;
    let status = status_subscriber(&node, &ns)?;
    let launch = Launch { dir: &dir };
    let mut recorder = Command::new(sibling("reach-rec")?);
    recorder
        .args(["--namespace", &ns, "--out"])
        .arg(dir.join("run.mcap"));
    let mut recorder = launch.start_command(recorder, "reach-rec", "reach-rec")?;

    let counts = dir.join("malloc_count.txt");
    let mut daemon = Command::new(sibling("reachd")?);
    daemon
        .arg("--config")
        .arg(&config_path)
        .args(["--namespace", &ns]);
    if let Some(lib) = counter {
        daemon
            .env("LD_PRELOAD", lib)
            .env("MALLOC_COUNT_OUT", &counts);
    }
    let mut daemon = launch.start_command(daemon, "reachd", "reachd")?;

    let latency_log = dir.join("latency.csv");
    let mut floor = match floor_out {
        Some(out) => Some(peers::spawn_self(&[
            "sleep-floor",
            "--rate",
            &rate.to_string(),
            "--seconds",
            &seconds.to_string(),
            "--out",
            out.to_str().unwrap_or_default(),
        ])?),
        None => None,
    };
    let mut sim = Command::new(sibling("reach-sim")?)
        .args(["--scenario", "workcell", "--namespace", &ns, "--realtime"])
        .args([
            "--rate",
            &rate.to_string(),
            "--duration",
            &seconds.to_string(),
        ])
        .arg("--latency-log")
        .arg(&latency_log)
        .stderr(launch.log("reach-sim"))
        .spawn()
        .map_err(|e| err("reach-sim", e))?;

    // (seq → stamp, step, lateness) of every status; snapshot the outside
    // counter at the first servoing status and at the end.
    let mut statuses: HashMap<u64, (u64, u64, i64)> = HashMap::new();
    let mut last = ServoStatus::default();
    let mut first_servo_ticks = None;
    let watchdog = Instant::now();
    loop {
        let _ = status.update_connections();
        while let Ok(Some(s)) = status.receive() {
            let s = *s.payload();
            statuses.insert(
                s.header.seq,
                (s.header.stamp_ns, s.timing.step_ns, s.timing.late_ns),
            );
            if first_servo_ticks.is_none() && ServoState::from_u32(s.state) == ServoState::Servoing
            {
                first_servo_ticks = Some(s.counters.ticks);
                signal(&daemon, rustix::process::Signal::USR2);
            }
            last = s;
        }
        if let Ok(Some(_)) = sim.try_wait() {
            break;
        }
        if watchdog.elapsed().as_secs_f64() > seconds * 3.0 + 60.0 {
            let _ = sim.kill();
            return Err("reach-sim did not finish".into());
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    signal(&daemon, rustix::process::Signal::USR2);
    let end_ticks = last.counters.ticks;
    // Let the snapshot be written before the daemon stops.
    std::thread::sleep(Duration::from_millis(50));
    stop(&mut daemon);
    stop(&mut recorder);
    let floor_series = if let Some(mut f) = floor.take() {
        let _ = f.wait();
        floor_out.map(|out| {
            let mut s = Series::new("sleep floor: wake-up lateness");
            for l in std::fs::read_to_string(out).unwrap_or_default().lines() {
                if let Ok(v) = l.parse::<i64>() {
                    s.push(v);
                }
            }
            s
        })
    } else {
        None
    };

    let mut phase = Phase {
        trigger: trigger.to_string(),
        wake: Series::new(&format!("{trigger}: sample publish → daemon wake")),
        step: Series::new(&format!("{trigger}: Servo::step in reachd")),
        to_robot: Series::new(&format!("{trigger}: command publish → reach-sim receive")),
        end_to_end: Series::new(&format!(
            "{trigger}: end to end (sample publish → command at reach-sim)"
        )),
        lateness: Series::new(&format!("{trigger}: wake-up lateness (deadline ticks)")),
        ticks: last.counters.ticks,
        deadline_misses: last.counters.deadline_misses,
        loop_heap: last.counters.loop_heap_allocations,
        loop_pool: last.counters.loop_pool_allocations,
        outside_heap: None,
        recorder_gaps_note: String::new(),
    };
    if trigger == "timer" {
        for (_, _, late) in statuses.values() {
            phase.lateness.push(*late);
        }
    }
    let csv = std::fs::read_to_string(&latency_log).map_err(|e| err("latency log", e))?;
    let mut answered = std::collections::HashSet::new();
    for line in csv.lines().skip(1) {
        let f: Vec<u64> = line.split(',').filter_map(|x| x.parse().ok()).collect();
        let [
            command_seq,
            source_seq,
            source_stamp,
            command_stamp,
            received,
        ] = f[..]
        else {
            continue;
        };
        // The first command carrying a sample's seq is the one that answers it.
        if source_seq == 0 || !answered.insert(source_seq) {
            continue;
        }
        let Some((wake, step, _)) = statuses.get(&command_seq) else {
            continue;
        };
        phase.wake.push(*wake as i64 - source_stamp as i64);
        phase.step.push(*step as i64);
        phase.to_robot.push(received as i64 - command_stamp as i64);
        phase.end_to_end.push(received as i64 - source_stamp as i64);
    }
    if counter.is_some() {
        let snaps = snapshots(&counts);
        let main_tid = u64::from(daemon.id());
        if let [first, .., end] = &snaps[..] {
            let n = end.get(&main_tid).copied().unwrap_or(0)
                - first.get(&main_tid).copied().unwrap_or(0);
            phase.outside_heap = Some((n, end_ticks - first_servo_ticks.unwrap_or(end_ticks)));
        }
    }
    phase.recorder_gaps_note = format!("recording: {}", dir.join("run.mcap").display());
    Ok((phase, floor_series))
}

fn cyclictest(seconds: f64, rate: f64) -> Option<String> {
    let period_us = (1e6 / rate).round() as u64;
    let out = Command::new("cyclictest")
        .args(["-q", "-m", "-t1", "-i", &period_us.to_string()])
        .args(["-D", &format!("{}", seconds.ceil() as u64)])
        .output()
        .ok()?;
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    text.lines()
        .find(|l| l.contains("Max:"))
        .map(|l| l.trim().to_string())
}

/// How the in-process `Servo::step` series is driven: back to back (the
/// step's own cost, caches and predictors warm), paced at the loop's period
/// (the core idles between steps as reachd's does when it waits for a
/// sample), or paced with the caches evicted between steps (as the other
/// processes of the cell do on two cores while reachd waits).
#[derive(Clone, Copy, PartialEq, Eq)]
enum Pace {
    BackToBack,
    Paced { period_ns: u64 },
    PacedEvicted { period_ns: u64 },
}

/// Bytes written between steps to push the servo's working set out of the
/// caches: twice a large last-level cache of a small machine.
const EVICT_BYTES: usize = 16 << 20;

fn in_process_step(n: usize, pace: Pace) -> Series {
    let (mut servo, _, mut inputs) = reach_bench::workcell_inputs(2, 256);
    let mut s = Series::new(match pace {
        Pace::BackToBack => "Servo::step in this process (2 sheets)",
        Pace::Paced { .. } => "Servo::step in this process, one per loop period",
        Pace::PacedEvicted { .. } => "Servo::step in this process, one per period, caches evicted",
    });
    let mut scratch = if matches!(pace, Pace::PacedEvicted { .. }) {
        vec![0u8; EVICT_BYTES]
    } else {
        Vec::new()
    };
    let mut deadline = reach_rt::ipc::monotonic_ns();
    for k in 0..n {
        match pace {
            Pace::BackToBack => {}
            Pace::Paced { period_ns } | Pace::PacedEvicted { period_ns } => {
                // One cache line in 64 is enough to evict the line.
                for b in scratch.iter_mut().step_by(64) {
                    *b = b.wrapping_add(1);
                }
                std::hint::black_box(&scratch);
                deadline += period_ns;
                reach_rt::control_loop::sleep_until(deadline);
            }
        }
        let i = k % inputs.len();
        // Time must advance, or the servo would reject the sample.
        inputs[i].0.header.sim_time_ns = (k as u64 + 1) * 1_000_000;
        let (sample, robot) = &inputs[i];
        let t = reach_rt::ipc::monotonic_ns();
        std::hint::black_box(servo.step(&reach_core::servo::Inputs { sample, robot }));
        s.push((reach_rt::ipc::monotonic_ns() - t) as i64);
    }
    s
}

/// Runs everything and writes `latency.json`, `latency.md`, `latency.png` into `out`.
pub fn run(seconds: f64, rate: f64, only: Option<&str>, out: &Path) -> Result<(), String> {
    let work = std::env::temp_dir().join(format!("reach-bench-{}", std::process::id()));
    std::fs::create_dir_all(&work).map_err(|e| err("work dir", e))?;
    std::fs::create_dir_all(out).map_err(|e| err("out dir", e))?;
    let counter = malloc_counter(&work);
    let triggers: Vec<&str> = only.map_or_else(|| vec!["timer", "sample"], |t| vec![t]);
    let mut phases = Vec::new();
    let mut floor = None;
    for t in &triggers {
        println!("servo phase: trigger {t}, {seconds} s at {rate} Hz, recorder running");
        let floor_out = work.join("sleep_floor.txt");
        let (phase, f) = servo_phase(
            t,
            seconds,
            rate,
            &work,
            counter.as_deref(),
            (*t == "timer" || (only.is_some() && floor.is_none())).then_some(floor_out.as_path()),
        )?;
        floor = floor.or(f);
        phases.push(phase);
    }
    let n = ((seconds / 2.0) * rate) as usize;
    let (_, _, inputs) = reach_bench::workcell_inputs(2, 1);
    let sample = &inputs[0].0;
    println!("floors: iceoryx2 ping-pong (event, spin), unix datagram, {n} each");
    let ipc_event = peers::ipc_ping(n, rate, false, sample)?;
    let ipc_spin = peers::ipc_ping(n, rate, true, sample)?;
    let uds = peers::uds_ping(n, rate, sample)?;
    let cyclic = cyclictest(seconds / 2.0, rate);
    let step_here = in_process_step(20_000, Pace::BackToBack);
    let period_ns = (1e9 / rate) as u64;
    let paced_n = ((seconds / 2.0) * rate) as usize;
    let step_paced = in_process_step(paced_n, Pace::Paced { period_ns });
    let step_evicted = in_process_step(paced_n, Pace::PacedEvicted { period_ns });

    let mut all: Vec<&Series> = Vec::new();
    for p in &phases {
        all.extend([&p.wake, &p.step, &p.to_robot, &p.end_to_end]);
        if !p.lateness.values_ns.is_empty() {
            all.push(&p.lateness);
        }
    }
    if let Some(f) = &floor {
        all.push(f);
    }
    for (a, b, c) in [&ipc_event, &ipc_spin, &uds] {
        all.extend([a, b, c]);
    }
    all.extend([&step_here, &step_paced, &step_evicted]);

    let phase = |t: &str| phases.iter().find(|p| p.trigger == t);
    let mut targets = Vec::new();
    let mut target = |name: &str, value: String, goal: &str, met: bool| {
        targets.push((name.to_string(), value, goal.to_string(), met));
    };
    for p in &phases {
        let outside = p
            .outside_heap
            .map_or("not measured (no C compiler)".to_string(), |(n, t)| {
                format!("{n} in {t} ticks (malloc_count)")
            });
        target(
            &format!("{}: loop-thread heap allocations", p.trigger),
            format!(
                "status {} (pool {} in {} ticks); outside {outside}",
                p.loop_heap, p.loop_pool, p.ticks
            ),
            "0",
            p.loop_heap == 0 && p.outside_heap.is_none_or(|(n, _)| n == 0),
        );
    }
    if let Some(s) = phase("sample") {
        let (e, st) = (s.end_to_end.summary(), s.step.summary());
        target(
            "sample: end-to-end p50 − step p50",
            format!("{:.1} µs", e.p50 - st.p50),
            "≤ 40 µs",
            e.p50 - st.p50 <= 40.0,
        );
        target(
            "sample: end-to-end p99",
            format!("{:.1} µs", e.p99),
            "≤ 300 µs",
            e.p99 <= 300.0,
        );
        if let Some(t) = phase("timer") {
            let ratio = t.end_to_end.summary().p99 / e.p99;
            target(
                "timer p99 / sample p99 (end to end)",
                format!("{ratio:.2}×"),
                "≥ 3×",
                ratio >= 3.0,
            );
        }
    }
    let ratio = uds.2.summary().p99 / ipc_event.2.summary().p99;
    target(
        "unix datagram / iceoryx2 (event) round trip p99",
        format!("{ratio:.2}×"),
        "≥ 5×",
        ratio >= 5.0,
    );
    let ratio_spin = uds.2.summary().p99 / ipc_spin.2.summary().p99;
    target(
        "unix datagram / iceoryx2 (spin) round trip p99",
        format!("{ratio_spin:.2}×"),
        "≥ 5×",
        ratio_spin >= 5.0,
    );
    if let (Some(t), Some(f)) = (phase("timer"), &floor) {
        let ratio = t.lateness.summary().p99 / f.summary().p99;
        target(
            "timer wake-up lateness p99 / sleep floor p99",
            format!(
                "{ratio:.2}× ({:.1} vs {:.1} µs)",
                t.lateness.summary().p99,
                f.summary().p99
            ),
            "≤ 1.2×",
            ratio <= 1.2,
        );
    }
    let here = step_here.summary();
    target(
        "Servo::step (2 sheets) median, this process",
        format!("{:.1} µs (p99 {:.1})", here.p50, here.p99),
        "≤ 10 µs (p99 ≤ 30)",
        here.p50 <= 10.0 && here.p99 <= 30.0,
    );
    for p in &phases {
        let d = p.step.summary();
        target(
            &format!(
                "{}: Servo::step median in reachd / in this process",
                p.trigger
            ),
            format!(
                "{:.2}× ({:.1} vs {:.1} µs)",
                d.p50 / here.p50,
                d.p50,
                here.p50
            ),
            "≤ 2×",
            d.p50 <= 2.0 * here.p50,
        );
        // The same step in this process when it, too, waits a period
        // between steps with the caches evicted: what the machine makes of
        // a step that starts cold, without any of reachd's own work.
        let cold = step_evicted.summary();
        target(
            &format!(
                "{}: Servo::step median in reachd / in this process started cold",
                p.trigger
            ),
            format!(
                "{:.2}× ({:.1} vs {:.1} µs)",
                d.p50 / cold.p50,
                d.p50,
                cold.p50
            ),
            "≤ 1.2×",
            d.p50 <= 1.2 * cold.p50,
        );
    }

    // Reports.
    let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap_or_default();
    let cores = std::thread::available_parallelism().map_or(0, std::num::NonZero::get);
    let json = serde_json::json!({
        "rate_hz": rate, "seconds": seconds, "cores": cores, "kernel": kernel.trim(),
        "series": all.iter().map(|s| (s.name.clone(), s.json())).collect::<serde_json::Map<_, _>>(),
        "phases": phases.iter().map(|p| serde_json::json!({
            "trigger": p.trigger, "ticks": p.ticks, "deadline_misses": p.deadline_misses,
            "loop_heap_allocations": p.loop_heap, "loop_pool_allocations": p.loop_pool,
            "outside_loop_thread_heap_allocations": p.outside_heap.map(|(n, _)| n),
            "outside_window_ticks": p.outside_heap.map(|(_, t)| t),
        })).collect::<Vec<_>>(),
        "cyclictest": cyclic,
        "targets": targets.iter().map(|(n, v, g, m)| serde_json::json!({
            "name": n, "value": v, "target": g, "met": m
        })).collect::<Vec<_>>(),
    });
    std::fs::write(
        out.join("latency.json"),
        serde_json::to_string_pretty(&json).unwrap_or_default(),
    )
    .map_err(|e| err("latency.json", e))?;

    let mut md = String::new();
    let _ = writeln!(
        md,
        "# reachd latency\n\n`reach-bench latency --seconds {seconds} --rate {rate}`: {cores} cores, Linux {}, \
         no real-time priority. Every figure is from this one run.\n",
        kernel.trim()
    );
    let _ = writeln!(
        md,
        "## Targets\n\n| target | measured | goal | met |\n|---|---|---|---|"
    );
    for (n, v, g, m) in &targets {
        let _ = writeln!(
            md,
            "| {n} | {v} | {g} | {} |",
            if *m { "yes" } else { "**no**" }
        );
    }
    let _ = writeln!(md, "\n## Distributions\n\n{TABLE_HEADER}");
    for s in &all {
        let _ = writeln!(md, "{}", s.row());
    }
    let _ = writeln!(md, "\n## Phases\n");
    for p in &phases {
        let _ = writeln!(
            md,
            "- `{}`: {} ticks, {} deadline misses, loop heap {}, pool {}; {}",
            p.trigger, p.ticks, p.deadline_misses, p.loop_heap, p.loop_pool, p.recorder_gaps_note
        );
    }
    let _ = writeln!(
        md,
        "- cyclictest: {}",
        cyclic
            .as_deref()
            .unwrap_or("not installed (apt-get install rt-tests)")
    );
    let _ = writeln!(
        md,
        "\nHow to read: *sample publish* is reach-sim's stamp taken just before `send()`; *daemon wake* \
         is the tick's wake time; *command publish* the stamp taken just before the command's `send()`; \
         *reach-sim receive* when reach-sim took it (woken by `{{ns}}/command_ready`). The floors carry \
         the same `StripeSample` and `TwistCommand` with no work in between. Plot: `latency.png`."
    );
    std::fs::write(out.join("latency.md"), &md).map_err(|e| err("latency.md", e))?;
    let shown: Vec<&Series> = all
        .iter()
        .copied()
        .filter(|s| {
            ["end to end", "round trip", "lateness", "step in reachd"]
                .iter()
                .any(|k| s.name.contains(k))
        })
        .collect();
    plot::cdf(&out.join("latency.png"), &shown)?;
    print!("{md}");
    let _ = std::fs::remove_dir_all(&work);
    Ok(())
}
