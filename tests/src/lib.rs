//! Shared harness of reach's integration tests: an in-process closed loop
//! (the simulator's renderer and robot, the servo core's `Servo::step`), and
//! helpers to start the real binaries on a private namespace.

use ipc_types::{RobotState, ServoState, SimTruth, StripeSample};
use nalgebra::Vector3;
use reach_core::control::ControllerKind;
use reach_core::servo::ServoConfig;
use reach_sim::Simulator;
use reach_sim::metrics::{self, PathMetrics, Tolerance};
use reach_sim::scenario::Scenario;

/// One tick of an in-process run.
#[derive(Debug, Clone, Copy)]
pub struct Tick {
    /// Sim time, s.
    pub time_s: f64,
    /// True τ.
    pub tau: f64,
    /// The servo's τ.
    pub tau_estimate: f64,
    /// True camera centre.
    pub position: Vector3<f64>,
    /// State after the step.
    pub state: ServoState,
    /// |v| commanded.
    pub speed: f64,
    /// True features minus goal, per sheet (θ, ρ).
    pub feature_error: [f64; 4],
    /// Why the sample was refused, if it was.
    pub rejection: Option<reach_core::servo::Rejection>,
}

/// A whole in-process run.
#[derive(Debug, Clone)]
pub struct Run {
    /// Every tick.
    pub ticks: Vec<Tick>,
    /// The start camera centre.
    pub start: Vector3<f64>,
    /// The goal camera centre.
    pub goal: Vector3<f64>,
    /// Samples the servo refused (counted from its outputs).
    pub rejected: u64,
    /// σ̂ at the end.
    pub final_intrinsics: [f64; 4],
    /// Its one-sigma.
    pub final_intrinsics_std: [f64; 4],
    /// σ̂ over time: (t, σ̂) every 100 ms.
    pub intrinsics_history: Vec<(f64, [f64; 4])>,
    /// The emulator's truth at every tick: what the run is graded by.
    pub truth: Vec<SimTruth>,
    /// The scenario's convergence tolerance (method.md §8).
    pub tolerance: Tolerance,
}

impl Run {
    /// Path metrics over the whole run, by the truth (method.md §8).
    #[must_use]
    pub fn path(&self) -> PathMetrics {
        metrics::path(&self.truth)
    }

    /// Largest distance of the camera centre from the straight path, metres.
    #[must_use]
    pub fn max_path_deviation(&self) -> f64 {
        self.path().max_deviation_m
    }

    /// Mean distance from the straight path over path length (method.md §8
    /// tracking error), over the servo phase.
    #[must_use]
    pub fn mean_path_deviation(&self) -> f64 {
        metrics::path(&self.truth[self.servo_start()..]).mean_deviation_m
    }

    /// The first tick at which the servo left Acquiring (or the first tick).
    #[must_use]
    pub fn servo_start(&self) -> usize {
        self.ticks
            .iter()
            .position(|t| matches!(t.state, ServoState::Servoing | ServoState::Converged))
            .unwrap_or(0)
    }

    /// First time (s) after which the truth stays within the scenario's
    /// tolerance until the end (method.md §8), or `None`.
    #[must_use]
    pub fn converged_at(&self) -> Option<f64> {
        metrics::converged_at(&self.truth, &self.tolerance).map(|ns| ns as f64 * 1e-9)
    }

    /// How much of the truth's initial τ error is left at the end,
    /// |τ_end − 1| / |τ_0 − 1| (τ* = 1 by the definition of τ): 1 for a
    /// controller that does nothing.
    #[must_use]
    pub fn tau_error_left(&self) -> f64 {
        (self.last().tau - 1.0).abs() / (self.ticks[0].tau - 1.0).abs()
    }

    /// As [`Self::tau_error_left`] for the worst of the truth's feature
    /// errors against their goals (θ in rad, ρ in px, each relative to its
    /// own start).
    #[must_use]
    pub fn feature_error_left(&self) -> f64 {
        (0..4)
            .map(|i| {
                let e0 = self.ticks[0].feature_error[i].abs();
                if e0 > 0.0 {
                    self.last().feature_error[i].abs() / e0
                } else {
                    0.0
                }
            })
            .fold(0.0, f64::max)
    }

    /// The last tick.
    #[must_use]
    pub fn last(&self) -> &Tick {
        self.ticks.last().expect("a run has ticks")
    }
}

/// First sim time (s) after which the truth stays within the scenario's
/// tolerance (method.md §8) until the end of `truth`.
#[must_use]
pub fn converged_by_truth(scenario: &Scenario, truth: &[SimTruth]) -> Option<f64> {
    let tolerance = Tolerance::with_features(
        scenario.control.tolerance_theta_rad,
        scenario.control.tolerance_rho_px,
    );
    metrics::converged_at(truth, &tolerance).map(|ns| ns as f64 * 1e-9)
}

/// Loads a bundled scenario.
#[must_use]
pub fn scenario(name: &str) -> Scenario {
    Scenario::from_toml(Scenario::bundled(name).expect("bundled scenario")).expect("valid scenario")
}

/// Runs scenario × controller in process for `duration_s` of sim time,
/// through the lockstep loop the comparison bench uses
/// (`reach_launcher::lockstep`), without stopping early.
#[must_use]
pub fn run_in_process(scenario: &Scenario, config: &ServoConfig, duration_s: f64) -> Run {
    let start = Simulator::new(scenario.clone())
        .expect("simulator")
        .robot()
        .position;
    let steps = (duration_s * scenario.control.rate_hz).round() as usize;
    let mut ticks = Vec::with_capacity(steps);
    let mut truths = Vec::with_capacity(steps);
    let mut intrinsics_history = Vec::new();
    let mut last_report = None;
    let mut rejected = 0;
    let limits = reach_launcher::lockstep::Limits {
        time_limit_s: duration_s,
        ..reach_launcher::lockstep::Limits::for_scenario(scenario)
    };
    reach_launcher::lockstep::run_observed(scenario, config, &limits, false, false, |s| {
        let (truth, out) = (s.truth, s.output);
        truths.push(*truth);
        let mut feature_error = [0.0; 4];
        for i in 0..4 {
            feature_error[i] = truth.features[i] - truth.features_goal[i];
        }
        let time_s = truth.header.sim_time_ns as f64 * 1e-9;
        ticks.push(Tick {
            time_s,
            tau: truth.tau,
            tau_estimate: out.report.tau,
            position: Vector3::from(truth.camera_in_world.position_m),
            state: out.state,
            speed: out.twist.v.norm(),
            feature_error,
            rejection: out.rejection,
        });
        rejected += u64::from(out.rejection.is_some());
        if s.k % 100 == 0 {
            intrinsics_history.push((time_s, out.report.intrinsics));
        }
        last_report = Some(out.report);
    })
    .expect("the run starts");
    let report = last_report.expect("a run has ticks");
    // The emulator's goal pose (where the scenario's goal features are seen).
    let goal = truths.first().map_or_else(Vector3::zeros, |t| {
        Vector3::from(t.goal_in_world.position_m)
    });
    Run {
        ticks,
        start,
        goal,
        rejected,
        final_intrinsics: report.intrinsics,
        final_intrinsics_std: report.intrinsics_std,
        intrinsics_history,
        truth: truths,
        tolerance: Tolerance::with_features(
            scenario.control.tolerance_theta_rad,
            scenario.control.tolerance_rho_px,
        ),
    }
}

/// The servo config of a bundled scenario with a controller.
#[must_use]
pub fn servo_config(scenario: &Scenario, controller: ControllerKind) -> ServoConfig {
    reach_launcher::daemon_config::servo_config(
        scenario,
        controller,
        reach_core::servo::IntrinsicsMode::Known,
    )
    .expect("servo config")
}

/// The config a `--print-config` run printed, parsed; panics with the
/// process's stderr if it did not succeed.
#[must_use]
pub fn printed_config(out: &std::process::Output) -> toml::Value {
    assert!(
        out.status.success(),
        "--print-config failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    toml::from_str(&String::from_utf8_lossy(&out.stdout)).expect("the printed config is TOML")
}

/// Path of a workspace binary next to the test executable (target/<profile>/).
#[must_use]
pub fn binary(name: &str) -> std::path::PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(std::path::Path::parent)
        .expect("target/<profile>");
    ensure_built(dir);
    let path = dir.join(name);
    assert!(
        path.exists(),
        "{} is not built: run the tests with `cargo test --workspace --release`",
        path.display()
    );
    path
}

/// Whether pkg-config finds Debian's libaravis-0.8 (libaravis-dev), which
/// the `gige` features of reach-cam and reach-sim link.
#[must_use]
pub fn aravis_available() -> bool {
    std::process::Command::new("pkg-config")
        .args(["--exists", "aravis-0.8"])
        .status()
        .is_ok_and(|s| s.success())
}

/// Whether the binaries under test were built with GigE Vision (reach-cam's
/// and reach-sim's `gige` features; see [`binary`]).
#[must_use]
pub fn gige_built() -> bool {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(std::path::Path::parent)
        .expect("target/<profile>");
    ensure_built(dir)
}

/// The binaries the process tests start, built once per test process with
/// the test's own profile, so `cargo test -p reach-tests` alone tests the
/// current sources. Built as `cargo build --workspace` builds them (the
/// features of the shipped binaries, not the tests' dev-dependency ones),
/// with reach-cam's and reach-sim's `gige` features where libaravis is
/// installed, the same for every test process. Returns whether those
/// features were built.
fn ensure_built(dir: &std::path::Path) -> bool {
    static BUILT: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *BUILT.get_or_init(|| {
        let gige = aravis_available();
        let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
        let mut cmd = std::process::Command::new(cargo);
        // Cargo gives this test process the package's CARGO_PKG_* and
        // CARGO_MANIFEST_DIR; passed on, build scripts that watch them (ring's
        // does) would rerun, and every binary would be rebuilt and relinked
        // here and again by the next plain `cargo build`.
        for (key, _) in std::env::vars_os() {
            let k = key.to_string_lossy();
            if k.starts_with("CARGO_PKG_")
                || k.starts_with("CARGO_MANIFEST_")
                || matches!(
                    k.as_ref(),
                    "CARGO_CRATE_NAME"
                        | "CARGO_BIN_NAME"
                        | "CARGO_PRIMARY_PACKAGE"
                        | "OUT_DIR"
                        | "CARGO_TARGET_TMPDIR"
                )
            {
                cmd.env_remove(&key);
            }
        }
        cmd.current_dir(env!("CARGO_MANIFEST_DIR")).args([
            "build",
            "--quiet",
            "--workspace",
            "--bins",
        ]);
        if dir.ends_with("release") {
            cmd.arg("--release");
        }
        if gige {
            cmd.args(["--features", "reach-cam/gige,reach-sim/gige"]);
        }
        match cmd.status() {
            Ok(s) if s.success() => gige,
            other => {
                eprintln!(
                    "building the binaries under test failed ({other:?}); using what is there"
                );
                false
            }
        }
    })
}

/// A namespace no other test run uses.
#[must_use]
pub fn unique_namespace(tag: &str) -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "t{}{}{}",
        std::process::id(),
        tag,
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// A child process killed when dropped (a watchdog for failed tests). Its
/// stderr goes to a file, so a chatty child never blocks on a full pipe.
#[derive(Debug)]
pub struct Child(pub std::process::Child, std::path::PathBuf);

/// A fresh path in the temp directory: `{stem}-{pid}-{n}.{ext}`.
pub fn temp_path(stem: &str, ext: &str) -> std::path::PathBuf {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    std::env::temp_dir().join(format!(
        "{stem}-{}-{}.{ext}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ))
}

impl Child {
    /// Starts `binary(name)` with `args`, stderr captured to a file in /tmp.
    #[must_use]
    pub fn start(name: &str, args: &[&str], env: &[(&str, &str)]) -> Self {
        Self::start_wrapped(&[], name, args, env)
    }

    /// As [`Self::start`], run through `wrapper` (e.g. `setpriv … --`,
    /// `strace … --`): the wrapper's program and arguments, then the binary.
    #[must_use]
    pub fn start_wrapped(
        wrapper: &[&str],
        name: &str,
        args: &[&str],
        env: &[(&str, &str)],
    ) -> Self {
        let log = temp_path(&format!("reach-test-{name}"), "log");
        let file = std::fs::File::create(&log).expect("log file");
        let mut cmd = match wrapper.split_first() {
            Some((program, rest)) => {
                let mut c = std::process::Command::new(program);
                c.args(rest).arg(binary(name));
                c
            }
            None => std::process::Command::new(binary(name)),
        };
        cmd.args(args)
            .stdout(std::process::Stdio::null())
            .stderr(file);
        for (k, v) in env {
            cmd.env(k, v);
        }
        Self(cmd.spawn().expect("spawn"), log)
    }

    /// Starts `binary(name)` as systemd would, with a notify socket, and
    /// returns once it has said READY=1 (its ports exist). Panics with its
    /// stderr if it exits first; 60 s is only a watchdog.
    #[must_use]
    pub fn start_ready(name: &str, args: &[&str], env: &[(&str, &str)]) -> Self {
        Self::start_ready_wrapped(&[], name, args, env)
    }

    /// As [`Self::start_ready`], through `wrapper` (see [`Self::start_wrapped`]);
    /// the notify socket is open to every user, for a wrapper that drops
    /// privileges.
    #[must_use]
    pub fn start_ready_wrapped(
        wrapper: &[&str],
        name: &str,
        args: &[&str],
        env: &[(&str, &str)],
    ) -> Self {
        let path = temp_path("reach-ready", "sock");
        let socket = reach_rt::notify::ReadySocket::bind(&path).expect("bind notify socket");
        socket.open_to_all().expect("notify socket mode");
        let socket_path = path.to_str().expect("utf-8 temp path").to_string();
        let mut all_env = env.to_vec();
        all_env.push(("NOTIFY_SOCKET", &socket_path));
        let mut child = Self::start_wrapped(wrapper, name, args, &all_env);
        if let Err(e) = socket.wait(&mut child.0, std::time::Duration::from_secs(60)) {
            panic!("{name} {e}: {}", child.stderr());
        }
        child
    }

    /// Sends a signal.
    pub fn signal(&self, signal: i32) {
        let pid = i32::try_from(self.0.id()).expect("pid");
        // SAFETY: kill(2) with a pid we own.
        #[allow(unsafe_code)]
        unsafe {
            libc::kill(pid, signal);
        }
    }

    /// Waits up to `timeout` for the exit; kills on timeout.
    pub fn wait_timeout(
        &mut self,
        timeout: std::time::Duration,
    ) -> Option<std::process::ExitStatus> {
        let start = std::time::Instant::now();
        loop {
            if let Ok(Some(status)) = self.0.try_wait() {
                return Some(status);
            }
            if start.elapsed() > timeout {
                let _ = self.0.kill();
                return None;
            }
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
    }

    /// Everything the child wrote to stderr so far.
    #[must_use]
    pub fn stderr(&mut self) -> String {
        std::fs::read_to_string(&self.1).unwrap_or_default()
    }
}

impl Drop for Child {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
        let _ = std::fs::remove_file(&self.1);
    }
}

/// A workcell reachd on `namespace` that starts disarmed (the shipped
/// default), started on READY=1.
#[must_use]
pub fn start_disarmed_daemon(namespace: &str) -> Child {
    let mut cfg = reach_rt::config::DaemonConfig::defaults();
    cfg.servo = servo_config(&scenario("workcell"), ControllerKind::Quaternion);
    cfg.servo.start_armed = false;
    let path = std::env::temp_dir().join(format!("reachd-{namespace}.toml"));
    std::fs::write(&path, reach_rt::config::to_toml(&cfg)).expect("write config");
    Child::start_ready(
        "reachd",
        &["--config", path.to_str().unwrap(), "--namespace", namespace],
        &[],
    )
}

/// reachd on `namespace` with the workcell's quaternion config at 1 kHz,
/// started on READY=1.
#[must_use]
pub fn start_workcell_daemon(namespace: &str) -> Child {
    let cfg = daemon_config_file(
        &scenario("workcell"),
        ControllerKind::Quaternion,
        1000.0,
        namespace,
    );
    Child::start_ready(
        "reachd",
        &["--config", cfg.to_str().unwrap(), "--namespace", namespace],
        &[],
    )
}

/// Starts reach-sim on the workcell scenario in realtime for `duration_s`
/// on `namespace`, with `extra` flags, on its READY=1.
#[must_use]
pub fn start_workcell_sim(namespace: &str, duration_s: &str, extra: &[&str]) -> Child {
    let mut args = vec![
        "--scenario",
        "workcell",
        "--namespace",
        namespace,
        "--realtime",
        "--duration",
        duration_s,
    ];
    args.extend_from_slice(extra);
    Child::start_ready("reach-sim", &args, &[])
}

/// Writes a reachd config for `scenario` with `controller` at `rate_hz` into a temp file.
#[must_use]
pub fn daemon_config_file(
    scenario: &Scenario,
    controller: ControllerKind,
    rate_hz: f64,
    tag: &str,
) -> std::path::PathBuf {
    let mut cfg = reach_rt::config::DaemonConfig::defaults();
    cfg.rate_hz = rate_hz;
    cfg.servo = servo_config(scenario, controller);
    let path = std::env::temp_dir().join(format!("reachd-{}-{tag}.toml", std::process::id()));
    std::fs::write(&path, toml_string(&cfg)).expect("write config");
    path
}

fn toml_string(cfg: &reach_rt::config::DaemonConfig) -> String {
    // The daemon's own serializer, as `reachd --print-config` uses it.
    reach_rt::config::to_toml(cfg)
}

impl Child {
    /// SIGTERM, then whether it exited with status 0 within 10 s.
    pub fn terminate_cleanly(&mut self) -> bool {
        self.signal(libc::SIGTERM);
        self.wait_timeout(std::time::Duration::from_secs(10))
            .is_some_and(|s| s.success())
    }
}

/// Publishes simulator frames on a namespace from inside a test, through
/// the emulator's own side of the lockstep protocol
/// ([`reach_ipc::lockstep::Lockstep`], which reach-sim runs): robot state,
/// then the stripe sample, then `{ns}/sample_ready`.
#[derive(Debug)]
pub struct Feeder {
    ports: reach_ipc::lockstep::Lockstep,
}

impl Feeder {
    /// Opens the emulator's ports under `namespace`.
    #[must_use]
    pub fn new(namespace: &str) -> Self {
        Self {
            ports: reach_ipc::lockstep::Lockstep::open("test-feeder", namespace)
                .expect("the emulator's ports"),
        }
    }

    /// Publishes the simulator's current frame, stamped now; returns its seq.
    pub fn publish(&self, sim: &mut Simulator) -> u64 {
        self.publish_with(sim, |_| {})
    }

    /// As [`Self::publish`], with the stripe sample edited before it is sent
    /// (fault injection).
    pub fn publish_with(&self, sim: &mut Simulator, edit: impl FnOnce(&mut StripeSample)) -> u64 {
        let now = reach_ipc::ipc::monotonic_ns();
        self.ports
            .publish(
                |sample, robot: &mut RobotState| {
                    sim.sample(now, sample);
                    edit(sample);
                    sim.robot_state(now, robot);
                },
                None,
            )
            .expect("publish a frame")
    }
}

/// A simulated sensor and robot on a thread of the test process, in
/// lockstep over real iceoryx2 ports as reach-sim runs it (the same
/// [`reach_ipc::lockstep::Lockstep`]): publish frame k, wait (woken by
/// `{ns}/command_ready`) for the command answering k, apply it, advance.
/// Stops on `stop` or when no answer comes within 10 s; returns the
/// simulator and the frames served.
#[must_use]
pub fn spawn_lockstep_feeder(
    namespace: &str,
    mut sim: Simulator,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> std::thread::JoinHandle<(Simulator, u64)> {
    use std::sync::atomic::Ordering;
    let namespace = namespace.to_string();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let handle = std::thread::spawn(move || {
        let ports = reach_ipc::lockstep::Lockstep::open("test-feeder", &namespace)
            .expect("the emulator's ports");
        ready_tx.send(()).unwrap();
        let mut frames = 0u64;
        while !stop.load(Ordering::Acquire) {
            let now = reach_ipc::ipc::monotonic_ns();
            frames += 1;
            let answer = ports
                .publish_and_wait(
                    |sample, robot: &mut RobotState| {
                        sim.sample(now, sample);
                        sim.robot_state(now, robot);
                    },
                    |waited| !stop.load(Ordering::Acquire) && waited.as_secs() < 10,
                )
                .expect("lockstep");
            let Some(answer) = answer else { break };
            sim.command(
                answer.twist_in_camera.linear_m_s,
                answer.twist_in_camera.angular_rad_s,
                answer.is_halt(),
                answer.header.seq,
            );
            sim.advance();
        }
        (sim, frames)
    });
    ready_rx.recv().expect("feeder started");
    handle
}

/// A subscriber to `{ns}/status` for a test process (with its node).
pub type StatusProbe = (
    iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    iceoryx2::port::subscriber::Subscriber<
        iceoryx2::prelude::ipc::Service,
        ipc_types::ServoStatus,
        (),
    >,
);

/// Subscribes to reachd's status on `namespace` (128 deep).
#[must_use]
pub fn status_probe(namespace: &str) -> StatusProbe {
    let node = reach_rt::ipc::node("test-probe").expect("node");
    let status = reach_rt::ipc::service::<ipc_types::ServoStatus>(
        &node,
        namespace,
        ipc_types::service::STATUS,
    )
    .unwrap()
    .subscriber_builder()
    .buffer_size(128)
    .create()
    .unwrap();
    (node, status)
}

/// The next status `daemon` publishes: its readiness. Fails the test (with
/// the daemon's stderr) when none comes within 30 s.
pub fn next_status(probe: &StatusProbe, daemon: &mut Child) -> ipc_types::ServoStatus {
    use iceoryx2::port::update_connections::UpdateConnections;
    let watchdog = std::time::Instant::now();
    loop {
        let _ = probe.1.update_connections();
        if let Ok(Some(s)) = probe.1.receive() {
            return *s.payload();
        }
        assert!(
            watchdog.elapsed() < std::time::Duration::from_secs(30),
            "hang guard: no status from reachd in 30 s: {}",
            daemon.stderr()
        );
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
}

mod probe {
    use iceoryx2::port::subscriber::Subscriber;
    use iceoryx2::port::update_connections::UpdateConnections;
    use iceoryx2::prelude::*;
    use ipc_types::{ServoStatus, SimTruth, TwistCommand, service as leaf};
    use reach_rt::ipc::service;
    use std::time::{Duration, Instant};

    /// A subscriber to `{ns}/truth`, `{ns}/status` and `{ns}/command`, as any
    /// other node on the namespace.
    #[derive(Debug)]
    pub struct Probe {
        _node: Node<ipc::Service>,
        /// `{ns}/truth`.
        pub truth: Subscriber<ipc::Service, SimTruth, ()>,
        /// `{ns}/status`.
        pub status: Subscriber<ipc::Service, ServoStatus, ()>,
        /// `{ns}/command`.
        pub command: Subscriber<ipc::Service, TwistCommand, ()>,
    }

    impl Probe {
        /// Subscribes to truth, status and command on `ns`.
        #[must_use]
        pub fn new(ns: &str) -> Self {
            let node = reach_rt::ipc::node("test-probe").expect("node");
            let truth = service::<SimTruth>(&node, ns, leaf::TRUTH)
                .unwrap()
                .subscriber_builder()
                .buffer_size(128)
                .create()
                .unwrap();
            let status = service::<ServoStatus>(&node, ns, leaf::STATUS)
                .unwrap()
                .subscriber_builder()
                .buffer_size(128)
                .create()
                .unwrap();
            let command = service::<TwistCommand>(&node, ns, leaf::COMMAND)
                .unwrap()
                .subscriber_builder()
                .buffer_size(128)
                .create()
                .unwrap();
            Self {
                _node: node,
                truth,
                status,
                command,
            }
        }

        /// Collects until `until` returns true or the timeout passes.
        pub fn collect(
            &self,
            timeout: Duration,
            mut until: impl FnMut(&[SimTruth], &[ServoStatus], &[(Instant, TwistCommand)]) -> bool,
        ) -> (
            Vec<SimTruth>,
            Vec<ServoStatus>,
            Vec<(Instant, TwistCommand)>,
        ) {
            let (mut t, mut s, mut c) = (Vec::new(), Vec::new(), Vec::new());
            let start = Instant::now();
            while start.elapsed() < timeout {
                let _ = self.truth.update_connections();
                let mut any = false;
                while let Ok(Some(x)) = self.truth.receive() {
                    t.push(*x.payload());
                    any = true;
                }
                while let Ok(Some(x)) = self.status.receive() {
                    s.push(*x.payload());
                    any = true;
                }
                while let Ok(Some(x)) = self.command.receive() {
                    c.push((Instant::now(), *x.payload()));
                    any = true;
                }
                if until(&t, &s, &c) {
                    break;
                }
                if !any {
                    std::thread::sleep(Duration::from_micros(200));
                }
            }
            (t, s, c)
        }
    }
}
pub use probe::Probe;

pub mod rules;

/// Copies the MCAP recording `src` to `dst`, metadata first, passing each
/// message through `edit`: it may change the message, or return `false` to
/// leave it out. Returns how many were left out. Tests make a recording's
/// altered twin with it.
pub fn rewrite_mcap(
    src: &[u8],
    dst: &std::path::Path,
    mut edit: impl FnMut(&mut mcap::Message<'_>) -> bool,
) -> usize {
    let options = enumset::enum_set!(mcap::read::Options::IgnoreEndMagic);
    let mut w =
        mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(dst).unwrap())).unwrap();
    for record in mcap::read::LinearReader::new_with_options(src, options)
        .unwrap()
        .flatten()
    {
        if let mcap::records::Record::Metadata(m) = record {
            w.write_metadata(&m).unwrap();
        }
    }
    let mut dropped = 0;
    for mut m in mcap::read::MessageStream::new_with_options(src, options)
        .unwrap()
        .flatten()
    {
        if edit(&mut m) {
            w.write(&m).unwrap();
        } else {
            dropped += 1;
        }
    }
    w.finish().unwrap();
    dropped
}
