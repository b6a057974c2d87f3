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
use ipc_types::frame::{CamStatus, FRAME_READY_SERVICE, Frame};
use ipc_types::{
    Header, MAX_SHEETS, POINT_WIDTH_UNIT_PX, StripePoint, StripeSample, service as leaf,
};
use reach_alloc as pool_alloc;
use reach_cam::check::{self, Expected};
use reach_cam::config::{CamConfig, Source};
use reach_cam::extract::{Extractor, Image, Region, Scan};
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
    if source != Source::Shm {
        eprintln!(
            "reach-cam: source `{}`: GigE Vision is not in this build (only `shm` is)",
            config.source
        );
        return ExitCode::from(2);
    }
    tracing::info!(config = %from, "reach-cam starting");
    match run(&args, &config) {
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

/// The search region of a config, frame pixels.
fn region(config: &CamConfig) -> Region {
    let c = &config.camera;
    let w = if c.roi.width == 0 {
        c.width - c.roi.x
    } else {
        c.roi.width
    };
    let h = if c.roi.height == 0 {
        c.height - c.roi.y
    } else {
        c.roi.height
    };
    Region {
        x0: c.roi.x as usize,
        x1: (c.roi.x + w) as usize,
        y0: c.roi.y as usize,
        y1: (c.roi.y + h) as usize,
    }
}

/// Writes the extracted profiles into a zeroed stripe sample.
fn fill_sample(
    out: &mut StripeSample,
    frame: &Frame,
    extractor: &Extractor,
    config: &CamConfig,
    full: f32,
) {
    let info = &frame.info;
    out.header = Header::new(
        info.frame_id,
        info.exposure_mid_ns(),
        info.header.sim_time_ns,
    );
    out.sheet_count = config.sheets.len() as u32;
    let (ox, oy) = (info.offset_x as f32, info.offset_y as f32);
    for (s, sheet) in config.sheets.iter().enumerate().take(MAX_SHEETS) {
        let profile = &mut out.sheets[s];
        profile.sheet_id = sheet.id;
        let peaks = extractor.peaks(s);
        profile.point_count = peaks.len() as u32;
        for (dst, p) in profile.points.iter_mut().zip(peaks) {
            let (u, v) = match sheet.scan {
                Scan::Columns => (p.scan as f32, p.centre_px),
                Scan::Rows => (p.centre_px, p.scan as f32),
            };
            *dst = StripePoint {
                u: u + ox,
                v: v + oy,
                intensity: (p.intensity_dn / full).clamp(1e-6, 1.0),
                flags: (p.width_px / POINT_WIDTH_UNIT_PX)
                    .round()
                    .clamp(0.0, 65_535.0) as u32,
            };
        }
    }
}

fn run(args: &Args, config: &CamConfig) -> anyhow::Result<()> {
    let namespace = reach_ipc::ipc::namespace(args.namespace.as_deref());
    let stop = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGTERM, Arc::clone(&stop))?;
    signal_hook::flag::register(signal_hook::consts::SIGINT, Arc::clone(&stop))?;
    let _ = reach_ipc::ipc::cleanup_dead_nodes();
    let node = node("reach-cam")?;
    let frames = frame_service(&node, &namespace)?
        .subscriber_builder()
        .buffer_size(reach_ipc::ipc::FRAME_BUFFER)
        .create()
        .context("frame subscriber")?;
    let frame_ready = event_service(&node, &namespace, FRAME_READY_SERVICE)?
        .listener_builder()
        .create()
        .context("frame_ready listener")?;
    let stripe = service::<StripeSample>(&node, &namespace, leaf::STRIPE)?
        .publisher_builder()
        .create()
        .context(
            "stripe publisher (is reach-sim running with --camera peaks on this namespace?)",
        )?;
    let sample_ready = event_service(&node, &namespace, leaf::SAMPLE_READY)?
        .notifier_builder()
        .create()
        .context("sample_ready notifier")?;
    let status = service::<CamStatus>(&node, &namespace, ipc_types::frame::CAM_STATUS_SERVICE)?
        .publisher_builder()
        .create()
        .context("cam_status publisher")?;

    let full = ((1u32 << config.camera.bit_depth) - 1) as f32;
    let scans: Vec<Scan> = config.sheets.iter().map(|s| s.scan).collect();
    let mut extractor = Extractor::new(config.extraction, &scans, full);
    let expected = Expected {
        pixel_format: config.pixel_code(),
        bit_depth: config.camera.bit_depth,
        width: config.camera.width,
        height: config.camera.height,
    };
    let region = region(config);
    let heartbeat = Arc::new(AtomicU64::new(0));
    spawn_watchdog(Arc::clone(&heartbeat));
    let _ = frames.update_connections();
    let _ = stripe.update_connections();
    let _ = status.update_connections();
    let _ = sd_notify::notify(&[
        sd_notify::NotifyState::Ready,
        sd_notify::NotifyState::Status("extracting"),
    ]);
    tracing::info!(namespace = %namespace, "reach-cam: frames from {namespace}/frame, profiles to {namespace}/stripe");

    let mut state = LoopState::default();
    pool_alloc::register_loop_thread();
    let (heap0, pool0) = (
        pool_alloc::heap_allocations_in_loop(),
        pool_alloc::pool_allocations(),
    );
    while !stop.load(Ordering::Acquire) {
        heartbeat.fetch_add(1, Ordering::Relaxed);
        let _ = wait_for_event(&frame_ready, WAKE_BOUND);
        while let Some(frame) = frames.receive().context("receive a frame")? {
            let started = thread_cpu_ns();
            let f = frame.payload();
            state.counters.frames += 1;
            let verdict = check::header(&f.info, &expected, state.last_frame_id).and_then(|()| {
                let data = f.data().ok_or(check::FrameRejection::Size)?;
                let image = Image::new(
                    data,
                    f.info.width as usize,
                    f.info.height as usize,
                    f.info.stride_bytes as usize,
                    f.info.bit_depth > 8,
                )
                .ok_or(check::FrameRejection::Size)?;
                let counts = extractor.extract(&image, region);
                state.counters.peaks_too_wide += u64::from(counts.too_wide);
                state.counters.peaks_ambiguous += u64::from(counts.ambiguous);
                state.counters.peaks_masked += u64::from(counts.masked);
                state.peaks = [0; MAX_SHEETS];
                for (s, n) in state.peaks.iter_mut().enumerate().take(config.sheets.len()) {
                    *n = extractor.peaks(s).len() as u32;
                }
                check::peaks(&counts, &config.extraction)
            });
            match verdict {
                Ok(()) => {
                    state.last_frame_id = Some(f.info.frame_id);
                    match stripe.loan() {
                        Ok(mut sample) => {
                            fill_sample(sample.payload_mut(), f, &extractor, config, full);
                            if sample.send().is_ok() {
                                state.counters.samples_published += 1;
                                let _ = sample_ready.notify();
                            } else {
                                state.counters.publish_failures += 1;
                            }
                        }
                        Err(_) => state.counters.publish_failures += 1,
                    }
                }
                Err(why) => {
                    if matches!(
                        why,
                        check::FrameRejection::Saturated | check::FrameRejection::Empty
                    ) {
                        state.last_frame_id = Some(f.info.frame_id);
                        // The tracks are no longer trustworthy: search whole.
                        extractor.reset();
                    }
                    why.count(&mut state.counters);
                }
            }
            let took = thread_cpu_ns().saturating_sub(started);
            state.max_extract_ns = state.max_extract_ns.max(took);
            state.counters.loop_heap_allocations = pool_alloc::heap_allocations_in_loop() - heap0;
            state.counters.loop_pool_allocations = pool_alloc::pool_allocations() - pool0;
            state.seq += 1;
            if let Ok(mut s) = status.loan() {
                *s.payload_mut() = CamStatus {
                    header: Header::new(state.seq, monotonic_ns(), f.info.header.sim_time_ns),
                    frame_id: f.info.frame_id,
                    peaks: state.peaks,
                    extract_ns: took,
                    max_extract_ns: state.max_extract_ns,
                    counters: state.counters,
                };
                let _ = s.send();
            }
        }
    }
    pool_alloc::unregister_loop_thread();
    let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
    let c = &state.counters;
    tracing::info!(
        frames = c.frames,
        published = c.samples_published,
        rejected_size = c.rejected_size,
        rejected_format = c.rejected_format,
        rejected_saturated = c.rejected_saturated,
        rejected_empty = c.rejected_empty,
        loop_heap_allocations = c.loop_heap_allocations,
        loop_pool_allocations = c.loop_pool_allocations,
        "reach-cam done"
    );
    Ok(())
}

/// What the loop keeps between frames.
#[derive(Debug, Default)]
struct LoopState {
    counters: ipc_types::frame::CamCounters,
    last_frame_id: Option<u64>,
    peaks: [u32; MAX_SHEETS],
    max_extract_ns: u64,
    seq: u64,
}
