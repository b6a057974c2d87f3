//! The paths README documents that no other test runs: `reach demo --seed`
//! and `--realtime`, `reach-sim --latency-log`, `reach-bridge
//! --print-config`, and reachd's `[realtime]` settings (each one in force or
//! refused with a warning that names it).

use foxglove::Decode;
use reach_sim::scenario::Scenario;
use reach_tests::{
    Child, binary, next_status, printed_config, start_workcell_sim, status_probe, temp_path,
    unique_namespace,
};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// A workcell scenario file cut to `duration_s` of sim time.
fn short_workcell(duration_s: f64) -> PathBuf {
    let mut s = Scenario::load("workcell", None).unwrap();
    s.duration_s = duration_s;
    let path = temp_path("reach-short-workcell", "toml");
    std::fs::write(&path, toml::to_string(&s).unwrap()).unwrap();
    path
}

/// `reach demo ARGS --out OUT`, which must succeed; its summary.
fn demo(args: &[&str], out: &Path) -> serde_json::Value {
    let _ = std::fs::remove_dir_all(out);
    let run = std::process::Command::new(binary("reach"))
        .arg("demo")
        .args(args)
        .args(["--out", out.to_str().unwrap()])
        .output()
        .expect("run reach demo");
    assert!(
        run.status.success(),
        "reach demo {args:?}: {}",
        String::from_utf8_lossy(&run.stderr)
    );
    serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap()
}

/// Each recorded stripe's points, in order (the bytes of every
/// `/sensor/stripe` point cloud), and each one's (stamp, sim time) in ns:
/// the recorder logs a message at its sim time and publishes it at its
/// CLOCK_MONOTONIC stamp.
fn stripes(mcap_path: &Path) -> (Vec<Vec<u8>>, Vec<(u64, u64)>) {
    let bytes = std::fs::read(mcap_path).unwrap();
    let mut points = Vec::new();
    let mut times = Vec::new();
    for m in mcap::MessageStream::new(&bytes).unwrap().flatten() {
        if m.channel.topic == "/sensor/stripe" {
            let cloud = foxglove::messages::PointCloud::decode(&m.data[..]).unwrap();
            points.push(cloud.data.to_vec());
            times.push((m.publish_time, m.log_time));
        }
    }
    (points, times)
}

#[test]
fn demo_seed_reproduces_its_run_and_another_seed_changes_the_noise() {
    let scenario = short_workcell(2.0);
    let s = scenario.to_str().unwrap();
    let dir = std::env::temp_dir().join(format!("reach-seed-{}", std::process::id()));
    let a = demo(&["--scenario", s, "--seed", "7"], &dir.join("a"));
    let b = demo(&["--scenario", s, "--seed", "7"], &dir.join("b"));
    assert_eq!(a["seed"], b["seed"]);
    let c = demo(&["--scenario", s, "--seed", "8"], &dir.join("c"));
    assert_eq!(a["seed"], 7);
    assert_eq!(c["seed"], 8);
    let (pa, _) = stripes(&dir.join("a/run.mcap"));
    let (pb, _) = stripes(&dir.join("b/run.mcap"));
    let (pc, _) = stripes(&dir.join("c/run.mcap"));
    assert!(pa.len() > 100, "{} stripes recorded", pa.len());
    // The first stripe is rendered at the start pose before reachd is armed
    // (when the demo arms it depends on the machine, and the path after it
    // too): the seed alone makes its noise.
    assert!(
        pa[0] == pb[0],
        "the same seed renders the same stripe, bit for bit"
    );
    assert!(pa[0] != pc[0], "another seed, other noise");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn demo_realtime_runs_the_sim_on_the_wall_clock() {
    let scenario = short_workcell(1.5);
    let dir = std::env::temp_dir().join(format!("reach-realtime-{}", std::process::id()));
    let summary = demo(
        &["--scenario", scenario.to_str().unwrap(), "--realtime"],
        &dir,
    );
    assert_eq!(
        summary["trigger"], "timer",
        "realtime defaults to the timer"
    );
    let (_, times) = stripes(&dir.join("run.mcap"));
    let (first, last) = (times.first().unwrap(), times.last().unwrap());
    let sim_s = (last.1 - first.1) as f64 * 1e-9;
    let wall_s = (last.0 - first.0) as f64 * 1e-9;
    assert!(sim_s > 1.0, "{sim_s} s of sim time recorded");
    // In realtime sim time cannot run ahead of the wall (load only slows
    // it); lockstep would cover it at up to three times the wall's pace.
    assert!(
        wall_s >= 0.98 * sim_s,
        "{sim_s:.3} s of sim time in {wall_s:.3} s of recorded wall time"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn reach_sim_latency_log_has_a_row_per_command_in_order() {
    let ns = unique_namespace("latlog");
    let log = temp_path("reach-latency", "csv");
    let probe = status_probe(&ns);
    let mut daemon = reach_tests::start_workcell_daemon(&ns);
    next_status(&probe, &mut daemon);
    let mut sim = start_workcell_sim(
        &ns,
        "1.0",
        &["--rate", "500", "--latency-log", log.to_str().unwrap()],
    );
    let status = sim
        .wait_timeout(Duration::from_secs(60))
        .expect("reach-sim ends");
    assert!(status.success(), "{}", sim.stderr());
    assert!(daemon.terminate_cleanly());
    let text = std::fs::read_to_string(&log).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some("command_seq,source_seq,source_stamp_ns,command_stamp_ns,received_ns")
    );
    let rows: Vec<[u64; 5]> = lines
        .map(|l| {
            let v: Vec<u64> = l.split(',').map(|x| x.parse().unwrap()).collect();
            [v[0], v[1], v[2], v[3], v[4]]
        })
        .collect();
    // 500 frames in a second of sim time: reachd answers most of them.
    assert!(rows.len() > 250, "{} rows", rows.len());
    for w in rows.windows(2) {
        assert!(w[1][0] > w[0][0], "command seq increases: {w:?}");
    }
    let (mut answers, mut newest) = (0, 0);
    for r in &rows {
        assert!(r[3] <= r[4], "a command arrives after it left: {r:?}");
        if r[1] == 0 {
            // A tick with no sample to answer (before the first, or stale).
            assert_eq!(r[2], 0, "no source, no source stamp: {r:?}");
            continue;
        }
        // A command answers a sample already sent.
        answers += 1;
        // Answers follow the samples: never an older one after a newer.
        assert!(r[1] >= newest, "source seq {} after {newest}", r[1]);
        newest = r[1];
        assert!(r[2] <= r[3], "the answer left after its sample: {r:?}");
    }
    assert!(answers > 250, "{answers} commands answer a sample");
    let _ = std::fs::remove_file(&log);
}

#[test]
fn bridge_print_config_prints_the_effective_config_and_refuses_a_bad_key() {
    let cfg = temp_path("reach-bridge-cfg", "toml");
    std::fs::write(&cfg, "cell = \"cell-7\"\n[telemetry]\nstatus = 20.0\n").unwrap();
    let out = std::process::Command::new(binary("reach-bridge"))
        .args(["--config", cfg.to_str().unwrap(), "--print-config"])
        .output()
        .unwrap();
    let printed = printed_config(&out);
    assert_eq!(printed["cell"].as_str(), Some("cell-7"));
    assert_eq!(printed["telemetry"]["status"].as_float(), Some(20.0));
    // The keys the file left out are there with their defaults.
    assert_eq!(printed["namespace"].as_str(), Some("reach"), "{printed}");
    assert_eq!(printed["zenoh"]["mode"].as_str(), Some("peer"), "{printed}");
    // What it prints is a config the bridge takes as it is.
    let again = temp_path("reach-bridge-cfg", "toml");
    std::fs::write(&again, &out.stdout).unwrap();
    let reread = std::process::Command::new(binary("reach-bridge"))
        .args(["--config", again.to_str().unwrap(), "--print-config"])
        .output()
        .unwrap();
    assert_eq!(reread.stdout, out.stdout);
    std::fs::write(&cfg, "[zenoh]\nmode = \"hub\"\n").unwrap();
    let bad = std::process::Command::new(binary("reach-bridge"))
        .args(["--config", cfg.to_str().unwrap(), "--print-config"])
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("zenoh.mode"));
    let _ = std::fs::remove_file(&cfg);
    let _ = std::fs::remove_file(&again);
}

/// Field `n` (1-based, as proc(5) numbers them) of `/proc/PID/task/TID/stat`.
fn stat_field(pid: u32, n: usize) -> i64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/stat")).unwrap();
    // The command name is in parentheses and may hold spaces: count after it.
    let rest = &stat[stat.rfind(')').unwrap() + 2..];
    rest.split(' ').nth(n - 3).unwrap().parse().unwrap()
}

fn proc_status(pid: u32, key: &str) -> String {
    std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/status"))
        .unwrap()
        .lines()
        .find_map(|l| l.strip_prefix(key).map(|v| v.trim().to_owned()))
        .unwrap()
}

#[test]
fn reachd_realtime_settings_take_effect_or_each_warns_by_name() {
    let ns = unique_namespace("rt");
    let mut cfg = reach_rt::config::DaemonConfig::defaults();
    cfg.servo = reach_tests::servo_config(
        &reach_tests::scenario("workcell"),
        reach_core::control::ControllerKind::Quaternion,
    );
    cfg.realtime.mlockall = true;
    cfg.realtime.fifo_priority = 10;
    cfg.realtime.cpu_affinity = vec![0];
    let path = temp_path("reachd-rt", "toml");
    std::fs::write(&path, reach_rt::config::to_toml(&cfg)).unwrap();
    let probe = status_probe(&ns);
    let mut daemon = Child::start_ready(
        "reachd",
        &["--config", path.to_str().unwrap(), "--namespace", &ns],
        &[],
    );
    // The loop runs (its first status), on the main thread.
    next_status(&probe, &mut daemon);
    let pid = daemon.0.id();
    let stderr = daemon.stderr();
    // SCHED_FIFO is policy 1; fields 40 and 41 are rt_priority and policy.
    let fifo = stat_field(pid, 41) == 1 && stat_field(pid, 40) == 10;
    assert!(
        fifo || stderr.contains("realtime.fifo_priority = 10 refused"),
        "neither SCHED_FIFO 10 nor a warning: {stderr}"
    );
    let locked_kb: u64 = proc_status(pid, "VmLck:")
        .trim_end_matches(" kB")
        .parse()
        .unwrap();
    assert!(
        locked_kb > 0 || stderr.contains("realtime.mlockall refused"),
        "neither locked memory nor a warning: {stderr}"
    );
    assert!(
        proc_status(pid, "Cpus_allowed_list:") == "0"
            || stderr.contains("realtime.cpu_affinity [0] refused"),
        "neither CPU 0 nor a warning: {stderr}"
    );
    assert!(daemon.terminate_cleanly());
    let _ = std::fs::remove_file(&path);
}
