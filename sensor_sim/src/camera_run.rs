//! `reach-sim --camera shm`: the emulator as a camera. Each frame the robot
//! state is published, the frame is rendered (`reach_sim::camera`) straight
//! into a loaned `{ns}/frame` payload and sent (zero-copy), `{ns}/frame_ready`
//! is notified, `{ns}/truth` follows, and `{ns}/frame_truth` carries where
//! the lines were drawn (same seq). The
//! stripe is reach-cam's to publish, so this mode opens no `{ns}/stripe`
//! publisher. Realtime (`--realtime`, frames at `--rate`, default
//! [`DEFAULT_FRAME_RATE_HZ`]) or lockstep (one frame per control period;
//! the next frame waits for the command that answers this one, or for
//! [`LOCKSTEP_FRAME_TIMEOUT`] when the extractor dropped the frame).

use crate::{Args, CameraMode};
use anyhow::Context;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use ipc_types::frame::{FRAME_TRUTH_SERVICE, Frame, FrameTruth};
use ipc_types::{Header, RobotState, SimTruth, TwistCommand, service as leaf};
use reach_ipc::ipc::{
    event_service, frame_service, loan_zeroed_frame, monotonic_ns, node, service, wait_for_event,
};
use reach_sim::Simulator;
use reach_sim::camera::FrameRenderer;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Realtime frame rate without `--rate`, Hz: a machine-vision camera's, not
/// the control loop's.
pub const DEFAULT_FRAME_RATE_HZ: f64 = 100.0;

/// Lockstep: how long a frame waits for its answer before the emulator
/// moves on (reach-cam publishes nothing for an unusable frame).
pub const LOCKSTEP_FRAME_TIMEOUT: Duration = Duration::from_secs(1);

/// Starts the camera modes; exit codes as reach-sim's.
pub fn main(args: &Args, sim: Simulator) -> ExitCode {
    if args.camera == CameraMode::Gige && !cfg!(feature = "gige") {
        eprintln!(
            "reach-sim: --camera gige needs the GigE Vision device, which this build does not have (build with `--features gige`, which needs libaravis-dev; or use --camera shm)"
        );
        return ExitCode::from(2);
    }
    if crate::has_faults(args) || args.latency_log.is_some() {
        eprintln!(
            "reach-sim: the fault-injection flags and --latency-log act on peaks; they are not available with --camera shm"
        );
        return ExitCode::from(2);
    }
    let renderer = match FrameRenderer::new(sim.scenario(), sim.scenario().seed) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("reach-sim: {e}");
            return ExitCode::from(2);
        }
    };
    #[cfg(feature = "gige")]
    if args.camera == CameraMode::Gige {
        return match run_gige(args, sim, renderer) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("reach-sim: {e:#}");
                ExitCode::from(3)
            }
        };
    }
    match run(args, sim, renderer) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("reach-sim: {e:#}");
            ExitCode::from(3)
        }
    }
}

/// The emulator's ports as a camera.
struct Ports {
    robot: Publisher<ipc::Service, RobotState, ()>,
    truth: Publisher<ipc::Service, SimTruth, ()>,
    frame_truth: Publisher<ipc::Service, FrameTruth, ()>,
    frame: Publisher<ipc::Service, Frame, ()>,
    frame_ready: Notifier<ipc::Service>,
    commands: Subscriber<ipc::Service, TwistCommand, ()>,
    command_ready: Listener<ipc::Service>,
    _node: Node<ipc::Service>,
}

impl Ports {
    fn open(namespace: &str) -> anyhow::Result<Self> {
        let node = node("reach-sim")?;
        Ok(Self {
            robot: service::<RobotState>(&node, namespace, leaf::ROBOT_STATE)?
                .publisher_builder()
                .create()
                .context("robot_state publisher")?,
            truth: service::<SimTruth>(&node, namespace, leaf::TRUTH)?
                .publisher_builder()
                .create()
                .context("truth publisher")?,
            frame_truth: service::<FrameTruth>(&node, namespace, FRAME_TRUTH_SERVICE)?
                .publisher_builder()
                .create()
                .context("frame_truth publisher")?,
            frame: frame_service(&node, namespace)?
                .publisher_builder()
                .max_loaned_samples(1)
                .create()
                .context("frame publisher")?,
            frame_ready: event_service(&node, namespace, ipc_types::frame::FRAME_READY_SERVICE)?
                .notifier_builder()
                .create()
                .context("frame_ready notifier")?,
            commands: service::<TwistCommand>(&node, namespace, leaf::COMMAND)?
                .subscriber_builder()
                .buffer_size(64)
                .create()
                .context("command subscriber")?,
            command_ready: event_service(&node, namespace, leaf::COMMAND_READY)?
                .listener_builder()
                .create()
                .context("command_ready listener")?,
            _node: node,
        })
    }

    /// Robot state, frame, truth of the current pose; returns the frame's seq.
    fn publish(&self, sim: &mut Simulator, renderer: &mut FrameRenderer) -> anyhow::Result<u64> {
        let seq = sim.tick() + 1;
        let mut robot = self.robot.loan().context("loan a robot state")?;
        sim.robot_state(monotonic_ns(), robot.payload_mut());
        robot.send().context("send a robot state")?;

        let mut frame = loan_zeroed_frame(&self.frame)?;
        let exposure_ns = (renderer.sensor().exposure_us * 1e3) as u64;
        let f = frame.payload_mut();
        let bytes = renderer.data_bytes();
        renderer.render(
            sim.world(),
            &sim.robot().orientation,
            &sim.robot().position,
            &mut f.pixels[..bytes],
        );
        // The exposure ends as the image is read out (now).
        let end = monotonic_ns();
        renderer.describe(&mut f.info);
        f.info.header = Header::new(seq, end, sim.time_ns());
        f.info.frame_id = seq;
        f.info.exposure_end_ns = end;
        f.info.exposure_start_ns = end.saturating_sub(exposure_ns);
        frame.send().context("send a frame")?;
        let _ = self.frame_ready.notify();

        let mut truth = self.truth.loan().context("loan truth")?;
        sim.truth(end, truth.payload_mut());
        truth.send().context("send truth")?;
        let lines = self.frame_truth.loan_uninit().context("loan frame truth")?;
        let lines = lines.write_payload(FrameTruth {
            header: Header::new(seq, end, sim.time_ns()),
            lines: *renderer.lines(),
        });
        lines.send().context("send frame truth")?;
        Ok(seq)
    }

    fn newest_command(&self) -> anyhow::Result<Option<TwistCommand>> {
        let mut newest = None;
        while let Some(c) = self.commands.receive().context("receive a command")? {
            newest = Some(*c.payload());
        }
        Ok(newest)
    }
}

fn apply(sim: &mut Simulator, c: &TwistCommand) {
    sim.command(
        c.twist_in_camera.linear_m_s,
        c.twist_in_camera.angular_rad_s,
        c.is_halt(),
        c.header.seq,
    );
}

/// The namespace, the stop flag (SIGTERM, SIGINT) and the camera modes' ports.
fn open_ports(args: &Args) -> anyhow::Result<(String, Arc<AtomicBool>, Ports)> {
    let namespace = reach_ipc::ipc::namespace(args.namespace.as_deref());
    let stop = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGTERM, Arc::clone(&stop))?;
    signal_hook::flag::register(signal_hook::consts::SIGINT, Arc::clone(&stop))?;
    let _ = reach_ipc::ipc::cleanup_dead_nodes();
    let ports = Ports::open(&namespace)?;
    Ok((namespace, stop, ports))
}

fn run(args: &Args, mut sim: Simulator, mut renderer: FrameRenderer) -> anyhow::Result<()> {
    let (namespace, stop, ports) = open_ports(args)?;
    let duration_ns = (sim.scenario().duration_s * 1e9) as u64;
    let real_period = Duration::from_secs_f64(1.0 / args.rate.unwrap_or(DEFAULT_FRAME_RATE_HZ));
    let steps_per_frame = sim.steps_per_tick(args.realtime, args.time_scale, real_period);
    tracing::info!(
        scenario = %sim.scenario().name,
        namespace = %namespace,
        mode = if args.realtime { "realtime" } else { "lockstep" },
        "reach-sim running as a camera (frames on {namespace}/frame)"
    );
    let mut notifier = reach_ipc::notify::Notifier::ready("publishing frames");
    let mut next_tick = Instant::now();
    let mut unanswered = 0u64;
    while !stop.load(Ordering::Acquire) && sim.time_ns() < duration_ns {
        notifier.tick();
        let _ = ports.commands.update_connections();
        let seq = ports.publish(&mut sim, &mut renderer)?;
        if args.realtime {
            if let Some(c) = ports.newest_command()? {
                apply(&mut sim, &c);
            }
            for _ in 0..steps_per_frame {
                sim.advance();
            }
            next_tick += real_period;
            let now = Instant::now();
            if next_tick > now {
                let _ = wait_until(&ports, next_tick, &stop);
            } else if next_tick + real_period < now {
                next_tick = now;
            }
        } else {
            let asked = Instant::now();
            let mut answer = None;
            while answer.is_none()
                && asked.elapsed() < LOCKSTEP_FRAME_TIMEOUT
                && !stop.load(Ordering::Acquire)
            {
                while let Some(c) = ports.commands.receive().context("receive a command")? {
                    if c.source_seq == seq {
                        answer = Some(*c.payload());
                    }
                }
                if answer.is_none() {
                    let _ = wait_for_event(&ports.command_ready, Duration::from_millis(20));
                }
            }
            match answer {
                Some(c) => apply(&mut sim, &c),
                None => unanswered += 1,
            }
            sim.advance();
        }
    }
    notifier.stopping();
    tracing::info!(
        sim_time_s = sim.time_ns() as f64 * 1e-9,
        frames = sim.tick(),
        unanswered,
        "reach-sim done"
    );
    Ok(())
}

/// Sleeps until `deadline`, woken early only by a stop.
fn wait_until(ports: &Ports, deadline: Instant, stop: &AtomicBool) -> bool {
    loop {
        let now = Instant::now();
        if now >= deadline || stop.load(Ordering::Acquire) {
            return true;
        }
        // Commands are taken at the next frame; the event only shortens waits.
        let _ = wait_for_event(&ports.command_ready, deadline - now);
    }
}

/// `--camera gige`: the robot in real time at the control rate (`--rate`,
/// else the scenario's), its state and the truth published every cycle, the
/// newest command applied each cycle; frames are the GigE Vision device's,
/// paced by its own `AcquisitionFrameRate` and rendered at the pose of the
/// moment (`crate::gige`).
#[cfg(feature = "gige")]
fn run_gige(args: &Args, mut sim: Simulator, renderer: FrameRenderer) -> anyhow::Result<()> {
    use crate::gige::{GigeDevice, Pose};
    use std::sync::Mutex;
    let (namespace, stop, ports) = open_ports(args)?;
    let pose_now = |sim: &Simulator| Pose {
        orientation: sim.robot().orientation,
        position: sim.robot().position,
    };
    let pose = Arc::new(Mutex::new(pose_now(&sim)));
    let device = GigeDevice::start(
        &args.gige_address,
        &args.gige_serial,
        sim.world().clone(),
        renderer,
        Arc::clone(&pose),
    )?;
    let duration_ns = (sim.scenario().duration_s * 1e9) as u64;
    let real_period =
        Duration::from_secs_f64(1.0 / args.rate.unwrap_or(sim.scenario().control.rate_hz));
    let steps = sim.steps_per_tick(true, args.time_scale, real_period);
    tracing::info!(
        scenario = %sim.scenario().name,
        namespace = %namespace,
        address = %args.gige_address,
        "reach-sim running as a GigE Vision camera (Aravis-{}) on {}",
        args.gige_serial,
        args.gige_address
    );
    let mut notifier = reach_ipc::notify::Notifier::ready("serving GigE Vision frames");
    let mut next_tick = Instant::now();
    while !stop.load(Ordering::Acquire) && sim.time_ns() < duration_ns {
        notifier.tick();
        let _ = ports.commands.update_connections();
        let stamp = monotonic_ns();
        let mut robot = ports.robot.loan().context("loan a robot state")?;
        sim.robot_state(stamp, robot.payload_mut());
        robot.send().context("send a robot state")?;
        let mut truth = ports.truth.loan().context("loan truth")?;
        sim.truth(stamp, truth.payload_mut());
        truth.send().context("send truth")?;
        if let Some(c) = ports.newest_command()? {
            apply(&mut sim, &c);
        }
        for _ in 0..steps {
            sim.advance();
        }
        if let Ok(mut p) = pose.lock() {
            *p = pose_now(&sim);
        }
        next_tick += real_period;
        let now = Instant::now();
        if next_tick > now {
            let _ = wait_until(&ports, next_tick, &stop);
        } else if next_tick + real_period < now {
            next_tick = now;
        }
    }
    notifier.stopping();
    let (filled, unsupported) = device.frames();
    drop(device);
    tracing::info!(
        sim_time_s = sim.time_ns() as f64 * 1e-9,
        frames = filled,
        unsupported_format = unsupported,
        "reach-sim done"
    );
    Ok(())
}
