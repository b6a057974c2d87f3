//! reach-rec: records every stream of a namespace into one MCAP file for
//! Foxglove (architecture.md, reach-rec), and replays recordings
//! (`reach-rec replay RUN.mcap`, also reached as `reach replay`).
//!
//! Exit codes: 0 done, 1 replay found differing commands or answers, 2 bad usage or an
//! unreadable file, 3 a runtime failure.

use anyhow::Context;
use clap::{Parser, Subcommand};
use iceoryx2::port::update_connections::UpdateConnections;
use ipc_types::frame::Frame;
use ipc_types::{
    ControlRecord, RobotState, ServoStatus, SimTruth, StripeSample, TwistCommand, service as leaf,
};
use reach_ipc::ipc::{frame_service, service};
use reach_rec::camera::{
    CapturedFrame, Decimator, FRAME_BUFFERS, FrameGaps, FrameTally, ImageRate,
};
use reach_rec::recorder::{Recorder, RecordingInfo, STREAMS};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// Reach's MCAP recorder and replay.
#[derive(Debug, Parser)]
#[command(name = "reach-rec", version)]
struct Args {
    #[command(subcommand)]
    command: Option<Cmd>,
    /// Output file.
    #[arg(long, default_value = "run.mcap")]
    out: PathBuf,
    /// Service namespace (else $REACH_NAMESPACE, else `reach`).
    #[arg(long)]
    namespace: Option<String>,
    /// Start a new numbered file (run.1.mcap, ...) past this many bytes.
    #[arg(long)]
    max_bytes: Option<u64>,
    /// The scenario TOML (for the 3D scene), stored in the file.
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// reachd's effective config TOML, stored in the file for replay.
    #[arg(long)]
    daemon_config: Option<PathBuf>,
    /// reach-cam's config TOML, stored in the file: with every frame
    /// recorded (`--image-rate full`), replay extracts the stripe again.
    #[arg(long)]
    cam_config: Option<PathBuf>,
    /// Also serve every channel live over the Foxglove WebSocket protocol
    /// (Foxglove: Open connection → ws://ADDR); ADDR defaults to
    /// 127.0.0.1:8765, port 0 picks a free one.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = "127.0.0.1:8765")]
    live: Option<String>,
    /// Camera frames (`{ns}/frame`) recorded per second of the frames' own
    /// time as `/camera/image`, or `full` for every frame (replay from
    /// frames needs it). Frames are recorded only where a camera publishes them.
    #[arg(long, value_name = "HZ|full", default_value = "10")]
    image_rate: ImageRate,
    /// Test hook: sleep this many µs after each message (a slow disk).
    #[arg(long, hide = true)]
    throttle_us: Option<u64>,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Replay a recording through the servo and compare every command.
    Replay {
        /// The recording.
        file: PathBuf,
    },
}

fn main() -> ExitCode {
    let args = match reach_ipc::cli::parse_args::<Args>() {
        Ok(a) => a,
        Err(code) => return code,
    };
    reach_ipc::cli::init_logging();
    // MCAP chunks (megabytes, compressed and freed every second) in their
    // own mappings, so their memory goes back to the system each time
    // instead of fragmenting the heap (the soak's RSS growth).
    if !reach_rt::realtime::return_large_blocks(LARGE_BLOCK) {
        tracing::warn!(
            "the allocator refused M_MMAP_THRESHOLD; RSS may creep up over long recordings"
        );
    }
    if let Some(Cmd::Replay { file }) = &args.command {
        return replay(file);
    }
    match record(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("reach-rec: {e:#}");
            ExitCode::from(3)
        }
    }
}

fn replay(file: &PathBuf) -> ExitCode {
    let bytes = match std::fs::read(file) {
        Ok(b) => b,
        Err(e) => {
            eprintln!("reach replay: {}: {e}", file.display());
            return ExitCode::from(2);
        }
    };
    let result = reach_rec::replay::read(&bytes).and_then(|r| reach_rec::replay::replay(&r));
    match result {
        Ok(r) => {
            if r.frames_missing > 0 {
                println!(
                    "the recording lacks {} camera frames (record with --image-rate full): its stripe samples are replayed as recorded",
                    r.frames_missing
                );
            }
            if r.frames > 0 {
                println!(
                    "extracted {} recorded frames again: {} stripe samples differ",
                    r.frames, r.samples_differ
                );
            }
            println!("replayed {} ticks: {} commands differ", r.ticks, r.differ);
            println!(
                "applied {} control requests: {} answers differ",
                r.requests, r.answers_differ
            );
            if r.overridden > 0 {
                println!(
                    "({} commands were safety overrides and not compared)",
                    r.overridden
                );
            }
            if r.matches() {
                ExitCode::SUCCESS
            } else {
                ExitCode::from(1)
            }
        }
        Err(e) => {
            eprintln!("reach replay: {}: {e}", file.display());
            ExitCode::from(2)
        }
    }
}

fn record(args: &Args) -> anyhow::Result<()> {
    let namespace = reach_ipc::ipc::namespace(args.namespace.as_deref());
    let read = |p: &Option<PathBuf>| -> anyhow::Result<Option<String>> {
        p.as_ref()
            .map(|p| std::fs::read_to_string(p).with_context(|| p.display().to_string()))
            .transpose()
    };
    let info = RecordingInfo {
        namespace: namespace.clone(),
        reachd_config: read(&args.daemon_config)?,
        cam_config: read(&args.cam_config)?,
        scenario: read(&args.scenario)?,
    };
    let stop = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGTERM, Arc::clone(&stop))?;
    signal_hook::flag::register(signal_hook::consts::SIGINT, Arc::clone(&stop))?;
    let _ = reach_ipc::ipc::cleanup_dead_nodes();
    let live = args
        .live
        .as_deref()
        .map(reach_rec::live::Live::start)
        .transpose()?;
    if let Some(l) = &live {
        tracing::info!(address = %l.address(), "serving live: Foxglove → Open connection → ws://{}", l.address());
    }
    let mut rec = Recorder::create(&args.out, args.max_bytes, info, live)?;
    let tally = Arc::new(FrameTally::default());
    rec.set_frame_tally(Arc::clone(&tally));
    // A receive thread drains the subscribers into a bounded queue, so that
    // compressing and writing a chunk (milliseconds) never lets the
    // shared-memory buffers overflow; only a writer that stays behind for
    // longer than the queue lasts shows up, as counted gaps.
    let (tx, rx) = std::sync::mpsc::sync_channel::<Message>(QUEUE);
    // Stripe boxes go back to the receive thread once written, so ~32 KiB
    // blocks are not allocated on one thread and freed on another for ever
    // (which grew the allocator's arenas in the soak).
    let spare = Arc::new(crossbeam_queue::ArrayQueue::<Box<StripeSample>>::new(
        SPARE_STRIPES,
    ));
    // Frame buffers likewise: at most FRAME_BUFFERS exist, and a due frame
    // finding none free is counted, not waited for.
    let spare_frames = Arc::new(crossbeam_queue::ArrayQueue::<Box<CapturedFrame>>::new(
        FRAME_BUFFERS,
    ));
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<anyhow::Result<()>>();
    let receiver = {
        let pools = Pools {
            stripes: Arc::clone(&spare),
            frames: Arc::clone(&spare_frames),
            tally: Arc::clone(&tally),
            image_rate: args.image_rate,
        };
        let (stop, namespace) = (Arc::clone(&stop), namespace.clone());
        std::thread::Builder::new()
            .name("reach-rec-rx".into())
            .spawn(move || receive(&namespace, &stop, &tx, &ready_tx, &pools))?
    };
    ready_rx
        .recv()
        .unwrap_or_else(|_| Err(anyhow::anyhow!("the receive thread ended at start")))?;
    tracing::info!(out = %args.out.display(), namespace = %namespace, "recording");
    let throttle = args.throttle_us.map(Duration::from_micros);
    let mut notifier = reach_ipc::notify::Notifier::ready("recording");
    loop {
        notifier.tick();
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(m) => {
                match m {
                    Message::Stripe(s) => {
                        rec.stripe(&s)?;
                        let _ = spare.push(s);
                    }
                    Message::Robot(r) => rec.robot(&r)?,
                    Message::Command(c) => rec.command(&c)?,
                    Message::Status(s) => rec.status(&s)?,
                    Message::Truth(t) => rec.truth(&t)?,
                    Message::Control(r) => rec.control(&r)?,
                    Message::Frame(mut f) => {
                        rec.image(&mut f)?;
                        let _ = spare_frames.push(f);
                    }
                }
                if let Some(t) = throttle {
                    std::thread::sleep(t);
                }
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
        }
        rec.maintain()?;
    }
    receiver
        .join()
        .map_err(|_| anyhow::anyhow!("the receive thread panicked"))??;
    notifier.stopping();
    let files = rec.files().to_vec();
    let stats = rec.finish()?;
    for (name, s) in STREAMS.iter().zip(stats) {
        tracing::info!(stream = name, count = s.count, gaps = s.gaps, "recorded");
    }
    if tally.seen.load(Ordering::Relaxed) > 0 {
        let counts = tally.entries();
        tracing::info!(frames = ?counts, "camera frames");
    }
    tracing::info!(files = ?files, "recording finished");
    Ok(())
}

/// Messages queued between the receive thread and the writer: at most
/// this many (stripe samples are boxed: ~32 KiB each at full capacity).
const QUEUE: usize = 4096;

/// Allocations from this size up get their own mapping (see
/// `reach_rt::realtime::return_large_blocks`).
const LARGE_BLOCK: usize = 128 * 1024;

/// Written stripe boxes kept for reuse.
const SPARE_STRIPES: usize = 256;

/// One received message, copied out of shared memory. Statuses stay
/// inline (half a KiB, one per tick): boxing them would allocate on the
/// receive thread for every one.
#[allow(clippy::large_enum_variant)]
enum Message {
    Stripe(Box<StripeSample>),
    Robot(RobotState),
    Command(TwistCommand),
    Status(ServoStatus),
    Truth(SimTruth),
    /// Rare (an operator's request), so boxed.
    Control(Box<ControlRecord>),
    /// A camera frame due for recording, its pixels copied out.
    Frame(Box<CapturedFrame>),
}

/// What the receive thread shares with the writer.
struct Pools {
    /// Written stripe boxes, back for reuse.
    stripes: Arc<crossbeam_queue::ArrayQueue<Box<StripeSample>>>,
    /// Written frame buffers, back for reuse.
    frames: Arc<crossbeam_queue::ArrayQueue<Box<CapturedFrame>>>,
    /// The frames' counts.
    tally: Arc<FrameTally>,
    image_rate: ImageRate,
}

/// The receive thread's side of `{ns}/frame`: which frames are due, how
/// many buffers exist, the seq range seen.
struct FrameIntake {
    decimator: Decimator,
    buffers: usize,
    gaps: FrameGaps,
}

impl FrameIntake {
    /// Takes one received frame: counts it, and copies it out if it is due,
    /// consistent and a buffer is free.
    fn take(&mut self, frame: &Frame, pools: &Pools) -> Option<Box<CapturedFrame>> {
        let tally = &pools.tally;
        tally.seen.fetch_add(1, Ordering::Relaxed);
        let gap = self.gaps.see(frame.info.header.seq);
        if gap > 0 {
            tally.gaps.fetch_add(gap, Ordering::Relaxed);
        }
        if !self.decimator.take(frame.info.header.sim_time_ns) {
            tally.skipped.fetch_add(1, Ordering::Relaxed);
            return None;
        }
        if let Err(why) = reach_rec::camera::encoding(&frame.info) {
            tally.reject(why);
            return None;
        }
        let mut buffer = match pools.frames.pop() {
            Some(b) => b,
            None if self.buffers < FRAME_BUFFERS => {
                self.buffers += 1;
                Box::default()
            }
            None => {
                tally.dropped_busy.fetch_add(1, Ordering::Relaxed);
                return None;
            }
        };
        match buffer.copy_from(frame) {
            Ok(()) => Some(buffer),
            Err(why) => {
                tally.reject(why);
                let _ = pools.frames.push(buffer);
                None
            }
        }
    }
}

/// The frame subscriber, or none (with a warning) where the service cannot
/// be opened: the other streams are recorded all the same.
fn frame_subscriber(
    node: &iceoryx2::node::Node<iceoryx2::prelude::ipc::Service>,
    namespace: &str,
) -> Option<iceoryx2::port::subscriber::Subscriber<iceoryx2::prelude::ipc::Service, Frame, ()>> {
    let subscriber = frame_service(node, namespace)
        .map_err(|e| anyhow::anyhow!("{e}"))
        .and_then(|s| {
            s.subscriber_builder()
                .buffer_size(reach_ipc::ipc::FRAME_BUFFER_RECORDER)
                .create()
                .map_err(|e| anyhow::anyhow!("{e:?}"))
        });
    match subscriber {
        Ok(s) => Some(s),
        Err(e) => {
            tracing::warn!("camera frames are not recorded: {namespace}/frame: {e}");
            None
        }
    }
}

/// The receive thread: subscribes to every stream and queues what arrives
/// until stop, then drains what is left and ends.
fn receive(
    namespace: &str,
    stop: &AtomicBool,
    tx: &std::sync::mpsc::SyncSender<Message>,
    ready: &std::sync::mpsc::Sender<anyhow::Result<()>>,
    pools: &Pools,
) -> anyhow::Result<()> {
    let ports = (|| -> anyhow::Result<_> {
        let node = reach_ipc::ipc::node("reach-rec")?;
        let buffer = reach_ipc::ipc::SUBSCRIBER_MAX_BUFFER;
        macro_rules! sub {
            ($t:ty, $leaf:expr, $what:literal) => {
                service::<$t>(&node, namespace, $leaf)?
                    .subscriber_builder()
                    .buffer_size(buffer)
                    .create()
                    .context($what)?
            };
        }
        let stripe = sub!(StripeSample, leaf::STRIPE, "stripe");
        let robot = sub!(RobotState, leaf::ROBOT_STATE, "robot_state");
        let command = sub!(TwistCommand, leaf::COMMAND, "command");
        let status = sub!(ServoStatus, leaf::STATUS, "status");
        let truth = sub!(SimTruth, leaf::TRUTH, "truth");
        let control = sub!(ControlRecord, leaf::CONTROL_LOG, "control_log");
        let frames = frame_subscriber(&node, namespace);
        Ok((node, stripe, robot, command, status, truth, control, frames))
    })();
    let (_node, stripe, robot, command, status, truth, control, frames) = match ports {
        Ok(p) => {
            let _ = ready.send(Ok(()));
            p
        }
        Err(e) => {
            let _ = ready.send(Err(e));
            return Ok(());
        }
    };
    let send = |m: Message| {
        tx.send(m)
            .map_err(|_| anyhow::anyhow!("the writer stopped"))
    };
    let mut intake = FrameIntake {
        decimator: Decimator::new(pools.image_rate),
        buffers: 0,
        gaps: FrameGaps::default(),
    };
    // Every frame waiting in the subscriber's queue, each looked at in
    // shared memory and copied out only if it is recorded.
    let mut drain_frames = |n: &mut u64| -> anyhow::Result<()> {
        let Some(frames) = &frames else {
            return Ok(());
        };
        while let Ok(Some(f)) = frames.receive() {
            *n += 1;
            if let Some(captured) = intake.take(f.payload(), pools) {
                drop(f);
                send(Message::Frame(captured))?;
            }
        }
        Ok(())
    };
    loop {
        let stopping = stop.load(Ordering::Acquire);
        let mut n = 0u64;
        let _ = stripe.update_connections();
        drain_frames(&mut n)?;
        while let Ok(Some(s)) = stripe.receive() {
            // reach-cam publishes a frame's sample after the frame reached
            // every subscriber: taking the frames first keeps each recorded
            // image ahead of its peaks in the queue.
            drain_frames(&mut n)?;
            let mut b = pools.stripes.pop().unwrap_or_default();
            *b = *s.payload();
            send(Message::Stripe(b))?;
            n += 1;
        }
        while let Ok(Some(s)) = robot.receive() {
            send(Message::Robot(*s.payload()))?;
            n += 1;
        }
        while let Ok(Some(s)) = command.receive() {
            send(Message::Command(*s.payload()))?;
            n += 1;
        }
        while let Ok(Some(s)) = status.receive() {
            send(Message::Status(*s.payload()))?;
            n += 1;
        }
        while let Ok(Some(s)) = truth.receive() {
            send(Message::Truth(*s.payload()))?;
            n += 1;
        }
        while let Ok(Some(s)) = control.receive() {
            send(Message::Control(Box::new(*s.payload())))?;
            n += 1;
        }
        if stopping && n == 0 {
            return Ok(());
        }
        if n == 0 {
            std::thread::sleep(Duration::from_micros(300));
        }
    }
}
