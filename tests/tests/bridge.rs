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

/// `reach ctl --remote … ARGS --json`: exit code, JSON answer, stderr. The
/// wait for an answer is a hang guard long enough for a loaded machine.
fn remote_ctl(port: u16, cell: &str, args: &[&str]) -> (Option<i32>, serde_json::Value, String) {
    let out = std::process::Command::new(binary("reach"))
        .args(["ctl", "--remote", &endpoint(port), "--cell", cell, "--json"])
        .args(["--timeout", "30"])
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

/// `n` JSON documents from `sub`, as (`seq`, `stamp_ns`); fewer when 30 s
/// pass first (a hang guard: the callers assert the count).
fn seqs(
    sub: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    n: usize,
) -> Vec<(u64, u64)> {
    let give_up = Instant::now() + Duration::from_secs(30);
    let mut out = Vec::new();
    while out.len() < n && Instant::now() < give_up {
        if let Ok(Some(s)) = sub.recv_timeout(Duration::from_millis(200)) {
            let doc: serde_json::Value =
                serde_json::from_slice(&s.payload().to_bytes()).expect("a JSON document");
            out.push((
                doc["seq"].as_u64().expect("a seq"),
                doc["stamp_ns"].as_u64().expect("a stamp_ns"),
            ));
        }
    }
    out
}

fn median_step(seqs: &[(u64, u64)], field: impl Fn(&(u64, u64)) -> u64) -> u64 {
    let mut d: Vec<u64> = seqs
        .windows(2)
        .map(|w| field(&w[1]) - field(&w[0]))
        .collect();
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
        st.windows(2).all(|w| w[1].0 > w[0].0),
        "status out of order: {st:?}"
    );
    assert!(
        cmd.windows(2).all(|w| w[1].0 > w[0].0),
        "commands out of order"
    );
    // Full rate forwards every command (the queue may drop the oldest when
    // Zenoh falls behind on a loaded machine: the median step says which).
    assert_eq!(
        median_step(&cmd, |x| x.0),
        1,
        "full rate forwards every command"
    );
    // The status rate, in reachd's own stamps (never the test's clock):
    // at most 50 Hz means the forwarded statuses are 20 ms of the loop's
    // time apart; half that for the jitter of which status is the newest
    // when the bridge's turn comes. (A loaded machine only spaces them more.)
    let (st_seq_step, st_stamp_step) = (median_step(&st, |x| x.0), median_step(&st, |x| x.1));
    println!(
        "status forwarded every {st_seq_step}th (median), {:.1} ms of reachd's stamps apart",
        st_stamp_step as f64 * 1e-6
    );
    assert!(
        st_stamp_step >= 10_000_000,
        "status at 50 Hz forwarded {:.1} ms apart (median)",
        st_stamp_step as f64 * 1e-6
    );
    assert!(st_seq_step >= 2, "status forwarded at full rate");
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
        after.timing.max_connection_work_cpu_ns,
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
        after.timing.max_connection_work_cpu_ns < 1_000_000,
        "a tick that set up a connection took {} ns of CPU, over the period",
        after.timing.max_connection_work_cpu_ns
    );
    assert!(mid.counters.ticks < after.counters.ticks);

    // A restarted bridge resumes.
    let bridge = start_bridge(&ns, cell, port, true);
    let again = seqs(&subscribe("status"), 5);
    assert_eq!(again.len(), 5, "a restarted bridge forwards again");
    assert!(again[0].0 > st.last().unwrap().0);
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

/// Runs Debian's `openssl` CLI in `dir`; fails the test with its stderr.
fn openssl(dir: &std::path::Path, args: &[&str]) {
    let out = std::process::Command::new("openssl")
        .current_dir(dir)
        .args(args)
        .output()
        .expect("run openssl (Debian's openssl package)");
    assert!(
        out.status.success(),
        "openssl {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A fresh certificate authority `{name}-ca.crt` (key `{name}-ca.key`) in
/// `dir`; with `server`, a key and certificate for 127.0.0.1 signed by it
/// (`{name}-server.key`, `{name}-server.crt`).
fn make_ca(dir: &std::path::Path, name: &str, server: bool) {
    std::fs::write(
        dir.join(format!("{name}-ca.cnf")),
        format!(
            "[req]\ndistinguished_name = dn\nprompt = no\n[dn]\nCN = reach test CA {name}\n\
             [v3]\nbasicConstraints = critical,CA:TRUE\nkeyUsage = critical,keyCertSign,cRLSign\n\
             subjectKeyIdentifier = hash\n"
        ),
    )
    .unwrap();
    let (cnf, key, crt) = (
        format!("{name}-ca.cnf"),
        format!("{name}-ca.key"),
        format!("{name}-ca.crt"),
    );
    let ec = [
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:prime256v1",
        "-nodes",
    ];
    let mut args = vec!["req", "-x509"];
    args.extend(ec);
    args.extend([
        "-keyout",
        &key,
        "-out",
        &crt,
        "-days",
        "2",
        "-config",
        &cnf,
        "-extensions",
        "v3",
    ]);
    openssl(dir, &args);
    if !server {
        return;
    }
    std::fs::write(
        dir.join(format!("{name}-server.ext")),
        "basicConstraints = CA:FALSE\nkeyUsage = critical,digitalSignature\n\
         extendedKeyUsage = serverAuth\nsubjectAltName = IP:127.0.0.1,DNS:localhost\n",
    )
    .unwrap();
    let (skey, csr, scrt, ext) = (
        format!("{name}-server.key"),
        format!("{name}-server.csr"),
        format!("{name}-server.crt"),
        format!("{name}-server.ext"),
    );
    let mut args = vec!["req", "-new"];
    args.extend(ec);
    args.extend(["-keyout", &skey, "-out", &csr, "-subj", "/CN=reach-bridge"]);
    openssl(dir, &args);
    openssl(
        dir,
        &[
            "x509",
            "-req",
            "-in",
            &csr,
            "-CA",
            &crt,
            "-CAkey",
            &key,
            "-CAcreateserial",
            "-out",
            &scrt,
            "-days",
            "2",
            "-extfile",
            &ext,
        ],
    );
}

/// A Zenoh client of its own (not the launcher's settings code): client
/// mode, connecting to `endpoint` only, trusting `root_ca` when given.
fn tls_client(endpoint: &str, root_ca: Option<&std::path::Path>) -> zenoh::Result<zenoh::Session> {
    let tls = root_ca.map_or(String::new(), |ca| {
        format!(
            "transport: {{ link: {{ tls: {{ root_ca_certificate: {} }} }} }},",
            serde_json::json!(ca)
        )
    });
    let text = format!(
        "{{ mode: \"client\", connect: {{ endpoints: [{}] }}, \
         scouting: {{ multicast: {{ enabled: false }} }}, {tls} }}",
        serde_json::json!(endpoint)
    );
    let config = zenoh::Config::from_json5(&text).expect("a valid client config");
    zenoh::open(config).wait()
}

#[test]
fn tls_admits_a_client_with_the_ca_and_refuses_one_without() {
    let ns = unique_namespace("bridgetls");
    let cell = "cell-t";
    let port = free_port();
    let dir = std::env::temp_dir().join(format!("reach-{ns}"));
    std::fs::create_dir_all(&dir).unwrap();
    // The cell's CA and the bridge's certificate, and another CA that
    // signed nothing the bridge presents.
    make_ca(&dir, "cell", true);
    make_ca(&dir, "other", false);
    let endpoint = format!("tls/127.0.0.1:{port}");
    // As README says: TLS in a Zenoh JSON5 file named by zenoh.config_file,
    // the endpoint `tls/host:port` in zenoh.listen.
    let server = dir.join("bridge-zenoh.json5");
    std::fs::write(
        &server,
        format!(
            "{{ transport: {{ link: {{ tls: {{ listen_private_key: {}, listen_certificate: {} }} }} }} }}",
            serde_json::json!(dir.join("cell-server.key")),
            serde_json::json!(dir.join("cell-server.crt"))
        ),
    )
    .unwrap();
    let cfg = dir.join("bridge.toml");
    std::fs::write(
        &cfg,
        format!(
            "cell = \"{cell}\"\nnamespace = \"{ns}\"\n[zenoh]\nlisten = [\"{endpoint}\"]\n\
             config_file = \"{}\"\n[telemetry]\nstatus = 50.0\n",
            server.display()
        ),
    )
    .unwrap();
    let mut daemon = start_disarmed_daemon(&ns);
    let probe = reach_tests::status_probe(&ns);
    let first = reach_tests::next_status(&probe, &mut daemon);
    let bridge = Child::start_ready("reach-bridge", &["--config", cfg.to_str().unwrap()], &[]);

    // With the cell's CA: the session opens and the cell's status arrives
    // over TLS, newer than the status seen before the bridge started.
    let session = tls_client(&endpoint, Some(&dir.join("cell-ca.crt")))
        .expect("a client with the cell's CA connects over TLS");
    let sub = session
        .declare_subscriber(telemetry_key(cell, "status"))
        .wait()
        .unwrap();
    let got = seqs(&sub, 3);
    assert_eq!(got.len(), 3, "no status over TLS");
    assert!(
        got[0].0 > first.header.seq && got.windows(2).all(|w| w[1].0 > w[0].0),
        "statuses over TLS out of order or stale: {got:?}"
    );
    drop(sub);
    drop(session);

    // Without the CA (the system's roots only), and with another CA: refused.
    for (what, ca) in [
        ("no CA", None),
        ("another CA", Some(dir.join("other-ca.crt"))),
    ] {
        match tls_client(&endpoint, ca.as_deref()) {
            Err(e) => println!("TLS client with {what}: refused ({e})"),
            Ok(session) => {
                // A session that opened anyway must see nothing of the cell.
                let sub = session
                    .declare_subscriber(telemetry_key(cell, "status"))
                    .wait()
                    .unwrap();
                let leaked = sub.recv_timeout(Duration::from_secs(2));
                panic!("a TLS client with {what} opened a session: {leaked:?}");
            }
        }
    }
    // A plain TCP client on the TLS port gets nothing either.
    assert!(
        tls_client(&format!("tcp/127.0.0.1:{port}"), None).is_err(),
        "a plain TCP client connected to the TLS endpoint"
    );

    // `reach ctl --remote tls/… --zenoh-config FILE`, as README documents.
    let client_cfg = dir.join("operator.json5");
    std::fs::write(
        &client_cfg,
        format!(
            "{{ transport: {{ link: {{ tls: {{ root_ca_certificate: {} }} }} }} }}",
            serde_json::json!(dir.join("cell-ca.crt"))
        ),
    )
    .unwrap();
    let ask = |extra: &[&str]| {
        let out = std::process::Command::new(binary("reach"))
            .args(["ctl", "--remote", &endpoint, "--cell", cell, "--json"])
            .args(extra)
            .arg("status")
            .output()
            .expect("run reach ctl");
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stdout).to_string(),
            String::from_utf8_lossy(&out.stderr).to_string(),
        )
    };
    let (code, stdout, err) = ask(&["--zenoh-config", client_cfg.to_str().unwrap()]);
    assert_eq!(code, Some(0), "reach ctl over TLS with the CA: {err}");
    let answer: serde_json::Value = serde_json::from_str(stdout.trim()).expect("JSON answer");
    assert_eq!(answer["armed"], false, "{answer}");
    let (code, _, err) = ask(&[]);
    assert_eq!(code, Some(3), "reach ctl over TLS without the CA: {err}");
    println!(
        "TLS: the CA's client and reach ctl answered; no CA, another CA and plain TCP refused"
    );
    drop(bridge);
    assert!(daemon.terminate_cleanly(), "{}", daemon.stderr());
    let _ = std::fs::remove_dir_all(&dir);
}
