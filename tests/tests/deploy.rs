//! The deployment files: the systemd units pass `systemd-analyze verify`
//! (with ExecStart pointed at the binaries just built), and
//! `deploy/iceoryx2.toml` loads with iceoryx2 and matches the limits reach
//! opens its services with.

use iceoryx2::prelude::SemanticString;
use reach_tests::binary;
use std::path::Path;

#[test]
fn systemd_units_pass_systemd_analyze_verify() {
    let Ok(version) = std::process::Command::new("systemd-analyze")
        .arg("--version")
        .output()
    else {
        println!(
            "SKIPPED: systemd-analyze is not installed on this machine (.ci/run installs it where it can)"
        );
        return;
    };
    assert!(version.status.success());
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/systemd");
    let dir = std::env::temp_dir().join(format!("reach-units-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut units = Vec::new();
    for name in [
        "reachd.service",
        "reach-sim.service",
        "reach-rec.service",
        "reach-bridge.service",
        "reach-cam.service",
        "reach-ros.service",
        "reach.target",
    ] {
        let mut text = std::fs::read_to_string(src.join(name)).unwrap();
        for bin in [
            "reachd",
            "reach-sim",
            "reach-rec",
            "reach-bridge",
            "reach-cam",
            "reach-ros",
        ] {
            text = text.replace(
                &format!("/usr/local/bin/{bin} "),
                &format!("{} ", binary(bin).display()),
            );
        }
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        units.push(path);
    }
    let out = std::process::Command::new("systemd-analyze")
        .arg("verify")
        .args(&units)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    // Outside a booted systemd (containers, CI) verify also reports that it
    // cannot reach the manager or find unrelated system units; keep only
    // findings about our files.
    let ours: Vec<&str> = stderr
        .lines()
        .filter(|l| {
            units
                .iter()
                .any(|u| l.contains(u.file_name().unwrap().to_str().unwrap()))
        })
        .collect();
    println!(
        "systemd-analyze verify: exit {:?}\n{stderr}",
        out.status.code()
    );
    assert!(
        ours.is_empty(),
        "systemd-analyze verify found problems in our units:\n{}",
        ours.join("\n")
    );
    for (name, needs) in [
        (
            "reachd.service",
            &[
                "Type=notify",
                "WatchdogSec=",
                "Restart=on-failure",
                "RemoveIPC=no",
                "LimitMEMLOCK=infinity",
            ][..],
        ),
        (
            "reach-rec.service",
            &["Type=notify", "RemoveIPC=no", "KillSignal=SIGTERM"][..],
        ),
        ("reach-sim.service", &["Type=notify", "RemoveIPC=no"][..]),
        (
            "reach-bridge.service",
            &["Type=notify", "RemoveIPC=no", "WatchdogSec="][..],
        ),
        (
            "reach-cam.service",
            &["Type=notify", "RemoveIPC=no", "WatchdogSec="][..],
        ),
        (
            "reach-ros.service",
            &["Type=notify", "RemoveIPC=no", "WatchdogSec="][..],
        ),
    ] {
        let text = std::fs::read_to_string(src.join(name)).unwrap();
        for n in needs {
            assert!(text.contains(n), "{name} lacks {n}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_iceoryx2_config_loads_and_matches_reach() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/iceoryx2.toml");
    let file = iceoryx2::prelude::FilePath::new(path.to_str().unwrap().as_bytes()).unwrap();
    let config =
        iceoryx2::config::Config::from_file(&file).expect("iceoryx2 reads deploy/iceoryx2.toml");
    let ps = &config.defaults.publish_subscribe;
    assert_eq!(ps.max_subscribers, reach_rt::ipc::MAX_SUBSCRIBERS);
    assert_eq!(ps.max_publishers, reach_rt::ipc::MAX_PUBLISHERS);
    assert_eq!(ps.max_nodes, reach_rt::ipc::MAX_NODES);
    assert_eq!(
        ps.subscriber_max_buffer_size,
        reach_rt::ipc::SUBSCRIBER_MAX_BUFFER
    );
    assert!(
        ps.enable_safe_overflow,
        "a slow recorder must never block reachd"
    );
}
