//! The systemd notify protocol against a real socket (issue 4): READY=1,
//! STATUS=, repeated WATCHDOG=1, STOPPING=1 after SIGTERM, exit 0; and a
//! frozen loop stops the watchdog pings.

use reach_tests::{Child, unique_namespace};
use std::os::unix::net::UnixDatagram;
use std::time::{Duration, Instant};

fn listen(tag: &str) -> (UnixDatagram, std::path::PathBuf) {
    let path = std::env::temp_dir().join(format!("reach-notify-{}-{tag}.sock", std::process::id()));
    let _ = std::fs::remove_file(&path);
    let socket = UnixDatagram::bind(&path).expect("bind notify socket");
    socket
        .set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    (socket, path)
}

/// Every message until `done` says the messages so far are enough. The
/// 60 s only ends a test that would otherwise hang (with what came).
fn read_until(socket: &UnixDatagram, done: impl Fn(&[String]) -> bool) -> Vec<String> {
    let hang_guard = Instant::now();
    let mut out = Vec::new();
    let mut buf = [0u8; 4096];
    while !done(&out) {
        assert!(
            hang_guard.elapsed() < Duration::from_secs(60),
            "hang guard: the messages never came: {out:?}"
        );
        if let Ok(n) = socket.recv(&mut buf) {
            out.extend(String::from_utf8_lossy(&buf[..n]).lines().map(String::from));
        }
    }
    out
}

#[test]
fn ready_status_watchdog_and_stopping() {
    let (socket, path) = listen("ok");
    let ns = unique_namespace("sd");
    let daemon = Child::start(
        "reachd",
        &["--namespace", &ns],
        &[
            ("NOTIFY_SOCKET", path.to_str().unwrap()),
            ("WATCHDOG_USEC", "200000"),
        ],
    );
    let mut daemon = daemon;
    // READY=1 first, then STATUS= and repeated watchdog pings while the
    // loop runs (counted, not timed).
    let pings = |m: &[String]| m.iter().filter(|x| *x == "WATCHDOG=1").count();
    let messages = read_until(&socket, |m| {
        pings(m) >= 5 && m.iter().any(|x| x.starts_with("STATUS=state "))
    });
    assert_eq!(
        messages.iter().position(|x| x == "READY=1"),
        messages
            .iter()
            .position(|x| x == "READY=1" || x == "WATCHDOG=1" || x.starts_with("STATUS=")),
        "READY=1 comes before any other message: {messages:?}"
    );
    daemon.signal(libc::SIGTERM);
    let after = read_until(&socket, |m| m.iter().any(|x| x == "STOPPING=1"));
    assert!(
        after.iter().all(|x| x != "READY=1"),
        "READY=1 said twice: {after:?}"
    );
    let status = daemon
        .wait_timeout(Duration::from_secs(10))
        .expect("exits after SIGTERM");
    assert!(status.success(), "exit {status:?}: {}", daemon.stderr());
    let _ = std::fs::remove_file(&path);
}

#[test]
fn a_frozen_loop_stops_the_watchdog() {
    let (socket, path) = listen("frozen");
    let ns = unique_namespace("sdf");
    let mut daemon = Child::start(
        "reachd",
        &["--namespace", &ns],
        &[
            ("NOTIFY_SOCKET", path.to_str().unwrap()),
            ("WATCHDOG_USEC", "200000"),
            // The loop stalls after 300 ticks (0.3 s at 1 kHz).
            ("REACHD_TEST_FREEZE_AFTER_TICKS", "300"),
        ],
    );
    // Read until the pings have been silent for ten watchdog intervals
    // (the frozen loop); 60 s is only a watchdog for the test.
    let (mut messages, mut last_ping) = (Vec::new(), None::<std::time::Instant>);
    let start = std::time::Instant::now();
    let mut buf = [0u8; 4096];
    loop {
        if let Ok(n) = socket.recv(&mut buf) {
            for line in String::from_utf8_lossy(&buf[..n]).lines() {
                if line == "WATCHDOG=1" {
                    last_ping = Some(std::time::Instant::now());
                }
                messages.push(line.to_string());
            }
        }
        if last_ping.is_some_and(|t| t.elapsed() >= Duration::from_secs(2)) {
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "the watchdog never went silent: {messages:?}"
        );
    }
    assert!(messages.iter().any(|x| x == "READY=1"), "{messages:?}");
    assert!(
        matches!(daemon.0.try_wait(), Ok(None)),
        "the process is alive: only its loop froze, and the watchdog says so"
    );
    daemon.signal(libc::SIGTERM);
    assert!(
        daemon
            .wait_timeout(Duration::from_secs(10))
            .is_some_and(|s| s.success())
    );
    let _ = std::fs::remove_file(&path);
}
