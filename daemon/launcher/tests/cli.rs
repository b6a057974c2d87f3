//! `reach config`: the daemon config of a scenario, as reachd reads it, with
//! the goal taught at the scenario's goal pose; bad arguments exit 2.

use std::process::Command;

fn reach(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_reach"))
        .args(args)
        .output()
        .expect("run reach")
}

#[test]
fn config_prints_a_daemon_config_with_the_taught_goal() {
    let out = reach(&["config", "--scenario", "paper", "--namespace", "cell7"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let config = reach_rt::config::DaemonConfig::from_toml(&text).expect("reachd reads it");
    assert_eq!(config.namespace, "cell7");
    let goal = &config.servo.goal.features[0];
    // method.md §7: the paper's goal shows θ* = 20°, ρ* = 12 in its units.
    assert!(
        (goal[0].to_degrees() - 20.0).abs() < 0.1 && (goal[1] - 12.0).abs() < 0.01,
        "taught goal {goal:?}"
    );
}

#[test]
fn bad_arguments_exit_2() {
    for args in [
        &["config", "--controller", "pid"][..],
        &["config", "--intrinsics", "guess"],
        &["config", "--scenario", "/nonexistent.toml"],
        &["demo", "--trigger", "sometimes"],
    ] {
        let out = reach(args);
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        assert!(!out.stderr.is_empty(), "{args:?} says why");
    }
}
