//! reach-cam: camera frames in, sub-pixel stripe profiles out. Acquires
//! each frame from `{ns}/frame` (woken by `{ns}/frame_ready`), checks it,
//! extracts each sheet's profile (`reach_cam::extract`) and publishes the
//! same `StripeSample` as the emulator's peaks on `{ns}/stripe`, stamped at
//! mid-exposure with the frame id as seq, then notifies `{ns}/sample_ready`;
//! reachd runs unchanged. `{ns}/cam_status` carries the counters after each
//! frame. Exit codes: 0 stopped by a signal, 2 bad usage or config, 3 a
//! runtime failure.
//!
//! The loop runs on the main thread, registered with the loop allocator
//! (reach-alloc, the allocator reachd's proof uses): every
//! allocation it makes after start-up is counted, and the counts travel in
//! each status. No logging in the loop (formatting allocates): the summary
//! is logged at exit. WATCHDOG=1 comes from a helper thread while the loop's
//! heartbeat advances.

use anyhow::Context;
use clap::Parser;
use iceoryx2::port::update_connections::UpdateConnections;
use ipc_types::frame::{CamStatus, FRAME_READY_SERVICE, Frame, FrameInfo};
use ipc_types::{Header, MAX_SHEETS, StripeSample, service as leaf};
use reach_alloc as pool_alloc;
use reach_cam::check;
use reach_cam::config::{CamConfig, Source};
use reach_cam::frames::FrameExtraction;
use reach_ipc::ipc::{
    event_service, frame_service, monotonic_ns, node, service, thread_cpu_ns, wait_for_event,
};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

/// Keeps the loop thread off the system heap and counts it (`pool_alloc`).
#[global_allocator]
static ALLOCATOR: pool_alloc::LoopAllocator = pool_alloc::LoopAllocator;

/// Longest wait for a frame before the loop looks at its stop flag.
const WAKE_BOUND: Duration = Duration::from_millis(50);

/// Reach's camera: frames in, sub-pixel stripe profiles out.
#[derive(Debug, Parser)]
#[command(name = "reach-cam", version)]
struct Args {
    /// `shm`, `gige:ADDRESS` or `gige-name:NAME` (overrides the config's `source`).
    #[arg(long)]
    source: Option<String>,
    /// Service namespace (else $REACH_NAMESPACE, else `reach`).
    #[arg(long)]
    namespace: Option<String>,
    /// The config (default: $REACH_CAM_CONFIG, else /etc/reach/cam.toml, else built-in defaults).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print the effective config and exit.
    #[arg(long)]
    print_config: bool,
}

fn main() -> ExitCode {
    let args = match reach_ipc::cli::parse_args::<Args>() {
        Ok(a) => a,
        Err(code) => return code,
    };
    reach_ipc::cli::init_logging();
    let (mut config, from) = match CamConfig::load(args.config.as_deref()) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("reach-cam: config: {e}");
            return ExitCode::from(2);
        }
    };
    if let Some(s) = &args.source {
        config.source.clone_from(s);
    }
    let source = match config.source() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("reach-cam: {e}");
            return ExitCode::from(2);
        }
    };
    if args.print_config {
        match toml::to_string(&config) {
            Ok(t) => print!("{t}"),
            Err(e) => {
                eprintln!("reach-cam: {e}");
                return ExitCode::from(3);
            }
        }
        return ExitCode::SUCCESS;
    }
    if source != Source::Shm && !cfg!(feature = "gige") {
        eprintln!(
            "reach-cam: source `{}`: GigE Vision is not in this build (build reach-cam with `--features gige`, which needs libaravis-dev; only `shm` is here)",
            config.source
        );
        return ExitCode::from(2);
    }
    tracing::info!(config = %from, source = %config.source, "reach-cam starting");
    match run(&args, &config, &source) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("reach-cam: {e:#}");
            ExitCode::from(3)
        }
    }
}

/// Sends WATCHDOG=1 at half the watchdog interval while `heartbeat`
/// advances (off the loop thread: sd_notify formats, which allocates).
fn spawn_watchdog(heartbeat: Arc<AtomicU64>) {
    let Some(interval) = sd_notify::watchdog_enabled() else {
        return;
    };
    let half = interval / 2;
    let _ = std::thread::Builder::new()
        .name("reach-cam-watchdog".into())
        .spawn(move || {
            let mut seen = heartbeat.load(Ordering::Relaxed);
            loop {
                std::thread::sleep(half);
                let now = heartbeat.load(Ordering::Relaxed);
                if now != seen {
                    let _ = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]);
                    seen = now;
                }
            }
        });
}

/// The outputs and the per-frame work, the same for every source.
struct Pipeline<'c> {
    config: &'c CamConfig,
    stripe: iceoryx2::port::publisher::Publisher<ipc::Service, StripeSample, ()>,
    sample_ready: iceoryx2::port::notifier::Notifier<ipc::Service>,
    status: iceoryx2::port::publisher::Publisher<ipc::Service, CamStatus, ()>,
    work: FrameExtraction,
    state: LoopState,
    heap0: u64,
    pool0: u64,
}

use iceoryx2::prelude::ipc;

impl<'c> Pipeline<'c> {
    fn open(
        node: &iceoryx2::node::Node<ipc::Service>,
        namespace: &str,
        config: &'c CamConfig,
    ) -> anyhow::Result<Self> {
        let stripe = service::<StripeSample>(node, namespace, leaf::STRIPE)?
            .publisher_builder()
            .create()
            .context(
                "stripe publisher (is reach-sim running with --camera peaks on this namespace?)",
            )?;
        let sample_ready = event_service(node, namespace, leaf::SAMPLE_READY)?
            .notifier_builder()
            .create()
            .context("sample_ready notifier")?;
        let status = service::<CamStatus>(node, namespace, ipc_types::frame::CAM_STATUS_SERVICE)?
            .publisher_builder()
            .create()
            .context("cam_status publisher")?;
        let _ = stripe.update_connections();
        let _ = status.update_connections();
        let work = FrameExtraction::new(config);
        tracing::info!(
            instruction_set = work.instruction_set(),
            "the extraction runs on {}",
            work.instruction_set()
        );
        Ok(Self {
            config,
            stripe,
            sample_ready,
            status,
            work,
            state: LoopState::default(),
            heap0: 0,
            pool0: 0,
        })
    }

    /// Starts counting the loop's allocations (the calling thread is the loop).
    fn start_loop(&mut self) {
        pool_alloc::register_loop_thread();
        self.heap0 = pool_alloc::heap_allocations_in_loop();
        self.pool0 = pool_alloc::pool_allocations();
    }

    /// Checks one frame, extracts and publishes its profiles (nothing for
    /// an unusable frame, counted under its cause), then the status.
    fn handle(&mut self, info: &FrameInfo, data: Option<&[u8]>) {
        let started = thread_cpu_ns();
        let state = &mut self.state;
        state.counters.frames += 1;
        let (counts, verdict) = self.work.process(info, data);
        state.counters.peaks_too_wide += u64::from(counts.too_wide);
        state.counters.peaks_ambiguous += u64::from(counts.ambiguous);
        state.counters.peaks_masked += u64::from(counts.masked);
        if matches!(
            verdict,
            Ok(()) | Err(check::FrameRejection::Saturated | check::FrameRejection::Empty)
        ) {
            state.peaks = [0; MAX_SHEETS];
            for (s, n) in state
                .peaks
                .iter_mut()
                .enumerate()
                .take(self.config.sheets.len())
            {
                *n = self.work.extractor().peaks(s).len() as u32;
            }
        }
        match verdict {
            Ok(()) => match self.stripe.loan() {
                Ok(mut sample) => {
                    self.work.fill_sample(sample.payload_mut(), info);
                    if sample.send().is_ok() {
                        state.counters.samples_published += 1;
                        let _ = self.sample_ready.notify();
                    } else {
                        state.counters.publish_failures += 1;
                    }
                }
                Err(_) => state.counters.publish_failures += 1,
            },
            Err(why) => why.count(&mut state.counters),
        }
        let took = thread_cpu_ns().saturating_sub(started);
        state.max_extract_ns = state.max_extract_ns.max(took);
        self.publish_status(info.frame_id, info.header.sim_time_ns, took);
    }

    /// Publishes the counters (after a frame, or after a stream event).
    fn publish_status(&mut self, frame_id: u64, sim_time_ns: u64, took: u64) {
        let state = &mut self.state;
        state.counters.loop_heap_allocations = pool_alloc::heap_allocations_in_loop() - self.heap0;
        state.counters.loop_pool_allocations = pool_alloc::pool_allocations() - self.pool0;
        state.seq += 1;
        if let Ok(mut s) = self.status.loan() {
            *s.payload_mut() = CamStatus {
                header: Header::new(state.seq, monotonic_ns(), sim_time_ns),
                frame_id,
                peaks: state.peaks,
                extract_ns: took,
                max_extract_ns: state.max_extract_ns,
                counters: state.counters,
            };
            let _ = s.send();
        }
    }

    fn finish(&self) {
        pool_alloc::unregister_loop_thread();
        let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
        let c = &self.state.counters;
        tracing::info!(
            frames = c.frames,
            published = c.samples_published,
            rejected_size = c.rejected_size,
            rejected_format = c.rejected_format,
            rejected_saturated = c.rejected_saturated,
            rejected_empty = c.rejected_empty,
            rejected_repeated = c.rejected_repeated,
            incomplete_frames = c.incomplete_frames,
            dropped_frames = c.dropped_frames,
            camera_lost = c.camera_lost,
            reconnects = c.reconnects,
            feature_refused = c.feature_refused,
            loop_heap_allocations = c.loop_heap_allocations,
            loop_pool_allocations = c.loop_pool_allocations,
            publish_failures = c.publish_failures,
            max_extract_us = self.state.max_extract_ns / 1000,
            "reach-cam done"
        );
    }
}

fn ready(heartbeat: &Arc<AtomicU64>, what: &str) {
    spawn_watchdog(Arc::clone(heartbeat));
    let _ = sd_notify::notify(&[
        sd_notify::NotifyState::Ready,
        sd_notify::NotifyState::Status(what),
    ]);
}

fn run(args: &Args, config: &CamConfig, source: &Source) -> anyhow::Result<()> {
    let namespace = reach_ipc::ipc::namespace(args.namespace.as_deref());
    let stop = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGTERM, Arc::clone(&stop))?;
    signal_hook::flag::register(signal_hook::consts::SIGINT, Arc::clone(&stop))?;
    let _ = reach_ipc::ipc::cleanup_dead_nodes();
    let node = node("reach-cam")?;
    let pipeline = Pipeline::open(&node, &namespace, config)?;
    match source {
        Source::Shm => run_shm(&node, &namespace, pipeline, &stop),
        #[cfg(feature = "gige")]
        Source::GigeAddress(_) | Source::GigeName(_) => {
            run_gige(&namespace, pipeline, source, &stop)
        }
        #[cfg(not(feature = "gige"))]
        _ => anyhow::bail!("GigE Vision is not in this build"),
    }
}

/// Frames from `{ns}/frame`, woken by `{ns}/frame_ready`.
fn run_shm(
    node: &iceoryx2::node::Node<ipc::Service>,
    namespace: &str,
    mut pipeline: Pipeline<'_>,
    stop: &AtomicBool,
) -> anyhow::Result<()> {
    let frames = frame_service(node, namespace)?
        .subscriber_builder()
        .buffer_size(reach_ipc::ipc::FRAME_BUFFER)
        .create()
        .context("frame subscriber")?;
    let frame_ready = event_service(node, namespace, FRAME_READY_SERVICE)?
        .listener_builder()
        .create()
        .context("frame_ready listener")?;
    let heartbeat = Arc::new(AtomicU64::new(0));
    let _ = frames.update_connections();
    ready(&heartbeat, "extracting");
    tracing::info!(namespace = %namespace, "reach-cam: frames from {namespace}/frame, profiles to {namespace}/stripe");
    pipeline.start_loop();
    while !stop.load(Ordering::Acquire) {
        heartbeat.fetch_add(1, Ordering::Relaxed);
        let _ = wait_for_event(&frame_ready, WAKE_BOUND);
        while let Some(frame) = frames.receive().context("receive a frame")? {
            let f: &Frame = frame.payload();
            pipeline.handle(&f.info, f.data());
        }
    }
    pipeline.finish();
    Ok(())
}

/// Frames from a GigE Vision camera (`reach_cam::gige`). A camera that goes
/// away (control lost, or no frame within `gige.frame_timeout_ms`) is
/// counted and opened again every `gige.reconnect_interval_ms` until it
/// returns; meanwhile nothing is published, so reachd halts on staleness.
/// Opening allocates, so the loop's allocation count pauses while it does.
#[cfg(feature = "gige")]
fn run_gige(
    namespace: &str,
    mut pipeline: Pipeline<'_>,
    source: &Source,
    stop: &AtomicBool,
) -> anyhow::Result<()> {
    use reach_cam::gige::{GigeCamera, Next};
    let config = pipeline.config;
    // Each refused feature is logged by name and counted, at every open.
    let note_refused = |camera: &GigeCamera, counters: &mut ipc_types::frame::CamCounters| {
        for why in camera.refused() {
            tracing::warn!(camera = %camera.name(), "the camera refused a feature: {why}");
        }
        tracing::info!(
            camera = %camera.name(),
            frame_rate_hz = camera.frame_rate_hz(),
            exposure_us = camera.exposure_ns() as f64 * 1e-3,
            "the camera is streaming"
        );
        counters.feature_refused += camera.refused().len() as u64;
    };
    let open = |counters: &mut ipc_types::frame::CamCounters| match GigeCamera::open(source, config)
    {
        Ok(camera) => {
            note_refused(&camera, counters);
            Some(camera)
        }
        Err(e) => {
            tracing::warn!("{e}");
            None
        }
    };
    // The first open must succeed: a wrong name is a configuration error.
    let first = GigeCamera::open(source, config)
        .with_context(|| format!("open the camera of `{}`", config.source))?;
    note_refused(&first, &mut pipeline.state.counters);
    let mut camera = Some(first);
    let heartbeat = Arc::new(AtomicU64::new(0));
    ready(&heartbeat, "extracting");
    tracing::info!(namespace = %namespace, source = %config.source, "reach-cam: frames from the GigE Vision camera, profiles to {namespace}/stripe");
    let frame_timeout = Duration::from_millis(config.gige.frame_timeout_ms);
    let retry = Duration::from_millis(config.gige.reconnect_interval_ms);
    let mut info = FrameInfo::default();
    let mut last_frame = monotonic_ns();
    pipeline.start_loop();
    while !stop.load(Ordering::Acquire) {
        heartbeat.fetch_add(1, Ordering::Relaxed);
        let Some(cam) = camera.as_mut() else {
            // Lost: open again (allocates; not the extraction loop's).
            pool_alloc::unregister_loop_thread();
            std::thread::sleep(retry);
            camera = open(&mut pipeline.state.counters);
            if let Some(c) = camera.as_mut() {
                c.continue_from(pipeline.work.last_frame_id().unwrap_or(0));
                pipeline.state.counters.reconnects += 1;
                pipeline.work.reset();
                last_frame = monotonic_ns();
                tracing::info!(source = %config.source, "the camera is back");
            }
            pipeline.start_loop();
            continue;
        };
        let lost = match cam.next(WAKE_BOUND) {
            Next::Frame(buffer) => {
                last_frame = monotonic_ns();
                let data = cam.describe(&buffer, &mut info);
                info.header = Header::new(info.frame_id, info.exposure_end_ns, 0);
                pipeline.state.counters.dropped_frames += cam.take_dropped();
                pipeline.handle(&info, data);
                cam.give_back(buffer);
                false
            }
            Next::Incomplete(buffer) => {
                last_frame = monotonic_ns();
                cam.give_back(buffer);
                let c = &mut pipeline.state.counters;
                c.frames += 1;
                c.incomplete_frames += 1;
                c.dropped_frames += cam.take_dropped();
                pipeline.publish_status(info.frame_id, 0, 0);
                false
            }
            Next::Nothing => {
                monotonic_ns().saturating_sub(last_frame) > frame_timeout.as_nanos() as u64
            }
            Next::Lost => true,
        };
        if lost {
            pipeline.state.counters.camera_lost += 1;
            pipeline.publish_status(info.frame_id, 0, 0);
            pool_alloc::unregister_loop_thread();
            tracing::warn!(source = %config.source, "the camera is gone; opening it again every {} ms", config.gige.reconnect_interval_ms);
            if let Some(mut c) = camera.take() {
                // Closing a device that does not answer waits out the
                // protocol's timeouts (about 10 s): off the loop's thread.
                c.mark_gone();
                let _ = std::thread::Builder::new()
                    .name("reach-cam-close".into())
                    .spawn(move || drop(c));
            }
            pipeline.start_loop();
        }
    }
    if let Some(c) = camera {
        // Asked to stop: tell the camera so, but a camera that has just
        // gone (not yet noticed) would hold the exit for the protocol's
        // timeouts; wait for it at most CLOSE_BOUND.
        let (done, closed) = std::sync::mpsc::channel();
        let _ = std::thread::Builder::new()
            .name("reach-cam-close".into())
            .spawn(move || {
                drop(c);
                let _ = done.send(());
            });
        if closed.recv_timeout(CLOSE_BOUND).is_err() {
            tracing::warn!("the camera did not answer the stop within {CLOSE_BOUND:?}");
        }
    }
    pipeline.finish();
    Ok(())
}

/// The longest reach-cam waits, when stopping, for the camera to stop.
#[cfg(feature = "gige")]
const CLOSE_BOUND: Duration = Duration::from_secs(2);

/// What the loop keeps between frames.
#[derive(Debug, Default)]
struct LoopState {
    counters: ipc_types::frame::CamCounters,
    peaks: [u32; MAX_SHEETS],
    max_extract_ns: u64,
    seq: u64,
}
