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

/// (time since start, message) for every datagram until `until`.
fn read(socket: &UnixDatagram, duration: Duration) -> Vec<(Duration, String)> {
    let start = Instant::now();
    let mut out = Vec::new();
    let mut buf = [0u8; 4096];
    while start.elapsed() < duration {
        if let Ok(n) = socket.recv(&mut buf) {
            for line in String::from_utf8_lossy(&buf[..n]).lines() {
                out.push((start.elapsed(), line.to_string()));
            }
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
    let messages = read(&socket, Duration::from_millis(1500));
    let has = |m: &str| messages.iter().any(|(_, x)| x == m);
    assert!(has("READY=1"), "{messages:?}");
    assert!(
        messages.iter().any(|(_, x)| x.starts_with("STATUS=state ")),
        "{messages:?}"
    );
    let pings = messages.iter().filter(|(_, x)| x == "WATCHDOG=1").count();
    assert!(
        pings >= 5,
        "only {pings} watchdog pings in 1.5 s at a 0.2 s watchdog: {messages:?}"
    );
    daemon.signal(libc::SIGTERM);
    let after = read(&socket, Duration::from_millis(500));
    assert!(after.iter().any(|(_, x)| x == "STOPPING=1"), "{after:?}");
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
