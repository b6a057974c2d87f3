//! reach-sim's command line (issue 3): a bad scenario exits 2 naming the key
//! and its range, an invisible start is a clear error.
//! (Being an integration test of this package also makes `cargo test
//! --workspace` build the `reach-sim` binary the process tests start.)

use std::process::Command;

fn sim(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_reach-sim"))
        .args(args)
        .output()
        .expect("run reach-sim")
}

fn scenario_file(name: &str, text: &str) -> std::path::PathBuf {
    let path =
        std::env::temp_dir().join(format!("reach-sim-cli-{}-{name}.toml", std::process::id()));
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn a_bad_scenario_key_exits_2_with_its_name_and_range() {
    let text = reach_sim::scenario::Scenario::bundled("workcell")
        .unwrap()
        .replace("peak_sigma_px = 0.1", "peak_sigma_px = -4.0");
    let path = scenario_file("bad", &text);
    let out = sim(&["--scenario", path.to_str().unwrap(), "--print-config"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("noise.peak_sigma_px") && err.contains("[0, 100]"),
        "{err}"
    );
    let out = sim(&["--scenario", "/nonexistent.toml"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent.toml"));
}

#[test]
fn a_start_without_a_visible_stripe_is_a_clear_error() {
    let text = reach_sim::scenario::Scenario::bundled("workcell")
        .unwrap()
        .replace("angle_rad = 0.5235987755982988", "angle_rad = 3.0");
    let path = scenario_file("blind", &text);
    let out = sim(&["--scenario", path.to_str().unwrap(), "--duration", "1"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("stripe") && err.contains("start pose"),
        "{err}"
    );
}

#[test]
fn exit_at_injects_a_sensor_crash_with_exit_3() {
    // README: fault injection `--exit-at`; in realtime nothing waits for a
    // daemon, so the run reaches the fault by itself.
    let ns = format!("reach-sim-cli-exit-{}", std::process::id());
    let out = sim(&[
        "--scenario",
        "workcell",
        "--namespace",
        &ns,
        "--realtime",
        "--duration",
        "5",
        "--exit-at",
        "0.2",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(3), "{err}");
    assert!(
        err.contains("fault injection") && err.contains("0.200"),
        "{err}"
    );
}
