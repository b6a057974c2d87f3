//! reach-sim: publishes laser profiles, robot states and ground truth over
//! iceoryx2 and integrates the daemon's twist commands (architecture.md,
//! reach-sim). Lockstep by default: publish sample k, wait for the command
//! answering k, apply it, advance.

mod camera_run;
mod external_run;
#[cfg(feature = "gige")]
mod gige;

use anyhow::Context;
use clap::Parser;
use ipc_types::{SimTruth, StripeSample, TwistCommand, service as leaf};
use reach_ipc::ipc::{monotonic_ns, service};
use reach_ipc::lockstep::Lockstep;
use reach_sim::Simulator;
use reach_sim::scenario::Scenario;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// What the head hands on: peaks, or camera frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum CameraMode {
    /// The emulator computes the stripe peaks and publishes `{ns}/stripe`.
    Peaks,
    /// Rendered camera frames on `{ns}/frame` (reach-cam extracts the peaks).
    Shm,
    /// Rendered frames served as a GigE Vision device (the `gige` feature).
    Gige,
}

/// Where the robot is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum RobotMode {
    /// The emulator's own robot integrates reachd's commands.
    Sim,
    /// An external robot (reach-ros's `{ns}/robot_state`): the stripe is
    /// rendered at the poses it reports; reach-sim reads no commands.
    External,
}

/// Reach's camera-laser head and robot emulator.
#[derive(Debug, Parser)]
#[command(name = "reach-sim", version)]
struct Args {
    /// `paper`, `workcell`, `random` (seeded workcell-like case) or a TOML file.
    #[arg(long, default_value = "workcell")]
    scenario: String,
    /// Noise seed; with `--scenario random`, also the case.
    #[arg(long)]
    seed: Option<u64>,
    /// Service namespace (else $REACH_NAMESPACE, else `reach`).
    #[arg(long)]
    namespace: Option<String>,
    /// Run on the wall clock instead of lockstep.
    #[arg(long)]
    realtime: bool,
    /// Realtime publishing rate, Hz (default: the scenario's control rate).
    #[arg(long)]
    rate: Option<f64>,
    /// Lockstep: at most this many frames per wall-clock second (0: no
    /// limit), so that a recorder on the same machine keeps every message
    /// and the recording replays bit for bit. Results do not depend on it.
    #[arg(long, default_value_t = 3000.0)]
    lockstep_max_rate: f64,
    /// Realtime: simulated seconds per wall second.
    #[arg(long, default_value_t = 1.0)]
    time_scale: f64,
    /// Stop after this much sim time, s (default: the scenario's duration).
    #[arg(long)]
    duration: Option<f64>,
    /// Print the effective scenario as TOML and exit.
    #[arg(long)]
    print_config: bool,
    /// Fault: stop publishing samples at this sim time, s ...
    #[arg(long)]
    stall_at: Option<f64>,
    /// ... for this long, s (sim time).
    #[arg(long, default_value_t = 0.5)]
    stall_for: f64,
    /// Fault: from this sim time on, keep publishing the last stripe sample
    /// unchanged (same seq and stamp): a frozen sensor driver.
    #[arg(long)]
    freeze_at: Option<f64>,
    /// Fault: from this sim time on the stripe is hidden (something passes
    /// between the head and the face: no peaks at all) ...
    #[arg(long)]
    occlude_at: Option<f64>,
    /// ... for this long, s (sim time).
    #[arg(long, default_value_t = 0.5)]
    occlude_for: f64,
    /// Fault: exit (code 3) at this sim time, s.
    #[arg(long)]
    exit_at: Option<f64>,
    /// Fault: NaN points in samples from this sim time on, for `--fault-samples` samples.
    #[arg(long)]
    nan_at: Option<f64>,
    /// Fault: empty profiles from this sim time on.
    #[arg(long)]
    empty_at: Option<f64>,
    /// Fault: a point count over capacity from this sim time on.
    #[arg(long)]
    overcapacity_at: Option<f64>,
    /// Fault: the sample timestamp jumps back 1 s at this sim time (once).
    #[arg(long)]
    time_jump_at: Option<f64>,
    /// Samples each NaN / empty / over-capacity fault lasts.
    #[arg(long, default_value_t = 5)]
    fault_samples: u64,
    /// Write one CSV line per command received (command seq, source seq,
    /// source stamp, command stamp, receive time; CLOCK_MONOTONIC ns) to
    /// this file at exit: the robot side of `reach-bench latency`.
    #[arg(long)]
    latency_log: Option<PathBuf>,
    /// `peaks` (the emulator's peaks on `{ns}/stripe`), `shm` (camera frames
    /// on `{ns}/frame`, for reach-cam) or `gige`.
    #[arg(long, value_enum, default_value = "peaks")]
    camera: CameraMode,
    /// `sim` (the emulator's robot) or `external` (render at the poses on
    /// `{ns}/robot_state`, from reach-ros; peaks only; real time by nature).
    #[arg(long, value_enum, default_value_t = RobotMode::Sim)]
    robot: RobotMode,
    /// `--camera gige`: the address (or interface name) the GigE Vision
    /// device listens on.
    #[arg(long, default_value = "127.0.0.1")]
    gige_address: String,
    /// `--camera gige`: the device's serial number (its name to discovery
    /// is `Aravis-<serial>`).
    #[arg(long, default_value = "reach-sim")]
    gige_serial: String,
}

/// When each command reached the robot side, kept in memory during the run
/// (preallocated) and written once at exit.
struct LatencyLog {
    path: PathBuf,
    rows: Vec<[u64; 5]>,
}

impl LatencyLog {
    fn record(&mut self, c: &TwistCommand, received_ns: u64) {
        self.rows.push([
            c.header.seq,
            c.source_seq,
            c.source_stamp_ns,
            c.header.stamp_ns,
            received_ns,
        ]);
    }

    fn write(&self) -> std::io::Result<()> {
        use std::io::Write;
        let mut out = std::io::BufWriter::new(std::fs::File::create(&self.path)?);
        writeln!(
            out,
            "command_seq,source_seq,source_stamp_ns,command_stamp_ns,received_ns"
        )?;
        for r in &self.rows {
            writeln!(out, "{},{},{},{},{}", r[0], r[1], r[2], r[3], r[4])?;
        }
        out.flush()
    }
}

/// Any fault injection asked for.
const fn has_faults(args: &Args) -> bool {
    args.stall_at.is_some()
        || args.freeze_at.is_some()
        || args.occlude_at.is_some()
        || args.exit_at.is_some()
        || args.nan_at.is_some()
        || args.empty_at.is_some()
        || args.overcapacity_at.is_some()
        || args.time_jump_at.is_some()
}

fn load_scenario(args: &Args) -> Result<Scenario, String> {
    let mut scenario = Scenario::load(&args.scenario, args.seed).map_err(|e| e.to_string())?;
    if let Some(d) = args.duration {
        scenario.duration_s = d;
    }
    scenario.validate().map_err(|e| e.to_string())?;
    Ok(scenario)
}

fn main() -> ExitCode {
    let args = match reach_ipc::cli::parse_args::<Args>() {
        Ok(a) => a,
        Err(code) => return code,
    };
    reach_ipc::cli::init_logging();
    let scenario = match load_scenario(&args) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("reach-sim: {e}");
            return ExitCode::from(2);
        }
    };
    if args.time_scale.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater)
        || args.rate.is_some_and(|r| !(1.0..=20_000.0).contains(&r))
        || !(0.0..=1e6).contains(&args.lockstep_max_rate)
    {
        eprintln!(
            "reach-sim: --time-scale must be > 0, --rate within [1, 20000], --lockstep-max-rate within [0, 1e6]"
        );
        return ExitCode::from(2);
    }
    if args.print_config {
        match toml::to_string(&scenario) {
            Ok(t) => print!("{t}"),
            Err(e) => eprintln!("reach-sim: {e}"),
        }
        return ExitCode::SUCCESS;
    }
    let sim = match Simulator::new(scenario) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("reach-sim: {e}");
            return ExitCode::from(2);
        }
    };
    if args.robot == RobotMode::External {
        if args.camera != CameraMode::Peaks || args.latency_log.is_some() || has_faults(&args) {
            eprintln!(
                "reach-sim: --robot external renders peaks at the robot's poses: it takes neither --camera shm|gige, fault injection nor --latency-log"
            );
            return ExitCode::from(2);
        }
        return external_run::main(args.namespace.as_deref(), sim);
    }
    if args.camera != CameraMode::Peaks {
        return camera_run::main(&args, sim);
    }
    match run(&args, sim) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("reach-sim: {e:#}");
            ExitCode::from(3)
        }
    }
}

fn run(args: &Args, mut sim: Simulator) -> anyhow::Result<ExitCode> {
    let namespace = reach_ipc::ipc::namespace(args.namespace.as_deref());
    let stop = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGTERM, Arc::clone(&stop))?;
    signal_hook::flag::register(signal_hook::consts::SIGINT, Arc::clone(&stop))?;
    let _ = reach_ipc::ipc::cleanup_dead_nodes();
    let ports = Lockstep::open("reach-sim", &namespace)?;
    let truth_pub = service::<SimTruth>(ports.node(), &namespace, leaf::TRUTH)?
        .publisher_builder()
        .create()
        .context("truth publisher")?;
    let mut latency = args.latency_log.clone().map(|path| LatencyLog {
        path,
        rows: Vec::with_capacity(1 << 20),
    });
    let duration_ns = (sim.scenario().duration_s * 1e9) as u64;
    let real_period =
        Duration::from_secs_f64(1.0 / args.rate.unwrap_or(sim.scenario().control.rate_hz));
    let sim_steps_per_tick = sim.steps_per_tick(args.realtime, args.time_scale, real_period);
    tracing::info!(
        scenario = %sim.scenario().name,
        namespace = %namespace,
        mode = if args.realtime { "realtime" } else { "lockstep" },
        "reach-sim running"
    );
    let at = |t: Option<f64>| t.map(|s| (s * 1e9) as u64);
    let (stall_at, exit_at, nan_at, empty_at, over_at, jump_at) = (
        at(args.stall_at),
        at(args.exit_at),
        at(args.nan_at),
        at(args.empty_at),
        at(args.overcapacity_at),
        at(args.time_jump_at),
    );
    let stall_until = stall_at.map(|s| s + (args.stall_for * 1e9) as u64);
    let occlusion = at(args.occlude_at).map(|s| (s, s + (args.occlude_for * 1e9) as u64));
    let freeze_at = at(args.freeze_at);
    let mut frozen: Option<Box<StripeSample>> = None;
    let fault_span = args.fault_samples * sim.period_ns();
    let in_fault = |t: u64, start: Option<u64>| start.is_some_and(|s| t >= s && t < s + fault_span);
    let mut jumped = false;
    let mut next_tick = Instant::now();
    let lockstep_period = (args.lockstep_max_rate > 0.0)
        .then(|| Duration::from_secs_f64(1.0 / args.lockstep_max_rate));
    let mut newest_command: Option<TwistCommand> = None;
    let mut notifier = reach_ipc::notify::Notifier::ready("publishing");

    while !stop.load(Ordering::Acquire) && sim.time_ns() < duration_ns {
        notifier.tick();
        let t = sim.time_ns();
        if exit_at.is_some_and(|e| t >= e) {
            tracing::warn!(
                "fault injection: exiting at sim time {:.3} s",
                t as f64 * 1e-9
            );
            return Ok(ExitCode::from(3));
        }
        let stalled = stall_at.is_some_and(|s| t >= s) && stall_until.is_some_and(|u| t < u);
        let stamp = monotonic_ns();
        let frozen_now = freeze_at.is_some_and(|f| t >= f);
        let mut seq = None;
        if frozen_now && let Some(old) = frozen.as_deref() {
            // The frozen driver republishes its last sample byte for byte.
            ports.republish(old)?;
        } else if !stalled {
            let occluded = occlusion.is_some_and(|(a, b)| t >= a && t < b);
            let jump = !jumped && jump_at.is_some_and(|j| t >= j);
            jumped |= jump;
            let render = |payload: &mut StripeSample, robot: &mut ipc_types::RobotState| {
                sim.sample(stamp, payload);
                if in_fault(t, nan_at) {
                    payload.sheets[0].points[0].u = f32::NAN;
                }
                if in_fault(t, empty_at) || occluded {
                    for s in &mut payload.sheets {
                        s.point_count = 0;
                    }
                }
                if in_fault(t, over_at) {
                    payload.sheets[0].point_count = ipc_types::MAX_POINTS as u32 + 7;
                }
                if jump {
                    payload.header.sim_time_ns =
                        payload.header.sim_time_ns.saturating_sub(1_000_000_000);
                }
                sim.robot_state(stamp, robot);
            };
            let keep = freeze_at.map(|_| frozen.get_or_insert_with(Box::default).as_mut());
            seq = Some(ports.publish(render, keep)?);
        }
        let mut truth = truth_pub.loan().context("loan truth")?;
        sim.truth(stamp, truth.payload_mut());
        truth.send().context("send truth")?;

        if args.realtime || stalled || frozen_now {
            // The robot applies the newest command it has at its cycle.
            ports.update_connections();
            if let Some(c) = newest_command.take() {
                sim.command(
                    c.twist_in_camera.linear_m_s,
                    c.twist_in_camera.angular_rad_s,
                    c.is_halt(),
                    c.header.seq,
                );
            }
            for _ in 0..sim_steps_per_tick {
                sim.advance();
            }
            // Until the next cycle, take each command the moment it is published.
            next_tick += real_period;
            loop {
                while let Ok(Some(c)) = ports.try_command() {
                    let received = monotonic_ns();
                    if let Some(log) = latency.as_mut() {
                        log.record(&c, received);
                    }
                    newest_command = Some(c);
                }
                let now = Instant::now();
                if next_tick <= now || stop.load(Ordering::Acquire) {
                    break;
                }
                let _ = ports.wait_command_ready(next_tick - now);
            }
            let now = Instant::now();
            if next_tick + real_period < now {
                // Far behind (the machine stalled): do not burst to catch up.
                next_tick = now;
            }
        } else {
            // Lockstep: wait for the command answering this sample.
            if let Some(period) = lockstep_period {
                next_tick += period;
                let now = Instant::now();
                if next_tick > now {
                    std::thread::sleep(next_tick - now);
                } else {
                    next_tick = now;
                }
            }
            let mut warned = false;
            let seq = seq.context("lockstep: no sample published this frame")?;
            let answer = ports
                .await_answer(seq, |waited| {
                    notifier.tick();
                    if !warned && waited > Duration::from_secs(5) {
                        tracing::warn!(
                            seq,
                            "lockstep: no command answers sample {seq} after 5 s; still waiting"
                        );
                        warned = true;
                    }
                    !stop.load(Ordering::Acquire)
                })
                .context("receive command")?;
            if let (Some(c), Some(log)) = (answer.as_ref(), latency.as_mut()) {
                log.record(c, monotonic_ns());
            }
            let Some(c) = answer else { break };
            sim.command(
                c.twist_in_camera.linear_m_s,
                c.twist_in_camera.angular_rad_s,
                c.is_halt(),
                c.header.seq,
            );
            sim.advance();
        }
    }
    notifier.stopping();
    if let Some(log) = &latency {
        log.write()
            .with_context(|| format!("latency log {}", log.path.display()))?;
    }
    tracing::info!(
        sim_time_s = sim.time_ns() as f64 * 1e-9,
        ticks = sim.tick(),
        "reach-sim done"
    );
    Ok(ExitCode::SUCCESS)
}
