//! reach-bridge (issue 17), with real Zenoh sessions over loopback TCP and
//! real processes: telemetry reaches a Zenoh subscriber in order at its
//! configured rate; `reach ctl --remote` arms the cell through the bridge
//! and the cell reaches the face (graded by truth); remote control is
//! refused when the config leaves it off; the bridge starting and being
//! killed mid-reach costs the loop no allocation and only connection work
//! that fits in a tick, and a restarted bridge resumes.

use ipc_types::ServoState;
use reach_launcher::remote::{ZenohSettings, telemetry_key};
use reach_tests::{
    Child, Probe, binary, converged_by_truth, scenario, start_disarmed_daemon, unique_namespace,
};
use std::time::{Duration, Instant};
use zenoh::Wait;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

fn start_bridge(ns: &str, cell: &str, port: u16, remote: bool) -> Child {
    let path = std::env::temp_dir().join(format!("bridge-{ns}-{port}.toml"));
    let text = format!(
        "cell = \"{cell}\"\nnamespace = \"{ns}\"\n[zenoh]\nlisten = [\"{}\"]\n\
         [telemetry]\nstatus = 50.0\ncommand = \"full\"\n[control]\nremote = {remote}\n",
        endpoint(port)
    );
    std::fs::write(&path, text).expect("write bridge config");
    Child::start_ready("reach-bridge", &["--config", path.to_str().unwrap()], &[])
}

fn zenoh_client(port: u16) -> zenoh::Session {
    ZenohSettings {
        mode: "client".into(),
        connect: vec![endpoint(port)],
        ..ZenohSettings::default()
    }
    .open()
    .expect("a zenoh client session")
}

/// `reach ctl --remote … ARGS --json`: exit code, JSON answer, stderr.
fn remote_ctl(port: u16, cell: &str, args: &[&str]) -> (Option<i32>, serde_json::Value, String) {
    let out = std::process::Command::new(binary("reach"))
        .args(["ctl", "--remote", &endpoint(port), "--cell", cell, "--json"])
        .args(args)
        .output()
        .expect("run reach ctl");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    (
        out.status.code(),
        serde_json::from_str(stdout.trim()).unwrap_or(serde_json::Value::Null),
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

/// `n` JSON documents from `sub` (at most 30 s), by their `seq`.
fn seqs(
    sub: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    n: usize,
) -> Vec<u64> {
    let give_up = Instant::now() + Duration::from_secs(30);
    let mut out = Vec::new();
    while out.len() < n && Instant::now() < give_up {
        if let Ok(Some(s)) = sub.recv_timeout(Duration::from_millis(200)) {
            let doc: serde_json::Value =
                serde_json::from_slice(&s.payload().to_bytes()).expect("a JSON document");
            out.push(doc["seq"].as_u64().expect("a seq"));
        }
    }
    out
}

fn median_step(seqs: &[u64]) -> u64 {
    let mut d: Vec<u64> = seqs.windows(2).map(|w| w[1] - w[0]).collect();
    d.sort_unstable();
    d[d.len() / 2]
}

#[test]
fn telemetry_and_remote_control_through_the_bridge() {
    let ns = unique_namespace("bridge");
    let cell = "cell-a";
    let port = free_port();
    let probe = Probe::new(&ns);
    let mut daemon = start_disarmed_daemon(&ns);
    let mut sim = reach_tests::start_workcell_sim(&ns, "60", &[]);
    let status_probe = reach_tests::status_probe(&ns);
    let before = reach_tests::next_status(&status_probe, &mut daemon);
    let mut bridge = start_bridge(&ns, cell, port, true);

    let session = zenoh_client(port);
    // Status at 50 Hz of a 1 kHz loop: about one in twenty; commands at
    // full rate: every one. Both in order. (One subscriber at a time: a
    // subscriber's channel that is full holds up the session's reception.)
    let subscribe = |stream: &str| {
        session
            .declare_subscriber(telemetry_key(cell, stream))
            .wait()
            .unwrap()
    };
    let st = seqs(&subscribe("status"), 40);
    let cmd = seqs(&subscribe("command"), 300);
    assert_eq!((st.len(), cmd.len()), (40, 300), "telemetry arrived");
    assert!(
        st.windows(2).all(|w| w[1] > w[0]),
        "status out of order: {st:?}"
    );
    assert!(cmd.windows(2).all(|w| w[1] > w[0]), "commands out of order");
    let (st_step, cmd_step) = (median_step(&st), median_step(&cmd));
    println!(
        "status seq step (median) {st_step} at 50 Hz; command seq step {cmd_step} at full rate"
    );
    assert!(
        (10..=40).contains(&st_step),
        "status at 50 Hz forwarded every {st_step}th"
    );
    assert_eq!(cmd_step, 1, "full rate forwards every command");

    // Remote status and arm, graded by truth.
    let (code, answer, err) = remote_ctl(port, cell, &["status"]);
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(answer["armed"], false, "{answer}");
    let s = scenario("workcell");
    let features = s
        .goal_features(&s.world().unwrap())
        .iter()
        .flat_map(|f| [f[0], f[1]])
        .map(|v| format!("{v:e}"))
        .collect::<Vec<_>>()
        .join(",");
    let (code, refused, _) = remote_ctl(port, cell, &["arm", "--distance", "1000"]);
    assert_eq!(code, Some(1), "the daemon's refusal comes back: {refused}");
    let (code, armed, err) = remote_ctl(
        port,
        cell,
        &[
            "arm",
            "--distance",
            &s.goal.distance_m.to_string(),
            &format!("--features={features}"),
        ],
    );
    assert_eq!(code, Some(0), "{err} {armed}");
    assert_eq!(armed["armed"], true, "{armed}");

    // Mid-reach, the bridge dies; the loop does not notice.
    let mid = reach_tests::next_status(&status_probe, &mut daemon);
    bridge.signal(libc::SIGKILL);
    let _ = bridge.0.wait();
    let (truth, statuses, _) = probe.collect(Duration::from_secs(60), |t, s, _| {
        s.iter().any(|s| s.state == ServoState::Converged as u32)
            && converged_by_truth(&scenario("workcell"), t).is_some()
    });
    let at = converged_by_truth(&scenario("workcell"), &truth);
    println!("armed through Zenoh: converged by truth at {at:?} s of sim time");
    assert!(
        at.is_some(),
        "the remotely armed cell did not reach the face"
    );
    let after = *statuses.last().unwrap();
    let connection_ticks = after.counters.connection_ticks - before.counters.connection_ticks;
    println!(
        "bridge started, ran and was killed: {} ticks, {connection_ticks} loop connection ticks \
         (longest {} ns CPU), {} overruns, {} deadline misses, loop heap allocations {}",
        after.counters.ticks - before.counters.ticks,
        after.max_connection_work_cpu_ns,
        after.counters.overruns - before.counters.overruns,
        after.counters.deadline_misses - before.counters.deadline_misses,
        after.counters.loop_heap_allocations
    );
    assert_eq!(
        after.counters.loop_heap_allocations, 0,
        "the loop reached the heap"
    );
    // The bridge's command subscription is the one connection the loop sets
    // up itself (its status and control are the relay thread's); it fits
    // in the tick.
    assert!(
        connection_ticks >= 1,
        "the bridge's command subscription was not counted"
    );
    assert!(
        after.max_connection_work_cpu_ns < 1_000_000,
        "a tick that set up a connection took {} ns of CPU, over the period",
        after.max_connection_work_cpu_ns
    );
    assert!(mid.counters.ticks < after.counters.ticks);

    // A restarted bridge resumes.
    let bridge = start_bridge(&ns, cell, port, true);
    let again = seqs(&subscribe("status"), 5);
    assert_eq!(again.len(), 5, "a restarted bridge forwards again");
    assert!(again[0] > *st.last().unwrap());
    drop(bridge);
    sim.signal(libc::SIGTERM);
    let _ = sim.wait_timeout(Duration::from_secs(10));
    assert!(daemon.terminate_cleanly(), "{}", daemon.stderr());
}

#[test]
fn remote_control_is_refused_unless_enabled() {
    let ns = unique_namespace("bridgeoff");
    let cell = "cell-b";
    let port = free_port();
    let mut daemon = start_disarmed_daemon(&ns);
    let mut sim = reach_tests::start_workcell_sim(&ns, "30", &[]);
    let bridge = start_bridge(&ns, cell, port, false);
    let (code, answer, err) = remote_ctl(port, cell, &["status"]);
    assert_eq!(code, Some(0), "status is always answered: {err}");
    assert_eq!(answer["armed"], false);
    for action in [&["arm"][..], &["teach"], &["disarm"]] {
        let (code, _, err) = remote_ctl(port, cell, action);
        assert_eq!(code, Some(1), "{action:?}: {err}");
        assert!(err.contains("remote control is disabled"), "{err}");
    }
    let (code, answer, _) = remote_ctl(port, cell, &["status"]);
    assert_eq!(
        (code, &answer["armed"]),
        (Some(0), &serde_json::json!(false)),
        "still disarmed"
    );
    // A cell nobody bridges: no answer, exit 3.
    let (code, _, err) = remote_ctl(port, "cell-nobody", &["status"]);
    assert_eq!(code, Some(3), "{err}");
    drop(bridge);
    // No bridge at all on the endpoint: exit 3 too.
    let (code, _, err) = remote_ctl(free_port(), cell, &["status"]);
    assert_eq!(code, Some(3), "{err}");
    sim.signal(libc::SIGTERM);
    let _ = sim.wait_timeout(Duration::from_secs(10));
    assert!(daemon.terminate_cleanly(), "{}", daemon.stderr());
}

#[test]
fn user_password_authentication_guards_the_bridge() {
    let ns = unique_namespace("bridgeauth");
    let cell = "cell-c";
    let port = free_port();
    let dir = std::env::temp_dir().join(format!("reach-{ns}"));
    std::fs::create_dir_all(&dir).unwrap();
    let dictionary = dir.join("users");
    std::fs::write(&dictionary, "operator:s3cret\n").unwrap();
    let cfg = dir.join("bridge.toml");
    std::fs::write(
        &cfg,
        format!(
            "cell = \"{cell}\"\nnamespace = \"{ns}\"\n[zenoh]\nlisten = [\"{}\"]\n\
             [zenoh.auth]\ndictionary_file = \"{}\"\n",
            endpoint(port),
            dictionary.display()
        ),
    )
    .unwrap();
    let mut daemon = start_disarmed_daemon(&ns);
    let bridge = Child::start_ready("reach-bridge", &["--config", cfg.to_str().unwrap()], &[]);
    let credentials = |user: &str, password: &str| {
        let path = dir.join(format!("zenoh-{user}-{password}.json5"));
        std::fs::write(
            &path,
            format!(
                "{{ transport: {{ auth: {{ usrpwd: {{ user: \"{user}\", password: \"{password}\" }} }} }} }}"
            ),
        )
        .unwrap();
        path
    };
    let ask = |extra: &[&str]| {
        let out = std::process::Command::new(binary("reach"))
            .args(["ctl", "--remote", &endpoint(port), "--cell", cell])
            .args(extra)
            .arg("status")
            .output()
            .expect("run reach ctl");
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).to_string(),
        )
    };
    let (code, err) = ask(&[]);
    assert_eq!(code, Some(3), "no credentials: {err}");
    let wrong = credentials("operator", "guess");
    let (code, err) = ask(&["--zenoh-config", wrong.to_str().unwrap()]);
    assert_eq!(code, Some(3), "a wrong password: {err}");
    let right = credentials("operator", "s3cret");
    let (code, err) = ask(&["--zenoh-config", right.to_str().unwrap()]);
    assert_eq!(code, Some(0), "the operator's credentials: {err}");
    println!("user/password: none and a wrong one refused (exit 3), the operator's answered");
    drop(bridge);
    assert!(daemon.terminate_cleanly(), "{}", daemon.stderr());
    let _ = std::fs::remove_dir_all(&dir);
}
