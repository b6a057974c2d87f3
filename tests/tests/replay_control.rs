//! Every input recorded, every run replayable (issue 23): a cell of real
//! processes (reach-rec, a disarmed reachd, reach-sim in lockstep) operated
//! with the `reach ctl` binary — a request refused for want of a sensor,
//! one refused for a goal out of range, `teach`, `arm --features … --tau …`,
//! `disarm`, `arm` again — records every request with its answer and tick on
//! `/servo/control`; `reach replay` applies them at their tick and finds 0
//! differing commands and answers. The same recording without its
//! `/servo/control` messages replays with differences: the requests are
//! what makes it replay.

use ipc_types::{ServoState, ServoStatus, refusal};
use reach_core::control::ControllerKind;
use reach_tests::{
    Child, StatusProbe, binary, next_status, rewrite_mcap, scenario, servo_config, status_probe,
    unique_namespace,
};
use std::path::Path;

/// `reach ctl --namespace NS --json ARGS`: exit code and the answer.
fn ctl(ns: &str, args: &[&str]) -> (Option<i32>, serde_json::Value) {
    let out = std::process::Command::new(binary("reach"))
        .args(["ctl", "--namespace", ns, "--json"])
        .args(args)
        .output()
        .expect("run reach ctl");
    let text = String::from_utf8_lossy(&out.stdout);
    let answer = serde_json::from_str(text.trim()).unwrap_or_else(|e| {
        panic!(
            "reach ctl {args:?}: {e}: {text}{}",
            String::from_utf8_lossy(&out.stderr)
        )
    });
    (out.status.code(), answer)
}

/// Reads statuses until one satisfies `what`, then `more` statuses after it
/// (each status is one loop tick: a count of ticks, not a time).
fn wait_for(
    probe: &StatusProbe,
    daemon: &mut Child,
    more: usize,
    what: impl Fn(&ServoStatus) -> bool,
) -> ServoStatus {
    let mut seen = 0usize;
    let mut ticks = 0usize;
    loop {
        let s = next_status(probe, daemon);
        seen += 1;
        assert!(seen < 1_000_000, "the awaited status never came");
        if ticks > 0 || what(&s) {
            ticks += 1;
            if ticks > more {
                return s;
            }
        }
    }
}

fn armed(s: &ServoStatus) -> bool {
    matches!(
        ServoState::from_u32(s.state),
        ServoState::Acquiring | ServoState::Servoing | ServoState::Converged
    )
}

/// The `/servo/control` messages of a recording, as JSON, in file order.
fn control_messages(bytes: &[u8]) -> Vec<serde_json::Value> {
    let options = enumset::enum_set!(mcap::read::Options::IgnoreEndMagic);
    mcap::read::MessageStream::new_with_options(bytes, options)
        .unwrap()
        .filter_map(Result::ok)
        .filter(|m| m.channel.topic == "/servo/control")
        .map(|m| serde_json::from_slice(&m.data).unwrap())
        .collect()
}

/// Copies `src` to `dst` without its `/servo/control` messages.
fn drop_control(src: &[u8], dst: &Path) -> usize {
    rewrite_mcap(src, dst, |m| m.channel.topic != "/servo/control")
}

fn replay(file: &Path) -> (Option<i32>, String) {
    let out = std::process::Command::new(binary("reach"))
        .args(["replay", file.to_str().unwrap()])
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.code(), text)
}

#[test]
fn a_run_operated_with_reach_ctl_replays_with_its_requests_and_not_without() {
    let ns = unique_namespace("rctl");
    let dir = std::env::temp_dir().join(format!("reach-replay-{ns}"));
    std::fs::create_dir_all(&dir).unwrap();
    let mut cfg = reach_rt::config::DaemonConfig::defaults();
    let workcell = scenario("workcell");
    cfg.servo = servo_config(&workcell, ControllerKind::Quaternion);
    cfg.servo.start_armed = false;
    // The configured goal (features a face produces at its distance: arming
    // with it is accepted), with another τ*.
    let goal: Vec<f64> = cfg.servo.goal.features.iter().flatten().copied().collect();
    let goal_features: Vec<String> = goal.iter().map(|f| format!("{f}")).collect();
    let beyond_range = format!("{}", 2.0 * cfg.servo.max_range_m);
    let cfg_path = dir.join("reachd.toml");
    std::fs::write(&cfg_path, reach_rt::config::to_toml(&cfg)).unwrap();
    let mcap = dir.join("run.mcap");
    let cfg_arg = cfg_path.to_str().unwrap();

    // Each on its readiness: the recorder's subscribers exist before the
    // daemon publishes, the daemon's ports before the sensor starts.
    let mut rec = Child::start_ready(
        "reach-rec",
        &[
            "--out",
            mcap.to_str().unwrap(),
            "--namespace",
            &ns,
            "--daemon-config",
            cfg_arg,
        ],
        &[],
    );
    let mut daemon = Child::start_ready("reachd", &["--config", cfg_arg, "--namespace", &ns], &[]);
    let probe = status_probe(&ns);
    wait_for(&probe, &mut daemon, 0, |_| true);

    // No sensor yet: refused, and recorded as judged without one.
    let (code, answer) = ctl(&ns, &["arm"]);
    assert_eq!(code, Some(1), "{answer}");
    assert_eq!(answer["refusal"], refusal::text(refusal::NO_SENSOR));

    let mut sim = Child::start_ready(
        "reach-sim",
        &[
            "--scenario",
            "workcell",
            "--namespace",
            &ns,
            "--duration",
            "600",
            "--lockstep-max-rate",
            "1000",
        ],
        &[],
    );
    // Disarmed, measuring: the face distance is observed.
    wait_for(&probe, &mut daemon, 10, |s| {
        ServoState::from_u32(s.state) == ServoState::Disarmed && s.distance_m > 0.0
    });

    let (code, answer) = ctl(&ns, &["arm", "--distance", &beyond_range]);
    assert_eq!(code, Some(1), "{answer}");
    assert_eq!(answer["refusal"], refusal::text(refusal::GOAL_OUT_OF_RANGE));

    let (code, answer) = ctl(&ns, &["teach"]);
    assert_eq!(code, Some(0), "teach: {answer}");
    let taught_distance = answer["goal"]["distance_m"].as_f64().unwrap();
    assert!(taught_distance > 0.0, "{answer}");

    // `=`: the first feature may be negative.
    let features = format!("--features={}", goal_features.join(","));
    let distance = format!("{}", cfg.servo.goal.distance_m);
    let (code, answer) = ctl(
        &ns,
        &["arm", "--distance", &distance, &features, "--tau", "1.05"],
    );
    assert_eq!(code, Some(0), "arm --features: {answer}");
    assert_eq!(answer["goal"]["tau"], 1.05);
    wait_for(&probe, &mut daemon, 300, armed);

    let (code, answer) = ctl(&ns, &["disarm"]);
    assert_eq!(code, Some(0), "disarm: {answer}");
    wait_for(&probe, &mut daemon, 100, |s| {
        ServoState::from_u32(s.state) == ServoState::Disarmed
    });
    let (code, answer) = ctl(&ns, &["arm"]);
    assert_eq!(code, Some(0), "arm again: {answer}");
    wait_for(&probe, &mut daemon, 300, armed);

    assert!(sim.terminate_cleanly(), "reach-sim: {}", sim.stderr());
    assert!(daemon.terminate_cleanly(), "reachd: {}", daemon.stderr());
    assert!(rec.terminate_cleanly(), "reach-rec: {}", rec.stderr());
    let bytes = std::fs::read(&mcap).unwrap();

    // Every request is recorded with its answer, in the order made; the two
    // `arm` with options each asked for the held goal first.
    let records = control_messages(&bytes);
    let summary: Vec<(String, bool, u64)> = records
        .iter()
        .map(|r| {
            (
                r["request"]["kind"].as_str().unwrap().to_string(),
                r["accepted"].as_bool().unwrap(),
                r["refusal"].as_u64().unwrap(),
            )
        })
        .collect();
    let expected: Vec<(String, bool, u64)> = [
        ("arm", false, u64::from(refusal::NO_SENSOR)),
        ("status", true, 0),
        ("arm", false, u64::from(refusal::GOAL_OUT_OF_RANGE)),
        ("teach", true, 0),
        ("status", true, 0),
        ("arm", true, 0),
        ("disarm", true, 0),
        ("arm", true, 0),
    ]
    .into_iter()
    .map(|(k, a, r)| (k.to_string(), a, r))
    .collect();
    assert_eq!(summary, expected);
    assert_eq!(records[0]["sensor_live"], false);
    assert_eq!(records[3]["sensor_live"], true);
    let with_features = &records[5]["request"]["goal"];
    assert_eq!(with_features["tau"], 1.05);
    for (i, f) in goal.iter().enumerate() {
        assert_eq!(with_features["features"][i].as_f64(), Some(*f));
    }
    assert_eq!(
        with_features["distance_m"].as_f64(),
        Some(cfg.servo.goal.distance_m)
    );
    let ticks: Vec<u64> = records
        .iter()
        .map(|r| r["tick"].as_u64().unwrap())
        .collect();
    assert!(
        ticks.windows(2).all(|w| w[0] <= w[1]) && ticks[0] > 0,
        "ticks {ticks:?}"
    );

    // Replayed with its requests: nothing differs.
    let (code, text) = replay(&mcap);
    println!("{text}");
    assert_eq!(code, Some(0), "{text}");
    assert!(text.contains(" ticks: 0 commands differ"), "{text}");
    assert!(!text.contains("replayed 0 ticks"), "{text}");
    assert!(
        text.contains(&format!(
            "applied {} control requests: 0 answers differ",
            expected.len()
        )),
        "{text}"
    );

    // Without them the servo never arms in the replay: commands differ.
    let bare = dir.join("without-control.mcap");
    assert_eq!(drop_control(&bytes, &bare), expected.len());
    let (code, text) = replay(&bare);
    println!("without /servo/control: {text}");
    assert_eq!(code, Some(1), "{text}");
    assert!(!text.contains(" 0 commands differ"), "{text}");
    let _ = std::fs::remove_dir_all(&dir);
    drop(probe);
}
