//! reach: the development launcher (architecture.md, "The launcher").
//!
//! `reach demo` starts reach-sim and reachd as child processes on a fresh
//! namespace, watches SimTruth and ServoStatus itself, stops the children
//! with SIGTERM at convergence or the time limit, prints a summary table and
//! writes `summary.json` into the run folder. Exit codes: 0 done, 2 bad
//! usage, 3 a child died or a port could not be created.

mod calibrate;
mod ctl;
mod plots;

use clap::{Parser, Subcommand};
use ipc_types::{ServoState, ServoStatus, SimTruth, service as leaf};
use nalgebra::Vector3;
use reach_core::control::ControllerKind;
use reach_core::servo::IntrinsicsMode;
use reach_launcher::daemon_config;
use reach_rt::control_loop::Trigger;
use reach_rt::ipc::service;
use reach_sim::metrics;
use reach_sim::scenario::Scenario;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Reach launcher: run the whole system.
#[derive(Debug, Parser)]
#[command(name = "reach", version)]
struct Args {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Run reach-sim and reachd on one scenario and summarise the run.
    Demo {
        /// `paper`, `workcell` or a scenario TOML file.
        #[arg(long, default_value = "paper")]
        scenario: String,
        /// quaternion, ibvs or ibvs-kf.
        #[arg(long, default_value = "quaternion")]
        controller: ControllerKind,
        /// How the daemon knows the intrinsics: known, paper or ekf.
        #[arg(long, default_value = "known")]
        intrinsics: IntrinsicsMode,
        /// Noise seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Run folder (default runs/<scenario>-<controller>-<time>/).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Wall-clock mode instead of lockstep.
        #[arg(long)]
        realtime: bool,
        /// What wakes reachd's loop (default: `timer` in realtime, `sample`
        /// in lockstep, where the sensor sets the pace).
        #[arg(long)]
        trigger: Option<Trigger>,
        /// Where reachd's stripe comes from: `peaks` (reach-sim's), `shm`
        /// (reach-sim renders camera frames, reach-cam extracts the
        /// profiles) or `gige` (the frames through a GigE Vision device on
        /// 127.0.0.1; real time; reach-sim and reach-cam built with
        /// `--features gige`).
        #[arg(long, value_enum, default_value = "peaks")]
        camera: CameraPath,
        /// The daemon's rig geometry (sheets, intrinsics, hand–eye):
        /// `nominal` (the scenario's, as a user wrote them down; the default
        /// when the scenario has `[rig.truth]` offsets), `true` (the
        /// emulator's own: the reference run) or a `calibration.toml`.
        #[arg(long)]
        calibration: Option<String>,
    },
    /// Print the reachd config for a scenario (the goal taught at its goal
    /// pose, its sheets, gains and limits) as TOML.
    Config {
        /// `paper`, `workcell`, `random` or a scenario TOML file.
        #[arg(long, default_value = "workcell")]
        scenario: String,
        /// quaternion, ibvs or ibvs-kf.
        #[arg(long, default_value = "quaternion")]
        controller: ControllerKind,
        /// known, paper or ekf.
        #[arg(long, default_value = "known")]
        intrinsics: IntrinsicsMode,
        /// Seed (with `--scenario random`, the case).
        #[arg(long)]
        seed: Option<u64>,
        /// Namespace written into the config.
        #[arg(long, default_value = ipc_types::DEFAULT_NAMESPACE)]
        namespace: String,
    },
    /// Ask a running reachd: status, arm, teach, disarm (over `{ns}/control`,
    /// or through a cell's reach-bridge with --remote).
    Ctl {
        #[command(subcommand)]
        action: ctl::Action,
        /// Namespace of the daemon (default: $REACH_NAMESPACE or `reach`).
        #[arg(long, global = true, conflicts_with = "remote")]
        namespace: Option<String>,
        /// Through Zenoh: an endpoint of the cell's bridge (or of a router), e.g. tcp/10.0.0.5:7447.
        #[arg(long, global = true, requires = "cell")]
        remote: Option<String>,
        /// The cell's name (its bridge.toml `cell`), with --remote.
        #[arg(long, global = true, requires = "remote")]
        cell: Option<String>,
        /// A Zenoh JSON5 config read first (TLS, user/password), with --remote.
        #[arg(long, global = true, requires = "remote")]
        zenoh_config: Option<PathBuf>,
        /// Print the answer as JSON.
        #[arg(long, global = true)]
        json: bool,
        /// How long to wait for each answer, seconds (default 2; 5 with --remote).
        #[arg(
            long,
            global = true,
            value_name = "SECONDS",
            allow_negative_numbers = true
        )]
        timeout: Option<f64>,
    },
    /// Calibrate the rig (light sheets, hand–eye, intrinsics): move the head
    /// over a flat surface through designed poses and solve; writes
    /// OUT/calibration.toml (only when every rig parameter is determined)
    /// and OUT/report.json. Exit 5: not calibrated (the report says why).
    Calibrate {
        /// Run the emulated cell of this scenario (`workcell`, `random`, a file).
        #[arg(long, conflicts_with = "live", required_unless_present = "live")]
        scenario: Option<String>,
        /// The case (`--scenario random`) or the noise seed.
        #[arg(long)]
        seed: Option<u64>,
        /// Drive the running reachd of a real cell instead.
        #[arg(long)]
        live: bool,
        /// Namespace of the running reachd (--live).
        #[arg(long, requires = "live")]
        namespace: Option<String>,
        /// reachd's config (--live): the nominal rig (default: reachd's search order).
        #[arg(long, requires = "live")]
        config: Option<PathBuf>,
        /// The camera's image, WIDTHxHEIGHT pixels (--live; the emulated
        /// cell's comes from its scenario): the stripes the design plans
        /// are kept inside it.
        #[arg(long, requires = "live", default_value = "640x480")]
        image: String,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// Designed poses to visit.
        #[arg(long, default_value_t = 24)]
        poses: usize,
        /// Samples taken at each pose.
        #[arg(long, default_value_t = 20)]
        hold_samples: usize,
    },
    /// Replay a recording through the servo and compare every command bit for bit.
    Replay {
        /// The recording (`run.mcap` of a demo).
        file: PathBuf,
    },
}

fn fail(code: u8, msg: &str) -> ExitCode {
    eprintln!("reach: {msg}");
    ExitCode::from(code)
}

fn main() -> ExitCode {
    let args = match reach_rt::cli::parse_args::<Args>() {
        Ok(a) => a,
        Err(code) => return code,
    };
    let (scenario, controller, intrinsics, seed, out, realtime, trigger, camera, calibration) =
        match args.command {
            Cmd::Demo {
                scenario,
                controller,
                intrinsics,
                seed,
                out,
                realtime,
                trigger,
                camera,
                calibration,
            } => (
                scenario,
                controller,
                intrinsics,
                seed,
                out,
                realtime,
                trigger,
                camera,
                calibration,
            ),
            Cmd::Replay { file } => return replay(&file),
            Cmd::Calibrate {
                scenario,
                seed,
                live: _,
                namespace,
                config,
                image,
                out,
                poses,
                hold_samples,
            } => {
                let image = match calibrate::parse_image(&image) {
                    Ok(i) => i,
                    Err(msg) => return fail(2, &msg),
                };
                let request = calibrate::Request {
                    scenario,
                    seed,
                    namespace,
                    config,
                    image,
                    out,
                    poses,
                    hold_samples,
                };
                return calibrate::run(&request).unwrap_or_else(|(code, msg)| fail(code, &msg));
            }
            Cmd::Ctl {
                action,
                namespace,
                remote,
                cell,
                zenoh_config,
                json,
                timeout,
            } => {
                let timeout = match timeout.map(Duration::try_from_secs_f64) {
                    None => None,
                    Some(Ok(t)) if !t.is_zero() => Some(t),
                    Some(_) => {
                        return fail(2, "--timeout: a positive number of seconds");
                    }
                };
                let target = match (remote, cell) {
                    (Some(endpoint), Some(cell)) => ctl::Target::Remote {
                        endpoint,
                        cell,
                        zenoh_config,
                    },
                    _ => ctl::Target::Local(reach_rt::ipc::resolve_namespace(
                        namespace.as_deref(),
                        ipc_types::DEFAULT_NAMESPACE,
                    )),
                };
                return ctl::run(&action, &target, json, timeout);
            }
            Cmd::Config {
                scenario,
                controller,
                intrinsics,
                seed,
                namespace,
            } => return print_config(&scenario, controller, intrinsics, seed, &namespace),
        };
    let run = DemoRun {
        out,
        realtime,
        trigger,
        camera,
        calibration,
    };
    match demo(&scenario, controller, intrinsics, seed, run) {
        Ok(code) => code,
        Err((code, msg)) => fail(code, &msg),
    }
}

/// `reach config`: the daemon config of a scenario, on stdout.
fn print_config(
    scenario: &str,
    controller: ControllerKind,
    intrinsics: IntrinsicsMode,
    seed: Option<u64>,
    namespace: &str,
) -> ExitCode {
    let config = Scenario::load(scenario, seed)
        .map_err(|e| e.to_string())
        .and_then(|s| {
            daemon_config::daemon_config(&s, controller, intrinsics, namespace)
                .map_err(|e| e.to_string())
        });
    match config {
        Ok(c) => {
            print!("{}", reach_rt::config::to_toml(&c));
            ExitCode::SUCCESS
        }
        Err(e) => fail(2, &e),
    }
}

/// `reach replay`: the replay reader lives in reach-rec; run it and pass its exit code on.
fn replay(file: &Path) -> ExitCode {
    let rec = match sibling("reach-rec") {
        Ok(p) => p,
        Err((code, msg)) => return fail(code, &msg),
    };
    match Command::new(rec).arg("replay").arg(file).status() {
        Ok(s) => ExitCode::from(s.code().and_then(|c| u8::try_from(c).ok()).unwrap_or(3)),
        Err(e) => fail(3, &format!("reach-rec: {e}")),
    }
}

/// Finds a sibling binary; under `cargo run` builds the missing ones first.
fn sibling(name: &str) -> Result<PathBuf, (u8, String)> {
    let exe = std::env::current_exe().map_err(|e| (3, format!("own path: {e}")))?;
    let dir = exe
        .parent()
        .ok_or((3, "own directory".to_string()))?
        .to_path_buf();
    let path = dir.join(name);
    if !path.exists()
        && let Some(cargo) = std::env::var_os("CARGO")
    {
        eprintln!("reach: building {name} (first run)...");
        let release = dir.ends_with("release");
        let mut cmd = Command::new(cargo);
        cmd.args([
            "build",
            "--bin",
            "reachd",
            "--bin",
            "reach-sim",
            "--bin",
            "reach-rec",
            "--bin",
            "reach-cam",
        ]);
        if release {
            cmd.arg("--release");
        }
        let ok = cmd.status().is_ok_and(|s| s.success());
        if !ok {
            return Err((3, format!("could not build {name}")));
        }
    }
    if path.exists() {
        Ok(path)
    } else {
        Err((
            3,
            format!("{} not found next to the launcher", path.display()),
        ))
    }
}

/// Starts a child as systemd would and returns once it says READY=1 (its
/// ports exist), so nothing it should see is published before it listens.
fn spawn(path: &Path, args: &[&str], log: &Path) -> Result<Child, (u8, String)> {
    let file = std::fs::File::create(log).map_err(|e| (3, format!("{}: {e}", log.display())))?;
    let name = path
        .file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
    let socket_path =
        std::env::temp_dir().join(format!("reach-{}-{name}.sock", std::process::id()));
    let socket = reach_rt::notify::ReadySocket::bind(&socket_path)
        .map_err(|e| (3, format!("notify socket {}: {e}", socket_path.display())))?;
    let mut child = Command::new(path)
        .args(args)
        .env("NOTIFY_SOCKET", socket.path())
        .stdout(Stdio::null())
        .stderr(file)
        .spawn()
        .map_err(|e| (3, format!("start {}: {e}", path.display())))?;
    if let Err(e) = socket.wait(&mut child, Duration::from_secs(60)) {
        let _ = terminate(&mut child);
        return Err((3, format!("{name} {e}; see {}", log.display())));
    }
    Ok(child)
}

fn terminate(child: &mut Child) -> Option<std::process::ExitStatus> {
    if let Ok(Some(s)) = child.try_wait() {
        return Some(s);
    }
    if let Ok(pid) = i32::try_from(child.id()) {
        let _ = rustix::process::kill_process(
            rustix::process::Pid::from_raw(pid)?,
            rustix::process::Signal::TERM,
        );
    }
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(5) {
        if let Ok(Some(s)) = child.try_wait() {
            return Some(s);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = child.kill();
    child.wait().ok()
}

/// Where a demo's stripe comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum CameraPath {
    /// reach-sim's peaks on `{ns}/stripe`.
    Peaks,
    /// Frames on `{ns}/frame`, extracted by reach-cam.
    Shm,
    /// Frames from a GigE Vision device, extracted by reach-cam.
    Gige,
}

/// How a demo runs (beside what it runs).
#[derive(Debug)]
struct DemoRun {
    out: Option<PathBuf>,
    realtime: bool,
    trigger: Option<Trigger>,
    camera: CameraPath,
    calibration: Option<String>,
}

/// The GigE Vision device's address in a demo: loopback only.
const DEMO_GIGE_ADDRESS: &str = "127.0.0.1";

/// reach-cam's config for a scenario's camera and head: its frame size and
/// format, one sheet per light sheet scanned across its line.
fn cam_config(scenario: &Scenario, source: &str) -> Result<String, (u8, String)> {
    use reach_cam::config::{CamConfig, SheetSettings};
    use reach_cam::extract::Scan;
    let sim = reach_sim::Simulator::new(scenario.clone()).map_err(|e| (2, e.to_string()))?;
    let sensor = scenario.camera.sensor.clone().unwrap_or_default();
    let mut c = CamConfig {
        source: source.into(),
        ..CamConfig::default()
    };
    c.camera.pixel_format.clone_from(&sensor.pixel_format);
    c.camera.bit_depth = sensor.bit_depth;
    c.camera.width = scenario.camera.image_size[0];
    c.camera.height = scenario.camera.image_size[1];
    c.camera.exposure_us = sensor.exposure_us;
    c.sheets = sim
        .world()
        .sheets
        .iter()
        .enumerate()
        .map(|(i, sheet)| SheetSettings {
            id: i as u32,
            scan: if sheet.scans_rows() {
                Scan::Rows
            } else {
                Scan::Columns
            },
        })
        .collect();
    c.validate()
        .map_err(|e| (2, format!("reach-cam for this scenario: {e}")))?;
    toml::to_string(&c).map_err(|e| (3, e.to_string()))
}

fn demo(
    name: &str,
    controller: ControllerKind,
    intrinsics: IntrinsicsMode,
    seed: u64,
    run: DemoRun,
) -> Result<ExitCode, (u8, String)> {
    let DemoRun {
        out,
        realtime,
        trigger,
        camera,
        calibration,
    } = run;
    // GigE Vision frames come at the device's own pace: real time.
    let realtime = realtime || camera == CameraPath::Gige;
    let scenario = Scenario::load(name, Some(seed)).map_err(|e| (2, e.to_string()))?;
    let servo = daemon_config::servo_config(&scenario, controller, intrinsics)
        .map_err(|e| (2, e.to_string()))?;
    let scenario_text = toml::to_string(&scenario).map_err(|e| (3, e.to_string()))?;
    let sim_bin = sibling("reach-sim")?;
    let stamp = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let dir = out.unwrap_or_else(|| {
        PathBuf::from(format!(
            "runs/{}-{}-{stamp}",
            scenario.name,
            controller.name()
        ))
    });
    std::fs::create_dir_all(&dir).map_err(|e| (3, format!("{}: {e}", dir.display())))?;
    let mut config = reach_rt::config::DaemonConfig::defaults();
    config.servo = servo;
    let geometry = match &calibration {
        Some(spec) => daemon_config::Geometry::parse(spec).map_err(|e| (2, e))?,
        None => daemon_config::Geometry::default_for(&scenario),
    };
    geometry
        .apply(&scenario, &mut config)
        .map_err(|e| (2, format!("--calibration: {e}")))?;
    if let Err(e) = reach_core::servo::Servo::new(&config.servo) {
        return Err((
            2,
            format!(
                "--calibration {}: {e}: the daemon's rig geometry cannot explain the goal \
                 taught at the goal pose (its sheets say no face shows those lines); \
                 calibrate the rig first (reach calibrate) or run --calibration true",
                geometry.name()
            ),
        ));
    }
    // Lockstep results do not depend on the loop rate or the trigger (the
    // servo uses sample time); by default lockstep wakes on each sample, so
    // long scenarios finish quickly, and realtime runs the fixed-rate timer.
    config.trigger = match trigger {
        Some(t) => t,
        None if realtime => Trigger::Timer,
        None => Trigger::Sample,
    };
    config.rate_hz = if realtime || config.trigger != Trigger::Timer {
        scenario.control.rate_hz
    } else {
        10_000.0
    };
    let ns = format!("demo{}x{stamp}", std::process::id());
    config.namespace.clone_from(&ns);
    // The daemon starts disarmed, as on a cell, and is armed below through
    // `{ns}/control` as an operator's `reach ctl arm` would.
    config.servo.start_armed = false;
    let config_path = dir.join("reachd.toml");
    std::fs::write(&config_path, reach_rt::config::to_toml(&config))
        .map_err(|e| (3, e.to_string()))?;
    let scenario_path = dir.join("scenario.toml");
    std::fs::write(&scenario_path, &scenario_text).map_err(|e| (3, e.to_string()))?;

    let cam_source = match camera {
        CameraPath::Peaks => None,
        CameraPath::Shm => Some("shm".to_string()),
        CameraPath::Gige => Some(format!("gige:{DEMO_GIGE_ADDRESS}")),
    };
    let cam_config_path = dir.join("cam.toml");
    let cam_bin = match &cam_source {
        Some(source) => {
            std::fs::write(&cam_config_path, cam_config(&scenario, source)?)
                .map_err(|e| (3, e.to_string()))?;
            Some(sibling("reach-cam")?)
        }
        None => None,
    };
    let reachd = sibling("reachd")?;
    let rec_bin = sibling("reach-rec")?;
    let mcap_path = dir.join("run.mcap");
    let mut rec_args = vec![
        "--out",
        mcap_path.to_str().unwrap_or_default(),
        "--namespace",
        &ns,
        "--scenario",
        scenario_path.to_str().unwrap_or_default(),
        "--daemon-config",
        config_path.to_str().unwrap_or_default(),
    ];
    if cam_bin.is_some() {
        // Images at the recorder's default rate, for people; replay from
        // frames wants every frame (`reach-rec --image-rate full`).
        rec_args.extend(["--cam-config", cam_config_path.to_str().unwrap_or_default()]);
    }
    let mut recorder = spawn(&rec_bin, &rec_args, &dir.join("reach-rec.log"))?;
    let node = reach_rt::ipc::node("reach-launcher").map_err(|e| (3, e.to_string()))?;
    let truth_sub = service::<SimTruth>(&node, &ns, leaf::TRUTH)
        .map_err(|e| (3, e.to_string()))?
        .subscriber_builder()
        .buffer_size(128)
        .create()
        .map_err(|e| (3, format!("{e:?}")))?;
    let status_sub = service::<ServoStatus>(&node, &ns, leaf::STATUS)
        .map_err(|e| (3, e.to_string()))?
        .subscriber_builder()
        .buffer_size(128)
        .create()
        .map_err(|e| (3, format!("{e:?}")))?;

    let stop = Arc::new(AtomicBool::new(false));
    let _ = signal_hook::flag::register(signal_hook::consts::SIGINT, Arc::clone(&stop));
    let _ = signal_hook::flag::register(signal_hook::consts::SIGTERM, Arc::clone(&stop));
    let wall = Instant::now();
    // A child that does not come up takes those already started with it.
    let mut daemon = spawn(
        &reachd,
        &["--config", config_path.to_str().unwrap_or_default()],
        &dir.join("reachd.log"),
    )
    .inspect_err(|_| {
        let _ = terminate(&mut recorder);
    })?;
    let scenario_arg = scenario_path.to_str().unwrap_or_default().to_string();
    let mut sim_args = vec![
        "--scenario",
        scenario_arg.as_str(),
        "--namespace",
        ns.as_str(),
    ];
    if realtime {
        sim_args.push("--realtime");
    }
    match camera {
        CameraPath::Peaks => {}
        CameraPath::Shm => sim_args.extend(["--camera", "shm"]),
        CameraPath::Gige => {
            sim_args.extend(["--camera", "gige", "--gige-address", DEMO_GIGE_ADDRESS]);
        }
    }
    let cam_args = [
        "--config",
        cam_config_path.to_str().unwrap_or_default(),
        "--namespace",
        ns.as_str(),
    ];
    // Frames in shared memory: reach-cam subscribes first, so it has
    // reach-sim's first frame; GigE: the device must be up before
    // reach-cam opens it (below, after reach-sim is ready).
    let mut cam = match (&cam_bin, camera) {
        (Some(bin), CameraPath::Shm) => Some(spawn(bin, &cam_args, &dir.join("reach-cam.log"))?),
        _ => None,
    };
    // Connected before reach-sim starts: once it is ready it runs, and the
    // loop below must be draining the truth by then (a subscriber holds 128
    // samples; a connect that takes long under load would lose the first).
    let control =
        reach_launcher::control::ControlClient::connect(&ns).map_err(|e| (3, e.to_string()))?;
    let mut sim = spawn(&sim_bin, &sim_args, &dir.join("reach-sim.log")).inspect_err(|_| {
        let _ = terminate(&mut daemon);
        let _ = terminate(&mut recorder);
    })?;
    if let (Some(bin), CameraPath::Gige) = (&cam_bin, camera) {
        cam = Some(spawn(bin, &cam_args, &dir.join("reach-cam.log"))?);
    }
    let mut armed = false;

    let (mut truth, mut status) = (Vec::new(), Vec::new());
    // Stop once the ground truth has stayed inside the tolerance for the
    // settle time (method.md §8: 5/λ_t), so the final error is the settled one.
    let limits = reach_launcher::lockstep::Limits::for_scenario(&scenario);
    let criteria = limits.criteria(&scenario);
    let settle_ns = (limits.settle_s * 1e9) as u64;
    let mut inside_since: Option<u64> = None;
    let mut servoing = false;
    let mut not_identifiable = false;
    let mut died = None;
    loop {
        let mut any = false;
        while let Ok(Some(t)) = truth_sub.receive() {
            let t = *t.payload();
            let tau0 = truth.first().map_or(t.tau, |f: &SimTruth| f.tau);
            if servoing && metrics::inside(&t, tau0, &criteria.tolerance) {
                inside_since.get_or_insert(t.header.sim_time_ns);
            } else {
                inside_since = None;
            }
            truth.push(t);
            any = true;
        }
        while let Ok(Some(s)) = status_sub.receive() {
            let s = *s.payload();
            servoing |= matches!(
                ServoState::from_u32(s.state),
                ServoState::Servoing | ServoState::Converged
            );
            not_identifiable |= ServoState::from_u32(s.state) == ServoState::NotIdentifiable;
            status.push(s);
            any = true;
        }
        if not_identifiable {
            // The daemon holds with zero twist and says why; nothing to wait for.
            break;
        }
        let sim_now = truth.last().map_or(0, |t| t.header.sim_time_ns);
        // A moving object is tracked to the scenario's end (reach-sim
        // stops there): holding it is the task.
        let settled = scenario.object.motion.is_none()
            && inside_since.is_some_and(|c| sim_now.saturating_sub(c) > settle_ns);
        if settled || stop.load(Ordering::Acquire) {
            break;
        }
        if !armed {
            // Refused with "no sensor" until reachd has its first sample.
            match control.request(
                &reach_launcher::control::ControlClient::arm(None),
                Duration::from_secs(5),
            ) {
                Ok(r) if r.accepted == 1 => armed = true,
                Ok(r) if r.refusal == ipc_types::refusal::NO_SENSOR => {}
                Ok(r) => {
                    died = Some(format!(
                        "reachd refused to arm: {}",
                        ipc_types::refusal::text(r.refusal)
                    ));
                    break;
                }
                Err(e) => {
                    died = Some(e.to_string());
                    break;
                }
            }
        }
        if let Ok(Some(s)) = sim.try_wait() {
            if !s.success() {
                died = Some(format!("reach-sim exited with {s}"));
            }
            break;
        }
        if let Ok(Some(s)) = daemon.try_wait() {
            died = Some(format!("reachd exited with {s}"));
            break;
        }
        if let Ok(Some(s)) = recorder.try_wait() {
            died = Some(format!("reach-rec exited with {s}"));
            break;
        }
        if let Some(Ok(Some(s))) = cam.as_mut().map(Child::try_wait) {
            died = Some(format!("reach-cam exited with {s}"));
            break;
        }
        if !any {
            std::thread::sleep(Duration::from_micros(200));
        }
    }
    let _ = terminate(&mut sim);
    let cam_exit = cam.as_mut().and_then(terminate);
    let daemon_exit = terminate(&mut daemon);
    // What the children published while stopping belongs to the run too.
    while let Ok(Some(t)) = truth_sub.receive() {
        truth.push(*t.payload());
    }
    while let Ok(Some(s)) = status_sub.receive() {
        status.push(*s.payload());
    }
    // The recorder goes last so it sees the daemon's final halt.
    std::thread::sleep(Duration::from_millis(200));
    let recorder_exit = terminate(&mut recorder);
    if died.is_none() && !recorder_exit.is_some_and(|s| s.success()) {
        died = Some(format!("reach-rec stopped with {recorder_exit:?}"));
    }
    if died.is_none() && cam.is_some() && !cam_exit.is_some_and(|s| s.success()) {
        died = Some(format!("reach-cam stopped with {cam_exit:?}"));
    }
    if died.is_none() && !daemon_exit.is_some_and(|s| s.success()) {
        died = Some(format!("reachd stopped with {daemon_exit:?}"));
    }
    let mut summary = summarise(
        &scenario,
        controller,
        seed,
        &truth,
        &status,
        wall.elapsed().as_secs_f64(),
        &dir,
    );
    summary["mcap"] = serde_json::Value::String(mcap_path.display().to_string());
    summary["trigger"] = serde_json::Value::String(config.trigger.name().to_string());
    if !realtime {
        // A lockstep loop waits for the simulator by design: a late tick is
        // not a real-time deadline miss, so it is not reported as one.
        let overruns = summary
            .as_object_mut()
            .and_then(|m| m.remove("deadline_misses"))
            .unwrap_or_default();
        summary["loop_overruns_not_realtime"] = overruns;
    }
    summary["intrinsics"] = serde_json::Value::String(intrinsics.name().to_string());
    summary["calibration"] = serde_json::Value::String(geometry.name().to_string());
    if intrinsics != IntrinsicsMode::Known
        && let Some(last) = status.last()
    {
        let worst = last
            .intrinsics
            .iter()
            .zip(scenario.camera.intrinsics)
            .map(|(e, t)| ((e - t) / t).abs())
            .fold(0.0, f64::max);
        let bound: Vec<f64> = last
            .intrinsics
            .iter()
            .zip(last.intrinsics_std)
            .map(|(e, s)| s / e.abs().max(1e-12))
            .collect();
        // Any NotIdentifiable status counts: the demo stops on it, and what
        // follows (the shutdown) is not the verdict.
        let identified = !not_identifiable;
        summary["intrinsics_final"] = serde_json::json!({
            "estimate": last.intrinsics,
            "std": last.intrinsics_std,
            "bound_relative": bound,
            "identified": identified,
            "truth": scenario.camera.intrinsics,
            "worst_relative_error": worst,
        });
        if !identified {
            eprintln!(
                "reach: the intrinsics are not identifiable from the motion this rig allows: \
                 the Cramér–Rao bound reached {:.3} % (worst intrinsic), above the tolerance; \
                 reachd holds with zero twist (state NotIdentifiable)",
                100.0 * bound.iter().fold(0.0_f64, |m, b| m.max(*b))
            );
        }
    }
    let mut plot_files = match plots::write_all(&dir, &truth, &status) {
        Ok(files) => files,
        Err(e) => {
            eprintln!("reach: plots not written: {e}");
            Vec::new()
        }
    };
    if scenario.object.motion.is_some() {
        let (moving, plain) = moving_summary(&scenario, controller, intrinsics, &truth);
        match plots::write_tracking(&dir, &truth, &plain, scenario.goal.distance_m) {
            Ok(f) => plot_files.push(f),
            Err(e) => eprintln!("reach: tracking plot not written: {e}"),
        }
        summary["moving"] = moving;
    }
    if !plot_files.is_empty() {
        summary["plots"] = serde_json::json!(
            plot_files
                .iter()
                .map(|f| f.display().to_string())
                .collect::<Vec<_>>()
        );
    }
    let text = serde_json::to_string_pretty(&summary).unwrap_or_default();
    std::fs::write(dir.join("summary.json"), &text).map_err(|e| (3, e.to_string()))?;
    print_table(&summary);
    if let Some(why) = died {
        return Err((3, format!("{why}; logs in {}", dir.display())));
    }
    Ok(ExitCode::SUCCESS)
}

/// A moving object's verdict (docs/moving.md, "Metrics"), by the truth:
/// the tracking errors over the run's last 2 s, beside the same scenario
/// under the plain law (no feed-forward, no centring) in the lockstep loop,
/// with the lag nᵀV/λ_t that law is expected to show. Returns the summary's
/// `moving` block and the plain law's truth (for the plot).
fn moving_summary(
    scenario: &Scenario,
    controller: ControllerKind,
    intrinsics: IntrinsicsMode,
    truth: &[SimTruth],
) -> (serde_json::Value, Vec<SimTruth>) {
    let n_goal = Vector3::from(scenario.goal.normal_in_goal).normalize();
    let window = |t: &[SimTruth]| {
        t.last()
            .map_or(0.0, |l| l.header.sim_time_ns as f64 * 1e-9 - 2.0)
    };
    let tracked = metrics::tracking_error(truth, scenario.goal.distance_m, &n_goal, window(truth));
    let mut plain_truth = Vec::new();
    let plain = daemon_config::servo_config(scenario, controller, intrinsics).map(|mut cfg| {
        cfg.motion.feedforward = false;
        cfg.goal.centre_on_face = false;
        let limits = reach_launcher::lockstep::Limits {
            time_limit_s: scenario.duration_s,
            ..reach_launcher::lockstep::Limits::for_scenario(scenario)
        };
        reach_launcher::lockstep::run_observed(scenario, &cfg, &limits, false, false, |s| {
            plain_truth.push(*s.truth);
        })
    });
    let plain_eval = match plain {
        Ok(Ok(e)) => serde_json::json!(e),
        Ok(Err(e)) => serde_json::json!({ "error": e.to_string() }),
        Err(e) => serde_json::json!({ "error": e.to_string() }),
    };
    // The plain law's steady lag: the face's velocity along its normal
    // (world frame) over λ_t, at the end of the run.
    let lag = truth.last().map_or(f64::NAN, |t| {
        let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            t.camera_in_world.orientation_wxyz[0],
            t.camera_in_world.orientation_wxyz[1],
            t.camera_in_world.orientation_wxyz[2],
            t.camera_in_world.orientation_wxyz[3],
        ));
        let n_w = q * Vector3::from(t.normal_in_camera);
        n_w.dot(&Vector3::from(t.object_velocity.linear_m_s))
            / scenario.control.gains.translation_per_s
    });
    let plain_error = metrics::tracking_error(
        &plain_truth,
        scenario.goal.distance_m,
        &n_goal,
        window(&plain_truth),
    );
    (
        serde_json::json!({
            "window": "the last 2 s of sim time",
            "tracked": tracked,
            "plain_law": plain_error,
            "plain_law_run": plain_eval,
            "plain_law_expected_lag_m": lag,
            "feedforward": scenario.control.feedforward,
            "centre_on_face": scenario.control.centre_on_face,
        }),
        plain_truth,
    )
}

fn summarise(
    scenario: &Scenario,
    controller: ControllerKind,
    seed: u64,
    truth: &[SimTruth],
    status: &[ServoStatus],
    wall_s: f64,
    dir: &Path,
) -> serde_json::Value {
    let Some(first) = truth.first() else {
        return serde_json::json!({ "scenario": scenario.name, "controller": controller.name(), "error": "no ground truth received" });
    };
    let last = truth.last().unwrap_or(first);
    // The servo phase (method.md §8) begins when the servo first servoes.
    let servo_start_ns = status
        .iter()
        .find(|s| {
            matches!(
                ServoState::from_u32(s.state),
                ServoState::Servoing | ServoState::Converged
            )
        })
        .map(|s| s.header.sim_time_ns);
    // When the operator's Arm took effect: the first status past Disarmed.
    let armed_at_s = status
        .iter()
        .find(|s| {
            !matches!(
                ServoState::from_u32(s.state),
                ServoState::Disarmed | ServoState::WaitingForSensor | ServoState::Starting
            )
        })
        .map(|s| s.header.sim_time_ns as f64 * 1e-9);
    let limits = reach_launcher::lockstep::Limits::for_scenario(scenario);
    let n_goal = Vector3::from(scenario.goal.normal_in_goal).normalize();
    // Judged from the ground truth; a stripe leaving the face is not seen
    // from here (the daemon's rejected_track_lost counts what it refused).
    let Some(eval) = metrics::evaluate(
        truth,
        servo_start_ns,
        None,
        &n_goal,
        &limits.criteria(scenario),
    ) else {
        return serde_json::json!({ "scenario": scenario.name, "controller": controller.name(), "error": "no ground truth received" });
    };
    let (path, final_error) = (eval.path, eval.final_error);
    let mut steps: Vec<f64> = status
        .iter()
        .filter(|s| s.timing.step_ns > 0)
        .map(|s| s.timing.step_ns as f64)
        .collect();
    steps.sort_unstable_by(f64::total_cmp);
    let counters = status.last().map(|s| s.counters).unwrap_or_default();
    // Ground-truth samples this launcher missed (its buffer overflowed): the
    // metrics above are exact only when this is 0.
    let truth_gaps: u64 = truth
        .windows(2)
        .map(|w| w[1].header.seq.saturating_sub(w[0].header.seq + 1))
        .sum::<u64>()
        + first.header.seq.saturating_sub(1);
    serde_json::json!({
        "scenario": scenario.name,
        "controller": controller.name(),
        "intrinsics": "known",
        "seed": seed,
        "converged": eval.convergence_time_s.is_some(),
        "success": eval.success,
        "failure": eval.failure,
        "convergence_time_s": eval.convergence_time_s,
        "armed_at_s": armed_at_s,
        "servo_phase_start_s": eval.servo_start_s,
        "tracking_error_m": path.mean_deviation_m,
        "straightness": path.straightness,
        "max_path_deviation_m": path.max_deviation_m,
        "final": {
            "at_s": eval.final_at_s,
            "tau": final_error.tau + 1.0,
            "theta_err_rad": final_error.theta_rad,
            "rho_err_px": final_error.rho_px,
            "normal_angle_err_rad": final_error.normal_angle_rad,
            "position_err_m": final_error.position_m,
            "orientation_err_rad": final_error.orientation_rad,
        },
        "sim_time_s": last.header.sim_time_ns as f64 * 1e-9,
        "truth_gaps": truth_gaps,
        "wall_time_s": wall_s,
        "ticks": counters.ticks,
        "deadline_misses": counters.deadline_misses,
        "rejected_samples": counters.rejected_samples(),
        "step_time_us": {
            "p50": metrics::percentile(&steps, 0.5) / 1e3,
            "p99": metrics::percentile(&steps, 0.99) / 1e3,
            "max": steps.last().map_or(0.0, |&m| m / 1e3),
        },
        "mcap": serde_json::Value::Null,
        "run_dir": dir.display().to_string(),
    })
}

fn print_table(s: &serde_json::Value) {
    let row = |k: &str, v: String| println!("  {k:<22} {v}");
    println!("reach demo summary");
    for key in [
        "scenario",
        "controller",
        "intrinsics",
        "seed",
        "success",
        "failure",
        "convergence_time_s",
        "tracking_error_m",
        "straightness",
    ] {
        row(key, s[key].to_string());
    }
    for key in [
        "at_s",
        "tau",
        "theta_err_rad",
        "rho_err_px",
        "normal_angle_err_rad",
        "position_err_m",
    ] {
        row(&format!("final.{key}"), s["final"][key].to_string());
    }
    for key in [
        "sim_time_s",
        "wall_time_s",
        "trigger",
        "ticks",
        "deadline_misses",
        "rejected_samples",
    ] {
        if !s[key].is_null() {
            row(key, s[key].to_string());
        }
    }
    row(
        "step_time_us p50/p99",
        format!(
            "{} / {}",
            s["step_time_us"]["p50"], s["step_time_us"]["p99"]
        ),
    );
    let k = &s["intrinsics_final"];
    if !k.is_null() {
        row("intrinsics.identified", k["identified"].to_string());
        row("intrinsics.estimate", k["estimate"].to_string());
        row("intrinsics.bound", k["bound_relative"].to_string());
        row(
            "intrinsics.worst_err",
            k["worst_relative_error"].to_string(),
        );
    }
    row("mcap", s["mcap"].to_string());
    row("run folder", s["run_dir"].to_string());
}
