//! reachd: the fixed-rate, allocation-free visual-servoing daemon
//! (architecture.md, reachd). init → loop → stop; exit 0 on SIGTERM/SIGINT
//! after a final zero twist with halt, 2 on a bad config, 3 on a runtime
//! failure, 4 when another controller already runs on the namespace.

use clap::Parser;
use crossbeam_queue::ArrayQueue;
use reach_core::servo::Servo;
use reach_rt::config::DaemonConfig;
use reach_rt::control_loop::{self, ControlLoop, EVENT_QUEUE, LoopOptions, Ports, Shared, Trigger};
use reach_rt::{helper, realtime};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

/// Keeps the loop thread off the system heap (see `pool_alloc`).
#[global_allocator]
static ALLOCATOR: reach_rt::pool_alloc::LoopAllocator = reach_rt::pool_alloc::LoopAllocator;

/// Exit code when another controller already runs on the namespace.
const EXIT_NAMESPACE_IN_USE: u8 = 4;

/// Reach's fixed-rate visual-servoing daemon.
#[derive(Debug, Parser)]
#[command(name = "reachd", version)]
struct Args {
    /// Config file (else $REACH_CONFIG, else /etc/reach/reachd.toml, else built-in defaults).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print the effective config as TOML and exit.
    #[arg(long)]
    print_config: bool,
    /// Service namespace (else $REACH_NAMESPACE, else the config's).
    #[arg(long)]
    namespace: Option<String>,
    /// What wakes the loop (overrides the config's `trigger`).
    #[arg(long)]
    trigger: Option<Trigger>,
    /// A `calibration.toml` from `reach calibrate`: its sheets, intrinsics
    /// and hand–eye replace the config's.
    #[arg(long)]
    calibration: Option<PathBuf>,
}

fn main() -> ExitCode {
    let args = match reach_rt::cli::parse_args::<Args>() {
        Ok(a) => a,
        Err(code) => return code,
    };
    reach_rt::cli::init_logging();

    let (mut config, source) = match DaemonConfig::load(args.config.as_deref()) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("reachd: {e}");
            return ExitCode::from(2);
        }
    };
    config.namespace =
        reach_rt::ipc::resolve_namespace(args.namespace.as_deref(), &config.namespace);
    if let Some(t) = args.trigger {
        config.trigger = t;
    }
    if let Some(path) = &args.calibration {
        let applied = std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read calibration {}: {e}", path.display()))
            .and_then(|text| {
                reach_rt::config::Calibration::from_toml(&text)
                    .and_then(|c| config.apply_calibration(&c))
                    .map_err(|e| format!("invalid calibration {}: {e}", path.display()))
            });
        if let Err(e) = applied {
            eprintln!("reachd: {e}");
            return ExitCode::from(2);
        }
    }
    if let Err(e) = config.validate() {
        eprintln!("reachd: {e}");
        return ExitCode::from(2);
    }
    if args.print_config {
        print!("{}", reach_rt::config::to_toml(&config));
        return ExitCode::SUCCESS;
    }
    let servo = match Servo::new(&config.servo) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("reachd: {e}");
            return ExitCode::from(2);
        }
    };
    tracing::info!(
        config = source.as_ref().map_or_else(|| "built-in defaults".to_string(), |p| p.display().to_string()),
        namespace = %config.namespace,
        rate_hz = config.rate_hz,
        controller = config.servo.controller.name(),
        trigger = config.trigger.name(),
        "reachd starting"
    );

    let cleaned = reach_rt::ipc::cleanup_dead_nodes();
    if cleaned > 0 {
        tracing::info!(cleaned, "removed stale iceoryx2 resources of dead nodes");
    }
    let ports = match Ports::open(&config.namespace) {
        Ok(p) => p,
        Err(e @ control_loop::OpenError::NamespaceInUse(_)) => {
            eprintln!("reachd: {e}");
            return ExitCode::from(EXIT_NAMESPACE_IN_USE);
        }
        Err(e) => {
            eprintln!("reachd: {e}");
            return ExitCode::from(3);
        }
    };

    // Status and control go through the relay thread, so a peer joining
    // them costs the loop nothing (reach_rt::relay).
    let relay = match reach_rt::relay::start(&config.namespace) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("reachd: {e}");
            return ExitCode::from(3);
        }
    };

    let shared = Arc::new(Shared::default());
    for signal in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        if let Err(e) = signal_hook::flag::register(signal, Arc::clone(&shared.stop)) {
            eprintln!("reachd: cannot install signal handler: {e}");
            return ExitCode::from(3);
        }
    }
    let events = Arc::new(ArrayQueue::new(EVENT_QUEUE));
    let done = Arc::new(AtomicBool::new(false));
    let helper = {
        let (shared, events, done) = (Arc::clone(&shared), Arc::clone(&events), Arc::clone(&done));
        std::thread::Builder::new()
            .name("reachd-helper".into())
            .spawn(move || helper::run(&shared, &events, &done))
    };
    let Ok(helper) = helper else {
        eprintln!("reachd: cannot start the helper thread");
        return ExitCode::from(3);
    };

    for warning in realtime::apply(&config.realtime) {
        tracing::warn!("{warning}");
    }
    let freeze = std::env::var("REACHD_TEST_FREEZE_AFTER_TICKS")
        .ok()
        .and_then(|s| s.parse().ok());
    let period_ns = (1e9 / config.rate_hz).round() as u64;
    let mut control = ControlLoop::new(
        servo,
        config.stale_after_s,
        config.max_consecutive_misses,
        Arc::clone(&shared),
        Arc::clone(&events),
        relay.relay(),
    )
    .with_pairing(&config.pairing)
    .with_hand_eye(&config.rig.hand_eye);
    control_loop::run(
        &ports,
        &mut control,
        LoopOptions {
            period_ns,
            trigger: config.trigger,
            max_ticks: None,
            freeze_after_ticks: freeze,
        },
    );
    relay.stop();
    tracing::info!("final zero twist with halt published; exiting");
    done.store(true, std::sync::atomic::Ordering::Release);
    let _ = helper.join();
    ExitCode::SUCCESS
}
