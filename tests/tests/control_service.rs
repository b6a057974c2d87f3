//! Operating a real reachd over `{ns}/control` with the real `reach ctl`
//! (issue 14): it starts Disarmed and commands only halts; requests are
//! refused with their reason (no daemon, no sensor, goal out of range,
//! already armed, bad arguments); Teach takes the current features as the
//! goal; Disarm halts from the next command on; Arm with a goal given on the
//! command line reaches the face (graded by the emulator's truth); a storm
//! of requests is answered without the loop reaching the heap.

use ipc_types::{ControlKind, ServoState};
use reach_launcher::control::ControlClient;
use reach_rt::ipc::monotonic_ns;
use reach_tests::{
    Probe, binary, converged_by_truth, scenario, start_disarmed_daemon, unique_namespace,
};
use std::time::Duration;

/// `reach ctl ARGS --namespace NS --json`: exit code and the JSON answer.
fn ctl(ns: &str, args: &[&str]) -> (Option<i32>, serde_json::Value, String) {
    let out = std::process::Command::new(binary("reach"))
        .arg("ctl")
        .args(args)
        .args(["--namespace", ns, "--json"])
        .output()
        .expect("run reach ctl");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let json = serde_json::from_str(stdout.trim()).unwrap_or(serde_json::Value::Null);
    (
        out.status.code(),
        json,
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

#[test]
fn an_operator_arms_teaches_and_disarms_a_real_reachd() {
    let ns = unique_namespace("ctl");
    // Nothing on a namespace: exit 3, saying so.
    let (code, _, err) = ctl(&format!("{ns}none"), &["status"]);
    assert_eq!(code, Some(3), "{err}");
    assert!(err.contains("no reachd"), "{err}");

    let mut daemon = start_disarmed_daemon(&ns);
    let (code, status, err) = ctl(&ns, &["status"]);
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(status["armed"], false);
    // README: `--namespace NS` (or `$REACH_NAMESPACE`) picks the daemon.
    let by_env = std::process::Command::new(binary("reach"))
        .args(["ctl", "status", "--json"])
        .env("REACH_NAMESPACE", &ns)
        .output()
        .expect("run reach ctl");
    assert_eq!(
        by_env.status.code(),
        Some(0),
        "$REACH_NAMESPACE: {}",
        String::from_utf8_lossy(&by_env.stderr)
    );
    let by_env = std::process::Command::new(binary("reach"))
        .args(["ctl", "status", "--json"])
        .env("REACH_NAMESPACE", format!("{ns}none"))
        .output()
        .expect("run reach ctl");
    assert_eq!(
        by_env.status.code(),
        Some(3),
        "$REACH_NAMESPACE picks no daemon"
    );
    // No sensor yet: Arm is refused with the reason, exit 1.
    let (code, refused, _) = ctl(&ns, &["arm"]);
    assert_eq!(code, Some(1));
    assert_eq!(refused["accepted"], false);
    assert!(refused["refusal"].as_str().unwrap().contains("no sensor"));
    // A longer wait for the answer, as a loaded machine may need; a wait
    // that is not a positive duration exits 2 naming the flag.
    let (code, status, err) = ctl(&ns, &["status", "--timeout", "30"]);
    assert_eq!((code, &status["armed"]), (Some(0), &false.into()), "{err}");
    for bad in ["0", "-1", "nan"] {
        let (code, _, err) = ctl(&ns, &["status", "--timeout", bad]);
        assert_eq!(code, Some(2), "--timeout {bad}: {err}");
        assert!(err.contains("--timeout"), "{err}");
    }
    // Bad arguments: exit 2, naming them.
    let (code, _, err) = ctl(&ns, &["arm", "--features=1,2,3"]);
    assert_eq!(code, Some(2));
    assert!(err.contains("--features"), "{err}");

    // The sensor comes: the daemon reports Disarmed and commands only halts.
    let probe = Probe::new(&ns);
    let mut sim = reach_tests::start_workcell_sim(&ns, "60", &[]);
    let (truth, statuses, commands) = probe.collect(Duration::from_secs(60), |t, s, c| {
        c.len() >= 200 && t.len() >= 200 && s.iter().any(|s| s.state == ServoState::Disarmed as u32)
    });
    assert!(
        statuses
            .iter()
            .any(|s| s.state == ServoState::Disarmed as u32)
    );
    assert!(
        commands.iter().all(|(_, c)| c.is_halt()),
        "disarmed, yet moved"
    );
    let moved = (reach_sim::metrics::distance_to_goal(&truth[0])
        - reach_sim::metrics::distance_to_goal(truth.last().unwrap()))
    .abs();
    assert!(moved < 1e-9, "the robot moved {moved} m while disarmed");

    // Out of range: refused, nothing changes.
    let (code, refused, _) = ctl(&ns, &["arm", "--distance", "1000"]);
    assert_eq!(code, Some(1));
    assert!(
        refused["refusal"]
            .as_str()
            .unwrap()
            .contains("out of range")
    );
    assert_eq!(refused["armed"], false);

    // Teach: the features seen now become the goal.
    let (code, taught, err) = ctl(&ns, &["teach"]);
    assert_eq!(code, Some(0), "{err}");
    let goal: Vec<f64> = serde_json::from_value(taught["goal"]["features"].clone()).unwrap();
    let seen: Vec<f64> = serde_json::from_value(taught["status"]["features"].clone()).unwrap();
    for (g, s) in goal.iter().zip(&seen) {
        assert!((g - s).abs() < 1e-9, "taught {goal:?}, seen {seen:?}");
    }
    let taught_distance = taught["goal"]["distance_m"].as_f64().unwrap();
    assert!((taught_distance - taught["status"]["distance_m"].as_f64().unwrap()).abs() < 1e-9);
    // And they are the emulator's: the robot has not moved (disarmed), so
    // the truth's distance and features are those of the pose taught.
    let here = truth.last().unwrap();
    assert!(
        (taught_distance - here.distance_m).abs() < 1e-3,
        "taught {taught_distance} m, the face is {} m away",
        here.distance_m
    );
    for (i, g) in goal.iter().enumerate().take(4) {
        let tolerance = if i % 2 == 0 { 5e-3 } else { 0.5 };
        assert!(
            (g - here.features[i]).abs() <= tolerance,
            "taught feature {i} {g}, truth {}",
            here.features[i]
        );
    }

    // Arm with the taught goal; arming again with another goal is refused.
    let (code, armed, err) = ctl(&ns, &["arm"]);
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(armed["armed"], true);
    let (code, refused, _) = ctl(&ns, &["arm", "--tau", "1.5"]);
    assert_eq!(code, Some(1));
    assert!(
        refused["refusal"]
            .as_str()
            .unwrap()
            .contains("already armed")
    );

    // Disarm: every command published after the answer is a halt.
    let (code, _, err) = ctl(&ns, &["disarm"]);
    let answered_ns = monotonic_ns();
    assert_eq!(code, Some(0), "{err}");
    let (_, _, after) = probe.collect(Duration::from_secs(30), |_, _, c| {
        c.iter()
            .filter(|(_, c)| c.header.stamp_ns > answered_ns)
            .count()
            >= 50
    });
    assert!(
        after
            .iter()
            .filter(|(_, c)| c.header.stamp_ns > answered_ns)
            .all(|(_, c)| c.is_halt()),
        "a command after Disarm was not a halt"
    );

    // Arm with the workcell goal given on the command line: it reaches the face.
    let s = scenario("workcell");
    let goal = s.goal_features(&s.world().unwrap());
    let features = goal
        .iter()
        .flat_map(|f| [f[0], f[1]])
        .map(|v| format!("{v:e}"))
        .collect::<Vec<_>>()
        .join(",");
    let distance = s.goal.distance_m.to_string();
    let (code, armed, err) = ctl(
        &ns,
        &[
            "arm",
            "--distance",
            &distance,
            &format!("--features={features}"),
        ],
    );
    assert_eq!(code, Some(0), "{err} {armed}");

    // While it servoes, a storm of requests from another client.
    let storm = {
        let ns = ns.clone();
        std::thread::spawn(move || {
            let client = ControlClient::connect(&ns).expect("connect");
            let request = ControlClient::simple(ControlKind::GetStatus);
            (0..300)
                .filter(|_| {
                    client
                        .request(&request, Duration::from_secs(5))
                        .is_ok_and(|r| r.accepted == 1)
                })
                .count()
        })
    };
    let (truth, statuses, _) = probe.collect(Duration::from_secs(60), |t, s, _| {
        s.iter().any(|s| s.state == ServoState::Converged as u32)
            && converged_by_truth(&scenario("workcell"), t).is_some()
    });
    let answered = storm.join().expect("storm thread");
    assert_eq!(answered, 300, "every request of the storm answered");
    let at = converged_by_truth(&scenario("workcell"), &truth);
    println!("armed from the command line: converged by truth at {at:?} s of sim time");
    assert!(at.is_some(), "did not reach the face");
    let last = statuses.last().unwrap();
    let first = statuses.first().unwrap();
    println!(
        "storm of 300 requests answered; over it {} ticks, {} deadline misses, {} loop heap allocations",
        last.counters.ticks - first.counters.ticks,
        last.counters.deadline_misses - first.counters.deadline_misses,
        last.counters.loop_heap_allocations
    );
    assert_eq!(
        last.counters.loop_heap_allocations, 0,
        "the loop reached the heap"
    );
    sim.signal(libc::SIGTERM);
    let _ = sim.wait_timeout(Duration::from_secs(10));
    assert!(daemon.terminate_cleanly(), "reachd exits 0 on SIGTERM");
}
