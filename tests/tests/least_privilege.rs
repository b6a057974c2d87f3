//! Least privilege (issue 16). The units' exposure, measured with
//! `systemd-analyze security --offline=true`; and, without systemd as PID 1,
//! what can be applied here: the four binaries run as an unprivileged user
//! with the deployment's iceoryx2 config (its root directory owner-only),
//! the cell servoes and records, every syscall it makes passes the units'
//! `SystemCallFilter`, none of its files is open to other users, and a
//! process of another unprivileged user cannot open its services.

use reach_core::control::ControllerKind;
use reach_tests::{Child, daemon_config_file, scenario, unique_namespace};
use std::collections::BTreeSet;
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

fn deploy(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../deploy")
        .join(path)
}

fn has(program: &str) -> bool {
    Command::new(program).arg("--version").output().is_ok()
}

#[test]
fn every_unit_exposes_little() {
    if !has("systemd-analyze") {
        println!("SKIPPED: systemd-analyze is not installed (.ci/run installs it where it can)");
        return;
    }
    for (unit, target) in [
        ("reachd", 2.5),
        ("reach-sim", 2.5),
        ("reach-rec", 3.0),
        ("reach-bridge", 2.5),
        ("reach-cam", 2.5),
        ("reach-ros", 2.5),
    ] {
        let out = Command::new("systemd-analyze")
            .args(["security", "--offline=true"])
            .arg(deploy(&format!("systemd/{unit}.service")))
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        let level: f64 = text
            .lines()
            .find_map(|l| l.split_once("Overall exposure level for "))
            .and_then(|(_, rest)| rest.split_once(": "))
            .and_then(|(_, v)| v.split_whitespace().next())
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("no exposure level for {unit}: {text}"));
        println!("{unit}.service: exposure {level}");
        assert!(
            level <= target,
            "{unit}.service exposure {level} > {target}"
        );
    }
}

/// The syscalls a `SystemCallFilter` group allows, nested groups expanded
/// (each group asked of systemd-analyze once).
fn group(name: &str) -> BTreeSet<String> {
    thread_local! {
        static KNOWN: std::cell::RefCell<std::collections::HashMap<String, BTreeSet<String>>> =
            std::cell::RefCell::default();
    }
    if let Some(set) = KNOWN.with(|k| k.borrow().get(name).cloned()) {
        return set;
    }
    let set = expand(name);
    KNOWN.with(|k| k.borrow_mut().insert(name.to_string(), set.clone()));
    set
}

fn expand(name: &str) -> BTreeSet<String> {
    let out = Command::new("systemd-analyze")
        .args(["syscall-filter", name])
        .output()
        .unwrap();
    let mut set = BTreeSet::new();
    for line in String::from_utf8_lossy(&out.stdout).lines().skip(1) {
        let t = line.trim();
        if t.is_empty() || t.starts_with('#') {
            continue;
        }
        if t.starts_with('@') {
            set.extend(group(t));
        } else {
            set.insert(t.to_string());
        }
    }
    set
}

/// What a unit's `SystemCallFilter=` lines allow.
fn allowed(unit: &str) -> BTreeSet<String> {
    let text = std::fs::read_to_string(deploy(&format!("systemd/{unit}.service"))).unwrap();
    let mut allow = BTreeSet::new();
    let mut deny = BTreeSet::new();
    for line in text.lines() {
        let Some(value) = line.strip_prefix("SystemCallFilter=") else {
            continue;
        };
        let (target, value) = match value.strip_prefix('~') {
            Some(v) => (&mut deny, v),
            None => (&mut allow, value),
        };
        for item in value.split_whitespace() {
            if item.starts_with('@') {
                target.extend(group(item));
            } else {
                target.insert(item.to_string());
            }
        }
    }
    allow.difference(&deny).cloned().collect()
}

/// Syscall names from an `strace -c` summary.
fn traced(path: &Path) -> BTreeSet<String> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter(|l| {
            l.split_whitespace()
                .next()
                .is_some_and(|w| w.parse::<f64>().is_ok())
        })
        .filter_map(|l| l.split_whitespace().last().map(str::to_string))
        .filter(|s| s != "total")
        .collect()
}

/// A system user for the test (created if missing): its uid and gid.
fn ensure_user(name: &str) -> (u32, u32) {
    let _ = Command::new("useradd")
        .args([
            "--system",
            "--no-create-home",
            "--shell",
            "/usr/sbin/nologin",
            name,
        ])
        .output();
    let id = |flag: &str| -> u32 {
        let out = Command::new("id").args([flag, name]).output().unwrap();
        String::from_utf8_lossy(&out.stdout)
            .trim()
            .parse()
            .expect("user exists")
    };
    (id("-u"), id("-g"))
}

fn chown(path: &Path, (uid, gid): (u32, u32)) {
    let status = Command::new("chown")
        .arg(format!("{uid}:{gid}"))
        .arg(path)
        .status()
        .unwrap();
    assert!(status.success());
}

#[test]
fn the_cell_runs_as_its_own_user_and_no_other_user_reaches_it() {
    // SAFETY: geteuid has no preconditions.
    #[allow(unsafe_code)]
    let root = unsafe { libc::geteuid() } == 0;
    if !(root && has("setpriv") && has("strace") && has("systemd-analyze")) {
        println!(
            "SKIPPED: needs root (to create the test users), setpriv, strace and systemd-analyze"
        );
        return;
    }
    let cell = ensure_user("reachcell");
    let other = ensure_user("reachother");
    let ns = unique_namespace("lp");
    let dir = std::env::temp_dir().join(format!("reach-lp-{ns}"));
    let run = dir.join("run");
    let rec = dir.join("rec");
    for d in [&dir, &run, &rec] {
        std::fs::create_dir_all(d).unwrap();
    }
    // The deployment's layout: the iceoryx2 root owned by the cell, 0700.
    chown(&run, cell);
    chown(&rec, cell);
    std::fs::set_permissions(&run, std::fs::Permissions::from_mode(0o700)).unwrap();
    std::fs::set_permissions(&rec, std::fs::Permissions::from_mode(0o700)).unwrap();
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).unwrap();
    let prefix = format!("reachlp{}_", std::process::id());
    let config = std::fs::read_to_string(deploy("iceoryx2.toml"))
        .unwrap()
        .replace(
            "root-path = \"/run/reach/\"",
            &format!("root-path = \"{}/\"", run.display()),
        )
        .replace("prefix = \"reach_\"", &format!("prefix = \"{prefix}\""));
    assert!(config.contains(&prefix) && config.contains(run.to_str().unwrap()));
    let config_path = dir.join("iceoryx2.toml");
    std::fs::write(&config_path, config).unwrap();
    let daemon_cfg = daemon_config_file(
        &scenario("workcell"),
        ControllerKind::Quaternion,
        1000.0,
        &ns,
    );
    let env = [("REACH_ICEORYX2_CONFIG", config_path.to_str().unwrap())];
    let as_user = |(uid, gid): (u32, u32), trace: &Path| -> Vec<String> {
        vec![
            "strace".into(),
            "-f".into(),
            "-qq".into(),
            "-c".into(),
            "-o".into(),
            trace.display().to_string(),
            "setpriv".into(),
            format!("--reuid={uid}"),
            format!("--regid={gid}"),
            "--clear-groups".into(),
            "--no-new-privs".into(),
            "--".into(),
        ]
    };
    let units = ["reach-rec", "reachd", "reach-sim", "reach-bridge"];
    let traces = units.map(|n| dir.join(format!("{n}.strace")));
    let (w_rec, w_d, w_sim, w_bridge) = (
        as_user(cell, &traces[0]),
        as_user(cell, &traces[1]),
        as_user(cell, &traces[2]),
        as_user(cell, &traces[3]),
    );
    let mcap = rec.join("run.mcap");
    let mut recorder = Child::start_ready_wrapped(
        &refs(&w_rec),
        "reach-rec",
        &["--out", mcap.to_str().unwrap(), "--namespace", &ns],
        &env,
    );
    let mut daemon = Child::start_ready_wrapped(
        &refs(&w_d),
        "reachd",
        &["--config", daemon_cfg.to_str().unwrap(), "--namespace", &ns],
        &env,
    );
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .unwrap()
        .port();
    let bridge_cfg = dir.join("bridge.toml");
    std::fs::write(
        &bridge_cfg,
        format!(
            "cell = \"lp\"\nnamespace = \"{ns}\"\n[zenoh]\nlisten = [\"tcp/127.0.0.1:{port}\"]\n"
        ),
    )
    .unwrap();
    let mut bridge = Child::start_ready_wrapped(
        &refs(&w_bridge),
        "reach-bridge",
        &["--config", bridge_cfg.to_str().unwrap()],
        &env,
    );
    // Lockstep: reach-sim finishes only if reachd answered every sample.
    let mut sim = Child::start_ready_wrapped(
        &refs(&w_sim),
        "reach-sim",
        &[
            "--scenario",
            "workcell",
            "--namespace",
            &ns,
            "--duration",
            "2",
        ],
        &env,
    );
    let sim_exit = sim.wait_timeout(Duration::from_secs(120));
    // A remote operator asks the bridge, which asks reachd.
    let remote = Command::new(reach_tests::binary("reach"))
        .args([
            "ctl",
            "--remote",
            &format!("tcp/127.0.0.1:{port}"),
            "--cell",
            "lp",
        ])
        .args(["--json", "status"])
        .output()
        .unwrap();

    // Another unprivileged user, same config and namespace: refused.
    let intruder = |name: &str, args: &[&str]| {
        let uid = format!("--reuid={}", other.0);
        let gid = format!("--regid={}", other.1);
        let mut c = Child::start_wrapped(
            &[
                "setpriv",
                &uid,
                &gid,
                "--clear-groups",
                "--no-new-privs",
                "--",
            ],
            name,
            args,
            &env,
        );
        let exit = c
            .wait_timeout(Duration::from_secs(30))
            .expect("exits by itself");
        (exit, c.stderr())
    };
    let (d_exit, d_err) = intruder("reachd", &["--namespace", &ns]);
    let (s_exit, s_err) = intruder(
        "reach-sim",
        &[
            "--scenario",
            "workcell",
            "--namespace",
            &ns,
            "--duration",
            "0.5",
        ],
    );

    // Files of the running cell: the cell's own, closed to everyone else.
    let mut files: Vec<PathBuf> = walk(&run);
    files.extend(
        std::fs::read_dir("/dev/shm")
            .unwrap()
            .filter_map(Result::ok)
            .map(|e| e.path())
            .filter(|p| {
                p.file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with(&prefix))
            }),
    );
    let open_to_others: Vec<String> = files
        .iter()
        .filter_map(|p| std::fs::metadata(p).ok().map(|m| (p, m)))
        .filter(|(_, m)| m.uid() != cell.0 || m.mode() & 0o007 != 0)
        .map(|(p, m)| {
            format!(
                "{} uid {} mode {:o}",
                p.display(),
                m.uid(),
                m.mode() & 0o777
            )
        })
        .collect();

    // The binaries run under strace (their parent): signal them, not it.
    let signal_traced = |c: &Child| {
        let _ = Command::new("pkill")
            .args(["-TERM", "-P", &c.0.id().to_string()])
            .status();
    };
    signal_traced(&bridge);
    let b_stop = bridge.wait_timeout(Duration::from_secs(10));
    signal_traced(&daemon);
    let d_stop = daemon.wait_timeout(Duration::from_secs(10));
    signal_traced(&recorder);
    let r_stop = recorder.wait_timeout(Duration::from_secs(30));

    let exited_cleanly = |exit: Option<std::process::ExitStatus>, what: &str, stderr: String| {
        assert!(
            exit.is_some_and(|e| e.success()),
            "{what} {exit:?}: {stderr}"
        );
    };
    exited_cleanly(
        sim_exit,
        "the cell servoes as its own user: reach-sim",
        sim.stderr(),
    );
    exited_cleanly(d_stop, "reachd", daemon.stderr());
    assert!(
        remote.status.success(),
        "the bridge, as the cell's user, answers a remote status: {}",
        String::from_utf8_lossy(&remote.stderr)
    );
    exited_cleanly(b_stop, "reach-bridge", bridge.stderr());
    exited_cleanly(r_stop, "reach-rec", recorder.stderr());
    let bytes = std::fs::read(&mcap).unwrap();
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("a finished recording");
    let messages: u64 = summary.stats.map_or(0, |s| s.message_count);
    assert!(messages > 1000, "it records: {messages} messages");
    println!(
        "cell as uid {}: reach-sim finished its lockstep run, {messages} messages recorded, {} files all owner-only",
        cell.0,
        files.len()
    );
    assert!(
        files.len() > 5,
        "the cell's files are where the config says: {files:?}"
    );
    assert!(
        open_to_others.is_empty(),
        "open to others: {open_to_others:?}"
    );
    for (name, exit, err) in [("reachd", d_exit, d_err), ("reach-sim", s_exit, s_err)] {
        println!(
            "{name} as another user: {exit}: {}",
            err.lines().last().unwrap_or("")
        );
        assert_eq!(
            exit.code(),
            Some(3),
            "{name} of another user must fail: {err}"
        );
        assert!(
            err.to_lowercase().contains("permission") || err.contains("InsufficientPermissions"),
            "{name} of another user says why: {err}"
        );
    }
    // Every syscall the cell made passes its unit's filter.
    for (unit, trace) in units.iter().zip(&traces) {
        let used = traced(trace);
        assert!(
            used.len() > 10,
            "{unit}: strace saw {} syscalls",
            used.len()
        );
        // setpriv's own calls before exec are not the unit's.
        let setpriv_only = [
            "setresuid",
            "setresgid",
            "setgroups",
            "prctl",
            "capset",
            "execve",
        ];
        let allow = allowed(unit);
        let blocked: Vec<&String> = used
            .difference(&allow)
            .filter(|s| !setpriv_only.contains(&s.as_str()))
            .collect();
        println!(
            "{unit}: {} syscalls used, all allowed by its SystemCallFilter",
            used.len()
        );
        assert!(
            blocked.is_empty(),
            "{unit} uses syscalls its unit filters out: {blocked:?}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

fn refs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = vec![dir.to_path_buf()];
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.filter_map(Result::ok) {
            let p = e.path();
            if p.is_dir() {
                out.extend(walk(&p));
            } else {
                out.push(p);
            }
        }
    }
    out
}
