//! reach-bridge: see the crate docs (lib.rs). Exit codes: 0 stopped by a
//! signal, 2 bad config, 3 runtime failure (Zenoh or iceoryx2 refused).

use clap::Parser;
use crossbeam_queue::ArrayQueue;
use ipc_types::{RobotState, ServoStatus, SimTruth, TwistCommand, service as leaf};
use reach_bridge::config::BridgeConfig;
use reach_bridge::rate::Limiter;
use reach_ipc::control::ControlClient;
use reach_ipc::ipc::{monotonic_ns, service};
use reach_wire::channels;
use reach_wire::control::{
    control_key, failure_json, request_from_json, response_json, telemetry_key,
};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;
use zenoh::Wait;

/// reach-bridge: a cell's telemetry and control on Zenoh.
#[derive(Debug, Parser)]
#[command(name = "reach-bridge", version)]
struct Args {
    /// The config (default: $REACH_BRIDGE_CONFIG, else /etc/reach/bridge.toml, else built-in defaults).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print the effective config and exit.
    #[arg(long)]
    print_config: bool,
}

/// The forwarded streams, in the order of their queues' counters.
const STREAMS: [&str; 4] = ["status", "command", "robot_state", "truth"];

/// How long the Zenoh side sleeps with nothing queued (it is also woken
/// by every document queued).
const POLL: Duration = Duration::from_millis(1);

/// How long the iceoryx2 side waits for reachd's `status_ready` before it
/// looks at the streams anyway.
const IDLE: Duration = Duration::from_millis(5);

/// With every stream rate-limited: wake this long before the next is due,
/// to catch the tick that brings a fresh one.
const WAKE_AHEAD_NS: u64 = 1_500_000;

/// The longest such sleep (stop and the watchdog are looked at after it).
const IDLE_LIMITED: Duration = Duration::from_millis(100);

struct Counts {
    forwarded: [AtomicU64; 4],
    dropped: AtomicU64,
    put_failures: AtomicU64,
}

fn main() -> ExitCode {
    let args = match reach_ipc::cli::parse_args::<Args>() {
        Ok(a) => a,
        Err(code) => return code,
    };
    reach_ipc::cli::init_logging();
    let (config, source) = match BridgeConfig::load(args.config.as_deref()) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("reach-bridge: {e}");
            return ExitCode::from(2);
        }
    };
    if args.print_config {
        match toml::to_string(&config) {
            Ok(t) => {
                print!("{t}");
                return ExitCode::SUCCESS;
            }
            Err(e) => {
                eprintln!("reach-bridge: {e}");
                return ExitCode::from(3);
            }
        }
    }
    match run(&config) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!(
                "reach-bridge ({}): {e}",
                source.map_or_else(|| "built-in defaults".into(), |p| p.display().to_string())
            );
            ExitCode::from(3)
        }
    }
}

fn run(config: &BridgeConfig) -> Result<(), String> {
    reach_ipc::ipc::setup_config().map_err(|e| e.to_string())?;
    let stop = Arc::new(AtomicBool::new(false));
    for s in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(s, Arc::clone(&stop)).map_err(|e| e.to_string())?;
    }
    let session = config.zenoh.open().map_err(|e| e.to_string())?;
    let counts = Arc::new(Counts {
        forwarded: Default::default(),
        dropped: AtomicU64::new(0),
        put_failures: AtomicU64::new(0),
    });
    let queue = Arc::new(ArrayQueue::<(usize, Vec<u8>)>::new(config.telemetry.queue));

    // Zenoh side of the telemetry: one publisher per stream, congestion
    // control Drop so a stalled network drops rather than blocks, express
    // (sent at once, not held back for batching: the documents are small
    // and their age is what an operator watches).
    let mut publishers = Vec::new();
    for s in STREAMS {
        let p = session
            .declare_publisher(telemetry_key(&config.cell, s))
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
            .express(true)
            .wait()
            .map_err(|e| format!("zenoh publisher for {s}: {e}"))?;
        publishers.push(p);
    }
    let putter = {
        let (queue, stop, counts) = (Arc::clone(&queue), Arc::clone(&stop), Arc::clone(&counts));
        std::thread::Builder::new()
            .name("bridge-put".into())
            .spawn(move || {
                while !stop.load(Ordering::Acquire) {
                    let Some((stream, doc)) = queue.pop() else {
                        std::thread::park_timeout(POLL);
                        continue;
                    };
                    if publishers[stream].put(doc).wait().is_err() {
                        counts.put_failures.fetch_add(1, Ordering::Relaxed);
                    }
                }
            })
            .map_err(|e| e.to_string())?
    };

    let queryable = session
        .declare_queryable(control_key(&config.cell))
        .wait()
        .map_err(|e| format!("zenoh queryable {}: {e}", control_key(&config.cell)))?;
    let controller = {
        let (stop, namespace) = (Arc::clone(&stop), config.namespace.clone());
        let (remote, timeout) = (
            config.control.remote,
            Duration::from_secs_f64(config.control.timeout_s),
        );
        std::thread::Builder::new()
            .name("bridge-control".into())
            .spawn(move || serve_control(&queryable, &stop, &namespace, remote, timeout))
            .map_err(|e| e.to_string())?
    };

    let result = forward(config, &stop, &queue, &counts, putter.thread());
    stop.store(true, Ordering::Release);
    putter.thread().unpark();
    let _ = putter.join();
    let _ = controller.join();
    let f: Vec<u64> = counts
        .forwarded
        .iter()
        .map(|c| c.load(Ordering::Relaxed))
        .collect();
    tracing::info!(
        status = f[0],
        command = f[1],
        robot_state = f[2],
        truth = f[3],
        dropped = counts.dropped.load(Ordering::Relaxed),
        put_failures = counts.put_failures.load(Ordering::Relaxed),
        "reach-bridge stopped"
    );
    let _ = session.close().wait();
    result
}

/// The iceoryx2 side: polls the cell's streams, keeps what the rates admit,
/// encodes it as its MCAP channel's JSON and queues it (dropping the oldest
/// when Zenoh is behind).
fn forward(
    config: &BridgeConfig,
    stop: &AtomicBool,
    queue: &ArrayQueue<(usize, Vec<u8>)>,
    counts: &Counts,
    putter: &std::thread::Thread,
) -> Result<(), String> {
    let _ = reach_ipc::ipc::cleanup_dead_nodes();
    let node = reach_ipc::ipc::node("reach-bridge").map_err(|e| e.to_string())?;
    let ns = &config.namespace;
    let buffer = reach_ipc::ipc::SUBSCRIBER_MAX_BUFFER;
    macro_rules! sub {
        ($t:ty, $leaf:expr) => {
            service::<$t>(&node, ns, $leaf)
                .map_err(|e| e.to_string())?
                .subscriber_builder()
                .buffer_size(buffer)
                .create()
                .map_err(|e| format!("{} subscriber: {e:?}", $leaf))?
        };
    }
    let status = sub!(ServoStatus, leaf::STATUS);
    let command = sub!(TwistCommand, leaf::COMMAND);
    let robot = sub!(RobotState, leaf::ROBOT_STATE);
    let truth = sub!(SimTruth, leaf::TRUTH);
    // Woken by reachd's relay after each status (once a tick); the timeout
    // keeps the robot's and the simulator's streams flowing without reachd.
    let status_ready = reach_ipc::ipc::event_service(&node, ns, leaf::STATUS_READY)
        .map_err(|e| e.to_string())?
        .listener_builder()
        .create()
        .map_err(|e| format!("status_ready listener: {e:?}"))?;
    let t = &config.telemetry;
    let mut limits = [
        Limiter::new(t.status.hz()),
        Limiter::new(t.command.hz()),
        Limiter::new(t.robot_state.hz()),
        Limiter::new(t.truth.hz()),
    ];
    let mut notifier = reach_ipc::notify::Notifier::ready("bridging");
    tracing::info!(
        cell = %config.cell,
        namespace = %ns,
        remote_control = config.control.remote,
        "reach-bridge forwarding to reach/{}/…",
        config.cell
    );
    let push = |stream: usize, doc: Vec<u8>| {
        counts.forwarded[stream].fetch_add(1, Ordering::Relaxed);
        if queue.force_push((stream, doc)).is_some() {
            counts.dropped.fetch_add(1, Ordering::Relaxed);
        }
        putter.unpark();
    };
    while !stop.load(Ordering::Acquire) {
        notifier.tick();
        let now = monotonic_ns();
        // At full rate every message goes, in order; at a limited rate only
        // the newest, once its turn has come.
        macro_rules! drain {
            ($sub:expr, $i:expr, $encode:path) => {
                if limits[$i].full() {
                    while let Ok(Some(s)) = $sub.receive() {
                        push($i, $encode(s.payload()));
                    }
                } else {
                    let mut newest = None;
                    while let Ok(Some(s)) = $sub.receive() {
                        newest = Some(s);
                    }
                    if let Some(s) = newest
                        && limits[$i].admit(now)
                    {
                        push($i, $encode(s.payload()));
                    }
                }
            };
        }
        drain!(status, 0, channels::status_json);
        drain!(command, 1, channels::command_json);
        drain!(robot, 2, channels::robot_json);
        drain!(truth, 3, channels::truth_json);
        // With every stream rate-limited, sleep until just before the next
        // one is due (the subscribers' buffers hold what comes meanwhile;
        // only the newest is wanted), then wake with the tick that brings it.
        let due = limits
            .iter()
            .map(Limiter::next_due_ns)
            .try_fold(u64::MAX, |m, d| d.map(|d| m.min(d)));
        if let Some(due) = due {
            let early = due.saturating_sub(WAKE_AHEAD_NS);
            let now = monotonic_ns();
            if early > now {
                std::thread::sleep(Duration::from_nanos(early - now).min(IDLE_LIMITED));
            }
        }
        reach_ipc::ipc::wait_for_event(&status_ready, IDLE);
        let _ = status_ready.try_wait(|_| {});
    }
    notifier.stopping();
    Ok(())
}

/// The control queryable: each query is one request to `{ns}/control`,
/// answered with reachd's answer or why there is none. Only status when
/// remote control is off.
fn serve_control(
    queryable: &zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
    stop: &AtomicBool,
    namespace: &str,
    remote: bool,
    timeout: Duration,
) {
    let mut client: Option<ControlClient> = None;
    while !stop.load(Ordering::Acquire) {
        let Ok(Some(query)) = queryable.recv_timeout(Duration::from_millis(100)) else {
            continue;
        };
        let answer = (|| {
            let bytes = query
                .payload()
                .map(|p| p.to_bytes().into_owned())
                .unwrap_or_default();
            let doc: serde_json::Value = serde_json::from_slice(&bytes)
                .map_err(|e| failure_json(2, &format!("the request is not JSON: {e}")))?;
            let request = request_from_json(&doc).map_err(|e| failure_json(2, &e.to_string()))?;
            if !remote && request.kind != ipc_types::ControlKind::GetStatus as u32 {
                return Err(failure_json(
                    1,
                    "remote control is disabled on this bridge (control.remote = false): only status is answered",
                ));
            }
            if client.is_none() {
                client = Some(
                    ControlClient::connect(namespace)
                        .map_err(|e| failure_json(3, &e.to_string()))?,
                );
            }
            let c = client.as_ref().expect("just connected");
            match c.request(&request, timeout) {
                Ok(r) => Ok(response_json(&r)),
                Err(e) => {
                    // Reconnect on the next query: the daemon may have been
                    // restarted. An Arm that reached it was applied whole
                    // in one tick or not at all; only its answer is lost.
                    client = None;
                    Err(failure_json(3, &e.to_string()))
                }
            }
        })();
        tracing::info!(
            request = %query.payload().map(|p| String::from_utf8_lossy(&p.to_bytes()).into_owned()).unwrap_or_default(),
            ok = answer.is_ok(),
            "remote control request"
        );
        let _ = match answer {
            Ok(v) => query.reply(query.key_expr().clone(), v.to_string()).wait(),
            Err(v) => query.reply_err(v.to_string()).wait(),
        };
    }
}
