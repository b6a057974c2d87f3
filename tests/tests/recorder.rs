//! reach-rec against real processes, read back with the mcap crate's
//! readers (issue 5): schemas, complete seq ranges, `/tf` as protobuf
//! FrameTransform, crash safety under SIGKILL, the indexed summary after
//! SIGTERM, bit-for-bit replay and its detection of an altered sample, and a
//! throttled recorder that shows gaps while reachd keeps its rate.

use foxglove::Decode;
use ipc_types::{ServoStatus, SimTruth, service as leaf};
use reach_core::control::ControllerKind;
use reach_rt::ipc::service;
use reach_tests::{Child, binary, daemon_config_file, rewrite_mcap, scenario, unique_namespace};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

struct Run {
    dir: PathBuf,
    mcap: PathBuf,
    recorder: Child,
    daemon: Child,
}

fn start(tag: &str, extra_rec: &[&str], rate_hz: f64) -> (Run, String) {
    let ns = unique_namespace(tag);
    let dir = std::env::temp_dir().join(format!("reach-rec-{ns}"));
    std::fs::create_dir_all(&dir).unwrap();
    let s = scenario("workcell");
    let cfg = daemon_config_file(&s, ControllerKind::Quaternion, rate_hz, &ns);
    let scenario_path = dir.join("scenario.toml");
    std::fs::write(
        &scenario_path,
        reach_sim::scenario::Scenario::bundled("workcell").unwrap(),
    )
    .unwrap();
    let mcap = dir.join("run.mcap");
    let mut args = vec![
        "--out",
        mcap.to_str().unwrap(),
        "--namespace",
        &ns,
        "--scenario",
        scenario_path.to_str().unwrap(),
        "--daemon-config",
        cfg.to_str().unwrap(),
    ];
    args.extend_from_slice(extra_rec);
    // Each on its readiness: the recorder's subscribers exist before the
    // daemon publishes, the daemon's before the sensor starts.
    let recorder = Child::start_ready("reach-rec", &args, &[]);
    let daemon = Child::start_ready(
        "reachd",
        &["--config", cfg.to_str().unwrap(), "--namespace", &ns],
        &[],
    );
    (
        Run {
            dir,
            mcap,
            recorder,
            daemon,
        },
        ns,
    )
}

fn sim(ns: &str, args: &[&str]) -> Child {
    let mut all = vec!["--scenario", "workcell", "--namespace", ns];
    all.extend_from_slice(args);
    Child::start("reach-sim", &all, &[])
}

fn stop(run: &mut Run) {
    run.daemon.signal(libc::SIGTERM);
    assert!(
        run.daemon
            .wait_timeout(Duration::from_secs(10))
            .is_some_and(|s| s.success())
    );
    // No wait for the recorder to catch up: the daemon's last messages are
    // in the recorder's subscriber queues once it has exited, and reach-rec
    // drains what is left on SIGTERM before it writes the summary (the
    // completeness checks of the callers test exactly that).
    run.recorder.signal(libc::SIGTERM);
    let status = run
        .recorder
        .wait_timeout(Duration::from_secs(20))
        .expect("recorder exits on SIGTERM");
    assert!(status.success(), "reach-rec: {}", run.recorder.stderr());
}

/// Messages per topic with the streaming reader; also returns the max log time.
fn stream(bytes: &[u8]) -> (HashMap<String, Vec<(u32, u64)>>, u64) {
    let options = enumset::enum_set!(mcap::read::Options::IgnoreEndMagic);
    let mut out: HashMap<String, Vec<(u32, u64)>> = HashMap::new();
    let mut max_log = 0;
    for m in mcap::read::MessageStream::new_with_options(bytes, options).unwrap() {
        let Ok(m) = m else { break };
        max_log = max_log.max(m.log_time);
        out.entry(m.channel.topic.clone())
            .or_default()
            .push((m.sequence, m.log_time));
    }
    (out, max_log)
}

fn totals(bytes: &[u8]) -> BTreeMap<String, String> {
    let summary = mcap::Summary::read(bytes).unwrap().expect("summary");
    let index = summary
        .metadata_indexes
        .iter()
        .find(|i| i.name == "reach.totals")
        .expect("totals metadata");
    mcap::read::metadata(bytes, index).unwrap().metadata
}

#[test]
fn a_lockstep_recording_is_complete_indexed_and_replays_bit_for_bit() {
    let (mut run, ns) = start("rec", &[], 4000.0);
    let mut s = sim(&ns, &["--duration", "2"]);
    assert!(
        s.wait_timeout(Duration::from_secs(120))
            .is_some_and(|e| e.success())
    );
    stop(&mut run);
    let bytes = std::fs::read(&run.mcap).unwrap();

    // Indexed reader: summary, schemas, statistics.
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("a finished file has a summary");
    assert!(!summary.chunk_indexes.is_empty(), "chunk indexes");
    let topics: BTreeMap<String, (String, String, usize)> = summary
        .channels
        .values()
        .map(|c| {
            let s = c.schema.as_ref().expect("every channel has a schema");
            (
                c.topic.clone(),
                (s.name.clone(), s.encoding.clone(), s.data.len()),
            )
        })
        .collect();
    for topic in [
        "/tf",
        "/scene",
        "/sim/truth",
        "/servo/status",
        "/servo/command",
        "/sensor/stripe",
        "/robot/state",
    ] {
        let (_, _, len) = topics
            .get(topic)
            .unwrap_or_else(|| panic!("{topic} missing: {topics:?}"));
        assert!(*len > 0, "{topic} has an empty schema");
    }
    assert_eq!(topics["/tf"].0, "foxglove.FrameTransform");
    assert_eq!(topics["/tf"].1, "protobuf");
    assert_eq!(topics["/scene"].0, "foxglove.SceneUpdate");

    // Every stream: count == its published seq range, starting at 1 (nothing lost).
    let (messages, _) = stream(&bytes);
    for topic in [
        "/sim/truth",
        "/servo/status",
        "/servo/command",
        "/sensor/stripe",
        "/robot/state",
    ] {
        let seqs: Vec<u32> = messages[topic].iter().map(|(s, _)| *s).collect();
        let (first, last) = (seqs[0], *seqs.last().unwrap());
        assert_eq!(first, 1, "{topic} starts at seq 1");
        assert_eq!(
            seqs.len() as u32,
            last - first + 1,
            "{topic}: {} messages for seq {first}..={last}",
            seqs.len()
        );
    }
    assert_eq!(messages["/sim/truth"].len(), 2000);
    let t = totals(&bytes);
    for stream in ["stripe", "robot_state", "command", "status", "truth"] {
        assert_eq!(t[&format!("{stream}.gaps")], "0", "{stream}: {t:?}");
    }

    // /tf decodes as foxglove.FrameTransform.
    let options = enumset::enum_set!(mcap::read::Options::IgnoreEndMagic);
    let tf = mcap::read::MessageStream::new_with_options(&bytes, options)
        .unwrap()
        .filter_map(Result::ok)
        .find(|m| m.channel.topic == "/tf")
        .unwrap();
    let frame = foxglove::messages::FrameTransform::decode(&tf.data[..]).unwrap();
    assert_eq!(frame.parent_frame_id, "world");
    assert!(["camera", "camera_goal", "object"].contains(&frame.child_frame_id.as_str()));

    // Replay: zero differing commands.
    let out = std::process::Command::new(binary("reach"))
        .args(["replay", run.mcap.to_str().unwrap()])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    println!("{text}");
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains("replayed 2000 ticks: 0 commands differ"),
        "{text}"
    );

    // An altered recording (one sample point moved) is detected.
    let altered = run.dir.join("altered.mcap");
    alter_one_stripe(&bytes, &altered, 900);
    let out = std::process::Command::new(binary("reach"))
        .args(["replay", altered.to_str().unwrap()])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    println!("altered: {text}");
    assert_eq!(out.status.code(), Some(1), "{text}");
    assert!(!text.contains(": 0 commands differ"), "{text}");

    // An unreadable file exits 2.
    let junk = run.dir.join("junk.mcap");
    std::fs::write(&junk, b"not an mcap file").unwrap();
    let out = std::process::Command::new(binary("reach"))
        .args(["replay", junk.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let _ = std::fs::remove_dir_all(&run.dir);
}

/// Copies `src` to `dst`, moving one stripe point of sample `seq` by 0.5 px.
fn alter_one_stripe(src: &[u8], dst: &Path, seq: u32) {
    rewrite_mcap(src, dst, |m| {
        if m.channel.topic == "/sensor/stripe" && m.sequence == seq {
            let mut cloud = foxglove::messages::PointCloud::decode(&m.data[..]).unwrap();
            let mut data = cloud.data.to_vec();
            let u = f32::from_le_bytes(data[0..4].try_into().unwrap()) + 0.5;
            data[0..4].copy_from_slice(&u.to_le_bytes());
            cloud.data = data.into();
            let mut buf = Vec::new();
            foxglove::Encode::encode(&cloud, &mut buf).unwrap();
            m.data = buf.into();
        }
        true
    });
}

#[test]
fn sigkill_loses_at_most_the_last_second() {
    let (mut run, ns) = start("kill", &[], 1000.0);
    let node = reach_rt::ipc::node("kill-probe").unwrap();
    let truth_probe = service::<SimTruth>(&node, &ns, leaf::TRUTH)
        .unwrap()
        .subscriber_builder()
        .buffer_size(128)
        .create()
        .unwrap();
    let mut s = sim(&ns, &["--realtime", "--duration", "30"]);
    // Kill once 3.5 s of sim time has been published (60 s is a watchdog).
    let watchdog = Instant::now();
    let mut seen_ns = 0;
    while seen_ns < 3_500_000_000 {
        while let Ok(Some(t)) = truth_probe.receive() {
            seen_ns = seen_ns.max(t.header.sim_time_ns);
        }
        assert!(
            watchdog.elapsed() < Duration::from_secs(60),
            "hang guard: no truth up to 3.5 s of sim time"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    run.recorder.0.kill().unwrap();
    let _ = run.recorder.0.wait();
    let _ = s.0.kill();
    let bytes = std::fs::read(&run.mcap).unwrap();
    assert!(
        mcap::Summary::read(&bytes).map_or(true, |s| s.is_none()),
        "a killed recorder wrote no summary"
    );
    let (messages, max_log) = stream(&bytes);
    let truth = &messages["/sim/truth"];
    let (recorded_s, seen_s) = (max_log as f64 * 1e-9, seen_ns as f64 * 1e-9);
    println!(
        "SIGKILL at {seen_s:.2} s of sim time: {} truth messages readable, last at {recorded_s:.2} s",
        truth.len()
    );
    assert!(
        recorded_s >= seen_s - 1.0,
        "lost more than the last second: last readable message at {recorded_s} s, killed at {seen_s} s"
    );
    // What is readable has no holes.
    let seqs: Vec<u32> = truth.iter().map(|(s, _)| *s).collect();
    assert_eq!(seqs.len() as u32, seqs.last().unwrap() - seqs[0] + 1);
    run.daemon.signal(libc::SIGTERM);
    let _ = run.daemon.wait_timeout(Duration::from_secs(10));
    let _ = std::fs::remove_dir_all(&run.dir);
}

#[test]
fn a_slow_recorder_counts_gaps_while_reachd_keeps_its_rate() {
    let (mut run, ns) = start("slow", &["--throttle-us", "800"], 1000.0);
    let node = reach_rt::ipc::node("slow-probe").unwrap();
    let status = service::<ServoStatus>(&node, &ns, leaf::STATUS)
        .unwrap()
        .subscriber_builder()
        .buffer_size(128)
        .create()
        .unwrap();
    let mut s = sim(&ns, &["--realtime", "--duration", "4"]);
    let mut last = None;
    let mut first: Option<(Instant, u64)> = None;
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(20) && s.0.try_wait().unwrap().is_none() {
        while let Ok(Some(x)) = status.receive() {
            first.get_or_insert((Instant::now(), x.counters.ticks));
            last = Some((Instant::now(), *x.payload()));
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let (t0, ticks0) = first.unwrap();
    let (t1, last) = last.unwrap();
    let rate = (last.counters.ticks - ticks0) as f64 / (t1 - t0).as_secs_f64();
    stop(&mut run);
    let bytes = std::fs::read(&run.mcap).unwrap();
    let t = totals(&bytes);
    let gaps: u64 = ["stripe", "robot_state", "command", "status", "truth"]
        .iter()
        .map(|s| t[&format!("{s}.gaps")].parse::<u64>().unwrap())
        .sum();
    println!(
        "throttled recorder: {gaps} messages missed in total; reachd ran at {rate:.0} Hz, {} deadline misses, {} loop heap allocations",
        last.counters.deadline_misses, last.counters.loop_heap_allocations
    );
    assert!(
        gaps > 0,
        "the throttle must make the recorder miss messages: {t:?}"
    );
    // The rate is printed, not asserted (no wall-clock rate in tests): what
    // must hold is that reachd kept ticking and never waited on the recorder.
    assert!(
        last.counters.ticks > ticks0,
        "reachd stopped ticking while the recorder was throttled"
    );
    assert_eq!(
        last.counters.loop_heap_allocations, 0,
        "the loop touched the heap"
    );
    let _ = std::fs::remove_dir_all(&run.dir);
}

#[test]
fn the_foxglove_layout_plots_only_what_the_recorder_writes() {
    let layout: serde_json::Value =
        serde_json::from_str(include_str!("../../deploy/foxglove/layout.json")).unwrap();
    let configs = layout["configById"].as_object().unwrap();
    let channels = reach_rec::encode::JSON_CHANNELS;
    let mut plotted = 0;
    for (id, cfg) in configs {
        for path in cfg["paths"].as_array().into_iter().flatten() {
            let value = path["value"].as_str().unwrap();
            let (topic, field) = value.split_once('.').unwrap();
            let field = field.split('[').next().unwrap();
            let channel = channels
                .iter()
                .find(|c| c.topic == topic)
                .unwrap_or_else(|| panic!("{id}: {topic} is not recorded"));
            assert!(
                channel.json_schema()["properties"].get(field).is_some(),
                "{id}: {topic} has no field {field}"
            );
            plotted += 1;
        }
    }
    assert!(plotted >= 12);
    for topic in configs["3D!reach"]["topics"].as_object().unwrap().keys() {
        assert!(
            ["/scene", "/tf"].contains(&topic.as_str()),
            "3D panel topic {topic}"
        );
    }
    // Every panel the layout tree names is configured.
    let mut names = Vec::new();
    leaves(&layout["layout"], &mut names);
    for n in &names {
        assert!(configs.contains_key(n), "layout names {n} without a config");
    }
    assert_eq!(names.len(), configs.len());
}

/// Panel ids at the leaves of a layout tree.
fn leaves(v: &serde_json::Value, out: &mut Vec<String>) {
    match v {
        serde_json::Value::String(s) => out.push(s.clone()),
        serde_json::Value::Object(o) => {
            for k in ["first", "second"] {
                if let Some(x) = o.get(k) {
                    leaves(x, out);
                }
            }
        }
        _ => {}
    }
}
