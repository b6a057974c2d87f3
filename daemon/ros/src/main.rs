//! reach-ros: see the crate docs (lib.rs). Exit codes: 0 stopped by a
//! signal, 2 bad usage or config, 3 runtime failure (DDS, Zenoh or iceoryx2
//! refused, `{ns}/robot_state` already has a publisher).
//!
//! The translation (TF → `RobotState`, commands → twists, status, control
//! and Servo's services) is written once here, over four small traits that
//! each middleware implements: DDS (`backend_dds.rs`) and rmw_zenoh
//! (`backend_zenoh.rs`).

#[path = "backend_dds.rs"]
mod dds;
#[path = "backend_zenoh.rs"]
mod zenoh_rmw;

use anyhow::anyhow;
use clap::Parser;
use ipc_types::{ControlKind, RobotState, ServoState, ServoStatus, TwistCommand, service as leaf};
use reach_ipc::control::ControlClient;
use reach_ipc::ipc::{monotonic_ns, service};
use reach_ros::command::{Forwarder, Mount, Out};
use reach_ros::config::Middleware;
use reach_ros::config::RosConfig;
use reach_ros::counters::{Counters, Event};
use reach_ros::geometry::{Rigid, body_twist};
use reach_ros::msg::{
    self, ServoCommandTypeRequest, ServoCommandTypeResponse, SetBoolRequest, SetBoolResponse,
    TfMessage, TriggerResponse, TwistStamped,
};
use reach_ros::tf::{TfError, TfTree};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// reach-ros: reach on a ROS 2 cell (MoveIt Servo twists out, TF in).
#[derive(Debug, Parser)]
#[command(name = "reach-ros", version)]
struct Args {
    /// The config (default: $REACH_ROS_CONFIG, else /etc/reach/ros.toml, else built-in defaults).
    #[arg(long)]
    config: Option<PathBuf>,
    /// The iceoryx2 namespace (default: the config's, else $REACH_NAMESPACE).
    #[arg(long)]
    namespace: Option<String>,
    /// Print the effective config and exit.
    #[arg(long)]
    print_config: bool,
}

/// How long each thread waits for its input before it looks at `stop`.
const IDLE: Duration = Duration::from_millis(20);

/// reachd's status older than this is reported STALE.
const STATUS_STALE_NS: u64 = 1_000_000_000;

fn main() -> ExitCode {
    let args = match reach_ipc::cli::parse_args::<Args>() {
        Ok(a) => a,
        Err(code) => return code,
    };
    init_logging();
    let (mut config, source) = match RosConfig::load(args.config.as_deref()) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("reach-ros: {e}");
            return ExitCode::from(2);
        }
    };
    if args.namespace.is_some() || std::env::var_os("REACH_NAMESPACE").is_some() {
        config.namespace =
            reach_ipc::ipc::resolve_namespace(args.namespace.as_deref(), &config.namespace);
        if let Err(e) = config.validate() {
            eprintln!("reach-ros: --namespace: {e}");
            return ExitCode::from(2);
        }
    }
    if args.print_config {
        return match toml::to_string(&config) {
            Ok(t) => {
                print!("{t}");
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("reach-ros: {e}");
                ExitCode::from(3)
            }
        };
    }
    match run(&config) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!(
                "reach-ros ({}): {e:#}",
                source.map_or_else(|| "built-in defaults".into(), |p| p.display().to_string())
            );
            ExitCode::from(3)
        }
    }
}

/// reach's stderr logger, with RustDDS, ros2-client and Zenoh at `warn`
/// unless `REACH_LOG` says otherwise: at `info` they log every discovery
/// step.
fn init_logging() {
    reach_ipc::cli::init_logging_with("info,rustdds=warn,ros2_client=warn,zenoh=warn");
}

/// CLOCK_REALTIME now, ns: ROS time.
fn realtime_ns() -> i64 {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::Realtime);
    t.tv_sec * 1_000_000_000 + t.tv_nsec
}

/// What the threads share.
struct Shared {
    config: RosConfig,
    stop: AtomicBool,
    counters: Counters,
    tree: Mutex<TfTree>,
    /// seq of the last command sent to Servo (RobotState's
    /// `applied_command_seq`: the robot applies what Servo is given).
    last_sent_seq: AtomicU64,
}

/// `/reach/arm`, `/reach/disarm`, `/reach/teach`: the request each forwards.
const CONTROL_SERVICES: [(ControlKind, &str); 3] = [
    (ControlKind::Arm, "arm"),
    (ControlKind::Disarm, "disarm"),
    (ControlKind::Teach, "teach"),
];

/// How often a service request to Servo is sent again while its call waits.
const RESEND: Duration = Duration::from_millis(250);

/// What reach-ros publishes: the twists to MoveIt Servo and its status.
trait Outlet: Send + 'static {
    /// Publishes one twist.
    fn twist(&self, m: TwistStamped) -> Result<(), String>;
    /// Publishes `/reach/status` (nothing when `services.status` is off).
    fn status(&self, m: msg::DiagnosticStatus) -> Result<(), String>;
    /// Whether `/reach/status` is published.
    fn has_status(&self) -> bool;
}

/// `/tf` and `/tf_static` in.
trait TfInlet {
    /// Waits up to `timeout` for TF, then hands over every message received
    /// (an undecodable one as its error), with whether it came on
    /// `/tf_static`.
    fn next(
        &mut self,
        timeout: Duration,
        each: &mut dyn FnMut(Result<TfMessage, String>, bool),
    ) -> std::io::Result<()>;
}

/// The `std_srvs/Trigger` servers of [`CONTROL_SERVICES`].
trait TriggerServers: Send + 'static {
    /// What identifies a request to its answer.
    type Id;
    /// The next request, waiting up to `timeout` for one.
    fn next(&mut self, timeout: Duration) -> Option<(ControlKind, Self::Id)>;
    /// Answers a request.
    fn respond(&mut self, id: Self::Id, answer: TriggerResponse) -> Result<(), String>;
}

/// MoveIt Servo's two services (`servo.integration`). Each call sends its
/// request again every [`RESEND`] until it is answered or `timeout` passes.
trait ServoCalls: Send + 'static {
    /// `~/switch_command_type`.
    fn switch_command_type(
        &mut self,
        request: ServoCommandTypeRequest,
        timeout: Duration,
        stop: &AtomicBool,
    ) -> Result<ServoCommandTypeResponse, String>;
    /// `~/pause_servo`.
    fn pause_servo(
        &mut self,
        request: SetBoolRequest,
        timeout: Duration,
        stop: &AtomicBool,
    ) -> Result<SetBoolResponse, String>;
}

fn run(config: &RosConfig) -> anyhow::Result<()> {
    reach_ipc::ipc::setup_config()?;
    let shared = Arc::new(Shared {
        config: config.clone(),
        stop: AtomicBool::new(false),
        counters: Counters::default(),
        tree: Mutex::new(TfTree::new()),
        last_sent_seq: AtomicU64::new(0),
    });
    // A flag of its own for the signals: `Shared` is built before them.
    let signalled = Arc::new(AtomicBool::new(false));
    for s in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(s, Arc::clone(&signalled))?;
    }
    let name = node_name(config);
    match config.node.middleware {
        Middleware::Dds => {
            let d = dds::open(config)?;
            let result = serve(
                &shared, &signalled, &name, d.outlet, d.tf, d.servers, d.servo,
            );
            drop(d.node);
            result
        }
        Middleware::Zenoh => {
            let mut z = zenoh_rmw::open(config)?;
            let (outlet, tf, servers, servo) = (z.outlet(), z.tf(), z.servers(), z.servo());
            let result = serve(&shared, &signalled, &name, outlet, tf, servers, servo);
            z.close();
            result
        }
    }
}

/// The node's fully qualified name (`/reach`, `/cell1/reach`).
fn node_name(config: &RosConfig) -> String {
    let ns = config.node.ros_namespace.trim_end_matches('/');
    format!("{ns}/{}", config.node.name)
}

/// Runs the threads over one middleware's endpoints until a signal.
fn serve<O, T, S, C>(
    shared: &Arc<Shared>,
    signalled: &AtomicBool,
    name: &str,
    outlet: O,
    mut tf: T,
    mut servers: S,
    servo: Option<C>,
) -> anyhow::Result<()>
where
    O: Outlet,
    T: TfInlet,
    S: TriggerServers,
    C: ServoCalls,
{
    let (engaged_tx, engaged_rx) = std::sync::mpsc::channel::<Arming>();
    let servo_thread = match servo {
        Some(clients) => {
            let shared = Arc::clone(shared);
            Some(
                std::thread::Builder::new()
                    .name("ros-servo".into())
                    .spawn(move || servo_integration(&shared, clients, &engaged_rx))?,
            )
        }
        None => None,
    };
    let engaged_tx = servo_thread.as_ref().map(|_| engaged_tx);
    let disarmed_tx = engaged_tx.clone();

    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), String>>();
    let out = {
        let (shared, ready) = (Arc::clone(shared), ready_tx.clone());
        let name = name.to_string();
        std::thread::Builder::new()
            .name("ros-command".into())
            .spawn(move || {
                commands_out(&shared, &outlet, engaged_tx.as_ref(), &name, &ready);
            })?
    };
    let control = {
        let (shared, ready) = (Arc::clone(shared), ready_tx);
        let enabled = shared.config.services.control;
        std::thread::Builder::new()
            .name("ros-control".into())
            .spawn(move || {
                let _ = ready.send(Ok(()));
                if enabled {
                    serve_control(&shared, &mut servers, disarmed_tx.as_ref());
                }
            })?
    };
    let result = (|| {
        for _ in 0..2 {
            ready_rx
                .recv()
                .map_err(|_| anyhow!("a reach-ros thread died while starting"))?
                .map_err(|e| anyhow!(e))?;
        }
        tf_in(shared, signalled, &mut tf)
    })();
    shared.stop.store(true, Ordering::Release);
    let _ = out.join();
    let _ = control.join();
    if let Some(t) = servo_thread {
        let _ = t.join();
    }
    let snapshot = shared.counters.snapshot();
    tracing::info!(counters = ?snapshot, "reach-ros stopped");
    result
}

/// The main thread: TF in, `RobotState` out. Sends READY=1 once every port
/// exists.
fn tf_in(shared: &Shared, signalled: &AtomicBool, tf: &mut impl TfInlet) -> anyhow::Result<()> {
    let c = &shared.config;
    let _ = reach_ipc::ipc::cleanup_dead_nodes();
    let node = reach_ipc::ipc::node("reach-ros")?;
    let robot = service::<RobotState>(&node, &c.namespace, leaf::ROBOT_STATE)?
        .publisher_builder()
        .create()
        .map_err(|e| {
            anyhow!(
                "{}/robot_state publisher: {e:?}: another process (reach-sim with its own robot?) \
                 publishes the robot on this namespace",
                c.namespace
            )
        })?;
    let mut notifier = reach_ipc::notify::Notifier::ready("bridging ROS 2");
    tracing::info!(
        namespace = %c.namespace,
        domain = c.node.domain_id,
        middleware = ?c.node.middleware,
        twist = %c.topics.twist,
        base = %c.frames.base,
        camera = %c.frames.camera,
        "reach-ros up"
    );
    let max_age_ns = (c.timing.tf_max_age_s * 1e9) as i64;
    let mut seq = 0u64;
    let mut last: Option<(Rigid, i64)> = None;
    while !signalled.load(Ordering::Acquire) && !shared.stop.load(Ordering::Acquire) {
        notifier.tick();
        // Take everything, from both, before composing.
        let mut fresh = false;
        tf.next(IDLE, &mut |m, is_static| match m {
            Ok(m) => fresh |= store(shared, &m, is_static),
            Err(e) => shared.counters.count(Event::TfUndecodable, || {
                format!("a TF message could not be read: {e}")
            }),
        })?;
        if !fresh {
            continue;
        }
        let now_real = realtime_ns();
        let now_mono = monotonic_ns();
        let looked = shared
            .tree
            .lock()
            .map_err(|_| anyhow!("TF tree poisoned"))?
            .lookup(&c.frames.base, &c.frames.camera, now_real, max_age_ns);
        let l = match looked {
            Ok(l) => l,
            Err(e) => {
                let event = match e {
                    TfError::Stale { .. } => Event::TfStale,
                    TfError::Future { .. } => Event::TfFuture,
                    _ => Event::TfMissing,
                };
                shared.counters.count(event, || e.to_string());
                continue;
            }
        };
        let stamp_real = l.stamp_ns.unwrap_or(now_real);
        if last.is_some_and(|(_, s)| s >= stamp_real) {
            // Nothing newer on the path: never republish an old pose.
            continue;
        }
        let stamp_mono = now_mono as i64 - (now_real - stamp_real);
        let (v, w) = match last {
            Some((prev, prev_stamp)) if stamp_real - prev_stamp < max_age_ns => {
                body_twist(&prev, &l.transform, (stamp_real - prev_stamp) as f64 * 1e-9)
            }
            _ => ([0.0; 3], [0.0; 3]),
        };
        seq += 1;
        let stamp_mono = stamp_mono.max(0) as u64;
        let state = RobotState {
            header: ipc_types::Header::new(seq, stamp_mono, stamp_mono),
            camera_in_world: ipc_types::Pose {
                orientation_wxyz: l.transform.rotation_wxyz,
                position_m: l.transform.translation_m,
            },
            twist_in_camera: ipc_types::Twist {
                linear_m_s: v,
                angular_rad_s: w,
            },
            applied_command_seq: shared.last_sent_seq.load(Ordering::Relaxed),
        };
        match robot.send_copy(state) {
            Ok(_) => shared.counters.tick(Event::RobotState),
            Err(e) => shared
                .counters
                .count(Event::PublishFailed, || format!("robot_state: {e:?}")),
        }
        last = Some((l.transform, stamp_real));
    }
    notifier.stopping();
    Ok(())
}
/// Stores a TF message's transforms; whether any was taken. A dynamic
/// transform already older than the age limit, or stamped that far in the
/// future, never enters the tree.
fn store(shared: &Shared, m: &TfMessage, is_static: bool) -> bool {
    let max_age_ns = (shared.config.timing.tf_max_age_s * 1e9) as i64;
    let now_real = realtime_ns();
    let Ok(mut tree) = shared.tree.lock() else {
        return false;
    };
    let mut any = false;
    for t in &m.transforms {
        let age_ns = now_real - t.header.stamp.to_ns();
        if !is_static && age_ns > max_age_ns {
            shared.counters.count(Event::TfStale, || {
                format!(
                    "transform {} → {} is {:.1} ms old: refused",
                    t.header.frame_id,
                    t.child_frame_id,
                    age_ns as f64 * 1e-6
                )
            });
            continue;
        }
        if !is_static && -age_ns > max_age_ns {
            shared.counters.count(Event::TfFuture, || {
                format!(
                    "transform {} → {} is stamped {:.1} ms in the future (a clock jump?): refused",
                    t.header.frame_id,
                    t.child_frame_id,
                    -age_ns as f64 * 1e-6
                )
            });
            continue;
        }
        match tree.insert(t, is_static) {
            Ok(()) => any = true,
            Err(e) => {
                let event = match e {
                    TfError::Malformed { .. } => Event::TfMalformed,
                    TfError::Cycle { .. } => Event::TfCycle,
                    _ => Event::TfBadFrames,
                };
                shared.counters.count(event, || e.to_string());
            }
        }
    }
    any
}

/// The mount and the command frame, as the tree has them now.
fn mount(shared: &Shared, now_real: i64) -> Result<Mount, TfError> {
    let f = &shared.config.frames;
    let max_age_ns = (shared.config.timing.tf_max_age_s * 1e9) as i64;
    let tree = shared.tree.lock().map_err(|_| TfError::Missing {
        target: f.end_effector.clone(),
        frame: f.camera.clone(),
    })?;
    let camera_in_ee = tree
        .lookup(&f.end_effector, &f.camera, now_real, max_age_ns)?
        .transform;
    let ee_in_command = if f.command == f.end_effector {
        Rigid::IDENTITY
    } else {
        tree.lookup(&f.command, &f.end_effector, now_real, max_age_ns)?
            .transform
    };
    Ok(Mount {
        camera_in_ee,
        ee_in_command,
    })
}

/// The command thread: `{ns}/command` → TwistStamped, `{ns}/status` →
/// `/reach/status`. Woken by reachd's `command_ready` after each command.
fn commands_out(
    shared: &Shared,
    outlet: &impl Outlet,
    engaged_tx: Option<&std::sync::mpsc::Sender<Arming>>,
    node_name: &str,
    ready: &std::sync::mpsc::Sender<Result<(), String>>,
) {
    let c = &shared.config;
    let mut engaged: Option<bool> = None;
    let ports = (|| -> Result<_, reach_ipc::ipc::IpcError> {
        let node = reach_ipc::ipc::node("reach-ros-command")?;
        let buffer = reach_ipc::ipc::SUBSCRIBER_MAX_BUFFER;
        let command = service::<TwistCommand>(&node, &c.namespace, leaf::COMMAND)?
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(|e| reach_ipc::ipc::IpcError::new("command subscriber", e))?;
        let status = service::<ServoStatus>(&node, &c.namespace, leaf::STATUS)?
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(|e| reach_ipc::ipc::IpcError::new("status subscriber", e))?;
        let wake = reach_ipc::ipc::event_service(&node, &c.namespace, leaf::COMMAND_READY)?
            .listener_builder()
            .create()
            .map_err(|e| reach_ipc::ipc::IpcError::new("command_ready listener", e))?;
        Ok((node, command, status, wake))
    })();
    let (_node, command, status, wake) = match ports {
        Ok(p) => {
            let _ = ready.send(Ok(()));
            p
        }
        Err(e) => {
            let _ = ready.send(Err(e.to_string()));
            return;
        }
    };
    let max_age_ns = (c.timing.command_max_age_s * 1e9) as i64;
    let status_period_ns = (1e9 / c.timing.status_hz) as u64;
    let mut forwarder = Forwarder::new();
    let mut latest_status: Option<ServoStatus> = None;
    let mut next_status_ns = 0u64;
    while !shared.stop.load(Ordering::Acquire) {
        reach_ipc::ipc::wait_for_event(&wake, IDLE);
        while let Ok(Some(s)) = command.receive() {
            let cmd = *s.payload();
            let now_real = realtime_ns();
            let now_mono = monotonic_ns() as i64;
            let age_ns = now_mono - cmd.header.stamp_ns as i64;
            let out = forwarder.on_command(&cmd, age_ns, max_age_ns, || mount(shared, now_real));
            let (v, w, why) = match out {
                Out::Nothing(why) => {
                    if why != Event::HaltSent {
                        shared.counters.count(why, || describe(why, &cmd));
                    }
                    continue;
                }
                Out::Zero(why) => ([0.0; 3], [0.0; 3], Some(why)),
                Out::Twist(v, w) => (v, w, None),
            };
            // The stamp is the command's own, in ROS time: what Servo judges
            // its age by.
            let stamp = msg::Time::from_ns(now_real - age_ns.max(0));
            let message = TwistStamped {
                header: msg::Header {
                    stamp,
                    frame_id: c.frames.command.clone(),
                },
                twist: msg::Twist {
                    linear: v.into(),
                    angular: w.into(),
                },
            };
            match outlet.twist(message) {
                Ok(()) => {
                    shared
                        .last_sent_seq
                        .store(cmd.header.seq, Ordering::Relaxed);
                    match why {
                        None => shared.counters.tick(Event::TwistSent),
                        Some(Event::HaltSent) => shared.counters.tick(Event::HaltSent),
                        Some(other) => {
                            shared.counters.count(other, || describe(other, &cmd));
                            shared.counters.tick(Event::HaltSent);
                        }
                    }
                }
                Err(e) => shared
                    .counters
                    .count(Event::PublishFailed, || format!("{}: {e}", c.topics.twist)),
            }
        }
        while let Ok(Some(s)) = status.receive() {
            let st = *s.payload();
            // Servo's pause follows reachd's arming (servo.integration).
            if let Some(now_engaged) = servo_engaged(ServoState::from_u32(st.state)) {
                if let Some(tx) = engaged_tx
                    && engaged != Some(now_engaged)
                {
                    let _ = tx.send(Arming::Observed(now_engaged));
                }
                engaged = Some(now_engaged);
            }
            latest_status = Some(st);
        }
        let now = monotonic_ns();
        if outlet.has_status() && now >= next_status_ns {
            next_status_ns = now + status_period_ns;
            let fresh = latest_status
                .as_ref()
                .filter(|s| now.saturating_sub(s.header.stamp_ns) < STATUS_STALE_NS);
            let d = reach_ros::status::diagnostic(node_name, &c.namespace, fresh, &shared.counters);
            if let Err(e) = outlet.status(d) {
                shared
                    .counters
                    .count(Event::PublishFailed, || format!("{}: {e}", c.topics.status));
            }
        }
    }
    // Stopping: a last zero twist unless the arm was already told to halt.
    if !forwarder.halted() && shared.counters.get(Event::TwistSent) > 0 {
        let _ = outlet.twist(TwistStamped {
            header: msg::Header {
                stamp: msg::Time::from_ns(realtime_ns()),
                frame_id: c.frames.command.clone(),
            },
            twist: msg::Twist::default(),
        });
    }
}

/// What reachd's state says of its arming: armed in the states only an
/// armed servo reaches (Acquiring, Servoing, Converged, NotIdentifiable,
/// Unreachable),
/// disarmed in Disarmed, nothing in the others (Starting, WaitingForSensor,
/// Halted and Fault are reported armed or not). A halt or a fault keeps
/// Servo running: reach-ros sends a zero twist and Servo's own timeout
/// holds the arm.
fn servo_engaged(state: ServoState) -> Option<bool> {
    match state {
        ServoState::Acquiring
        | ServoState::Servoing
        | ServoState::Converged
        | ServoState::NotIdentifiable
        | ServoState::Unreachable => Some(true),
        ServoState::Disarmed => Some(false),
        _ => None,
    }
}

/// What the servo thread hears of reachd's arming.
enum Arming {
    /// reachd's status changed to a state that says armed (true) or
    /// disarmed (false).
    Observed(bool),
    /// reachd accepted a `/reach/disarm`.
    DisarmAccepted,
}
/// How long to wait before asking Servo again after a call failed.
const SERVO_RETRY: Duration = Duration::from_secs(1);

/// The `servo.integration` thread. Selects TWIST input with
/// `~/switch_command_type` at start, and keeps `~/pause_servo` in step with
/// reachd's arming: paused when reachd becomes Disarmed, resumed when it is
/// armed (and at reach-ros's start if reachd is already armed). A failed
/// call is counted, logged once, and made again a second later while it is
/// still wanted.
fn servo_integration(
    shared: &Shared,
    mut clients: impl ServoCalls,
    engaged_rx: &std::sync::mpsc::Receiver<Arming>,
) {
    let timeout = Duration::from_secs_f64(shared.config.timing.control_timeout_s);
    let servo = &shared.config.servo.node;
    let mut type_selected = false;
    let mut switch_retry = std::time::Instant::now();
    // What pause state reachd's arming wants, and what Servo last confirmed.
    let (mut want_paused, mut confirmed): (Option<bool>, Option<bool>) = (None, None);
    let mut first = true;
    let mut pause_retry = std::time::Instant::now();
    while !shared.stop.load(Ordering::Acquire) {
        if !type_selected && std::time::Instant::now() >= switch_retry {
            let request = ServoCommandTypeRequest {
                command_type: ServoCommandTypeRequest::TWIST,
            };
            let answer = clients
                .switch_command_type(request, timeout, &shared.stop)
                .and_then(|r| {
                    if r.success {
                        Ok(())
                    } else {
                        Err("Servo answered success: false".into())
                    }
                });
            type_selected = counted(shared, answer, &mut switch_retry, || {
                format!("{servo}/switch_command_type (TWIST)")
            });
            if type_selected {
                tracing::info!("{servo}/switch_command_type: TWIST selected");
            }
        }
        if let (Some(want), true) = (want_paused, std::time::Instant::now() >= pause_retry)
            && confirmed != Some(want)
        {
            let request = SetBoolRequest { data: want };
            let answer = clients
                .pause_servo(request, timeout, &shared.stop)
                .and_then(|r| {
                    if r.success {
                        tracing::info!(paused = want, message = %r.message, "{servo}/pause_servo");
                        Ok(())
                    } else {
                        Err(format!("Servo answered success: false ({})", r.message))
                    }
                });
            if counted(shared, answer, &mut pause_retry, || {
                format!("{servo}/pause_servo (data: {want})")
            }) {
                confirmed = Some(want);
            }
        }
        match engaged_rx.recv_timeout(IDLE * 5) {
            Ok(Arming::Observed(engaged)) => {
                // At the first status only an armed reachd changes anything:
                // reach-ros does not pause a Servo it found running.
                if !first || engaged {
                    want_paused = Some(!engaged);
                    pause_retry = std::time::Instant::now();
                }
                first = false;
            }
            Ok(Arming::DisarmAccepted) => {
                want_paused = Some(true);
                pause_retry = std::time::Instant::now();
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
        }
    }
}
/// Counts a call to Servo: a success, or a failure (logged once, naming
/// `what`) after which `retry` is a second away. Whether it succeeded.
fn counted(
    shared: &Shared,
    answer: Result<(), String>,
    retry: &mut std::time::Instant,
    what: impl FnOnce() -> String,
) -> bool {
    match answer {
        Ok(()) => {
            shared.counters.tick(Event::ServoCall);
            true
        }
        Err(why) => {
            shared.counters.count(Event::ServoCallFailed, || {
                format!("{}: {why}; asked again a second after each failure", what())
            });
            *retry = std::time::Instant::now() + SERVO_RETRY;
            false
        }
    }
}

fn describe(why: Event, cmd: &TwistCommand) -> String {
    let seq = cmd.header.seq;
    match why {
        Event::CommandOld => {
            format!("command seq {seq} does not advance: an old command, not sent")
        }
        Event::CommandLate => format!("command seq {seq} arrived too old: not sent"),
        Event::CommandMalformed => format!("command seq {seq} has non-finite numbers: a halt sent"),
        Event::CommandNoTransform => format!(
            "command seq {seq}: no end effector → camera (or command frame) transform in TF: a halt sent"
        ),
        _ => format!("command seq {seq}"),
    }
}
/// The control thread: each Trigger request is one request to
/// `{ns}/control`, answered with reachd's answer in `message`.
fn serve_control<S: TriggerServers>(
    shared: &Shared,
    servers: &mut S,
    disarmed_tx: Option<&std::sync::mpsc::Sender<Arming>>,
) {
    let timeout = Duration::from_secs_f64(shared.config.timing.control_timeout_s);
    let mut client: Option<ControlClient> = None;
    while !shared.stop.load(Ordering::Acquire) {
        let Some((kind, id)) = servers.next(IDLE * 5) else {
            continue;
        };
        shared.counters.tick(Event::ControlRequest);
        let answer = forward(shared, &mut client, kind, timeout);
        tracing::info!(request = ?kind, success = answer.success, message = %answer.message, "control request");
        // A disarm reachd accepted pauses Servo at once
        // (servo.integration), whatever the state then says.
        if kind == ControlKind::Disarm
            && answer.success
            && let Some(tx) = disarmed_tx
        {
            let _ = tx.send(Arming::DisarmAccepted);
        }
        if let Err(e) = servers.respond(id, answer) {
            tracing::warn!("answering a {kind:?} request: {e}");
        }
    }
}

fn forward(
    shared: &Shared,
    client: &mut Option<ControlClient>,
    kind: ControlKind,
    timeout: Duration,
) -> TriggerResponse {
    let request = match kind {
        ControlKind::Arm => ControlClient::arm(None),
        k => ControlClient::simple(k),
    };
    let result = (|| {
        if client.is_none() {
            *client = Some(ControlClient::connect(&shared.config.namespace)?);
        }
        client
            .as_ref()
            .expect("just connected")
            .request(&request, timeout)
    })();
    match result {
        Ok(r) => {
            let state = ServoState::from_u32(r.status.state).name();
            let message = if r.accepted == 1 {
                format!("accepted; armed: {}; state: {state}", r.armed == 1)
            } else {
                format!("refused: {}", ipc_types::refusal::text(r.refusal))
            };
            TriggerResponse {
                success: r.accepted == 1,
                message,
            }
        }
        Err(e) => {
            // Reconnect on the next call: reachd may have been restarted.
            *client = None;
            shared
                .counters
                .count(Event::ControlFailed, || format!("control request: {e}"));
            TriggerResponse {
                success: false,
                message: e.to_string(),
            }
        }
    }
}
