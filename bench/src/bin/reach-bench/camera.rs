//! `reach-bench camera`: reach-cam's stripe extraction (issue 24) measured
//! against the camera renderer's truth, timed against a memory floor, then
//! the cell from images (`camera_cell`).
//!
//! Accuracy: frames of the workcell rendered by reach-sim's `FrameRenderer`
//! at poses around the goal; every estimator (the shipped one from
//! `config/cam.toml`, then argmax, 3-point parabola, 3-point Gaussian, each
//! with the shipped settings otherwise) extracts the *same* frames, and each
//! peak is compared with the centre the renderer drew on that scan line
//! (its `LineTruth`, computed by the renderer, never by the extractor).
//! Scan lines within the crossing mask of the cross-hair are left out on
//! both sides (the extractor drops them by design). A peak where nothing
//! was drawn is counted as spurious, not averaged.
//!
//! Time: the shipped extractor as reach-cam calls it (`Image::new`,
//! `Extractor::extract` with its tracking windows, `check::peaks`) over a
//! smooth sequence of frames, beside a floor measured in the same run: one
//! pass summing every byte of the same frames (memory-bound, what any
//! extractor must at least read). Each series gets its own pass over all
//! frames (more than the caches hold), the passes interleaved.

use crate::stats::Series;
use ipc_types::MAX_SHEETS;
use ipc_types::frame::LineTruth;
use nalgebra::{UnitQuaternion, Vector3};
use reach_cam::config::CamConfig;
use reach_cam::extract::{Estimator, ExtractSettings, Extractor, Image, Region, Scan};
use reach_sim::Simulator;
use reach_sim::camera::{FrameRenderer, LaserImage, SensorConfig};
use reach_sim::rng::Rng;
use reach_sim::scenario::Scenario;
use std::hint::black_box;
use std::time::Instant;

/// The shipped reach-cam config (the file reach-cam is given by the tests
/// and the units), parsed by reach-cam's own loader.
pub fn shipped_config() -> Result<CamConfig, String> {
    CamConfig::from_toml(include_str!("../../../../config/cam.toml"))
        .map_err(|e| format!("config/cam.toml: {e}"))
}

/// A rendered frame and where its lines were drawn.
struct Frame {
    pixels: Vec<u8>,
    truth: Box<[LineTruth; MAX_SHEETS]>,
}

const WIDTH: usize = 640;
const HEIGHT: usize = 480;

fn full_frame() -> Region {
    Region {
        x0: 0,
        x1: WIDTH,
        y0: 0,
        y1: HEIGHT,
    }
}

/// A pose near the goal (the world frame is the goal camera frame).
fn random_pose(rng: &mut Rng) -> (UnitQuaternion<f64>, Vector3<f64>) {
    let q = UnitQuaternion::from_scaled_axis(Vector3::new(
        rng.range(-0.05, 0.05),
        rng.range(-0.05, 0.05),
        rng.range(-0.3, 0.3),
    ));
    let c = Vector3::new(
        rng.range(-0.02, 0.02),
        rng.range(-0.02, 0.02),
        rng.range(-0.03, 0.03),
    );
    (q, c)
}

fn workcell() -> Result<(Scenario, Simulator), String> {
    let s = Scenario::load("workcell", None).map_err(|e| e.to_string())?;
    let sim = Simulator::new(s.clone()).map_err(|e| e.to_string())?;
    Ok((s, sim))
}

/// `n` frames at independent random poses (the same poses for every
/// imaging condition: same pose seed), rendered with `laser` and `sensor`.
fn render_random(
    n: usize,
    laser: &LaserImage,
    sensor: &SensorConfig,
    noise_seed: u64,
) -> Result<Vec<Frame>, String> {
    let (s, sim) = workcell()?;
    let mut renderer = FrameRenderer::new(&s, noise_seed).map_err(|e| e.to_string())?;
    renderer
        .set_imaging(laser.clone(), sensor.clone())
        .map_err(|e| e.to_string())?;
    let mut poses = Rng::new(11);
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let (q, c) = random_pose(&mut poses);
        let mut pixels = vec![0u8; renderer.data_bytes()];
        renderer.render(sim.world(), &q, &c, &mut pixels);
        out.push(Frame {
            pixels,
            truth: Box::new(*renderer.lines()),
        });
    }
    Ok(out)
}

/// `n` frames along a smooth path between two poses near the goal, at the
/// workcell's default imaging: what reach-cam sees frame after frame.
fn render_path(n: usize) -> Result<Vec<Frame>, String> {
    let (s, sim) = workcell()?;
    let mut renderer = FrameRenderer::new(&s, 3).map_err(|e| e.to_string())?;
    let mut poses = Rng::new(5);
    let (q0, c0) = random_pose(&mut poses);
    let (q1, c1) = random_pose(&mut poses);
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        let f = k as f64 / (n.max(2) - 1) as f64;
        let q = q0.slerp(&q1, f);
        let c = c0.lerp(&c1, f);
        let mut pixels = vec![0u8; renderer.data_bytes()];
        renderer.render(sim.world(), &q, &c, &mut pixels);
        out.push(Frame {
            pixels,
            truth: Box::new(*renderer.lines()),
        });
    }
    Ok(out)
}

/// Errors of one estimator on one set of frames.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct Errors {
    pub rms_px: f64,
    pub p50_px: f64,
    pub p95_px: f64,
    pub max_px: f64,
    /// Peaks compared with a drawn centre.
    pub peaks: usize,
    /// Peaks on scan lines where nothing was drawn.
    pub spurious: usize,
    /// Drawn scan lines (outside the crossing mask) that got a peak.
    pub found_fraction: f64,
    /// The largest mean signed error over tenths of the drawn centre's
    /// sub-pixel phase (pixel locking): the error a line at rest keeps.
    pub phase_bias_px: f64,
}

/// Where the two drawn lines cross, (u, v), if they do.
fn crossing(lines: &[LineTruth; MAX_SHEETS]) -> Option<(f64, f64)> {
    (0..HEIGHT).find_map(|v| {
        let u = lines[0].centre_px[v];
        let ui = u.round();
        (u.is_finite()
            && (0.0..WIDTH as f32).contains(&ui)
            && (lines[1].centre_px[ui as usize] - v as f32).abs() < 1.0)
            .then_some((f64::from(u), v as f64))
    })
}

/// Extracts every frame with `settings` (each frame on its own: the poses
/// are unrelated) and compares the peaks with the drawn centres.
fn errors(frames: &[Frame], settings: ExtractSettings, scans: &[Scan]) -> Errors {
    let mut extractor = Extractor::new(settings, scans, 255.0);
    let exclude = settings.crossing_mask_px + 2.0;
    let mut e: Vec<f64> = Vec::new();
    // Signed errors by the drawn centre's sub-pixel phase (tenths of a
    // pixel): the part of the error that does not average away.
    let mut by_phase = [(0.0f64, 0usize); PHASE_BINS];
    let (mut drawn, mut found, mut spurious) = (0usize, 0usize, 0usize);
    for frame in frames {
        let Some(image) = Image::new(&frame.pixels, WIDTH, HEIGHT, WIDTH, false) else {
            continue;
        };
        extractor.reset();
        let _ = extractor.extract(&image, full_frame());
        let cross = crossing(&frame.truth);
        for (s, &scan) in scans.iter().enumerate() {
            let truth = &frame.truth[s];
            let near_crossing = |i: usize| {
                cross.is_some_and(|(u, v)| {
                    let at = if scan == Scan::Rows { v } else { u };
                    (i as f64 - at).abs() < exclude
                })
            };
            drawn += (0..truth.scan_count as usize)
                .filter(|&i| truth.centre_px[i].is_finite() && !near_crossing(i))
                .count();
            for p in extractor.peaks(s) {
                let i = p.scan as usize;
                if near_crossing(i) {
                    continue;
                }
                let t = truth.centre_px[i];
                if t.is_finite() {
                    found += 1;
                    let d = f64::from(p.centre_px - t);
                    e.push(d.abs());
                    let phase = f64::from(t + 0.5) - f64::from(t + 0.5).floor();
                    let bin =
                        &mut by_phase[((phase * PHASE_BINS as f64) as usize).min(PHASE_BINS - 1)];
                    bin.0 += d;
                    bin.1 += 1;
                } else {
                    spurious += 1;
                }
            }
        }
    }
    e.sort_by(f64::total_cmp);
    if e.is_empty() {
        return Errors::default();
    }
    let at = |q: f64| e[((e.len() - 1) as f64 * q).round() as usize];
    Errors {
        rms_px: (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt(),
        p50_px: at(0.5),
        p95_px: at(0.95),
        max_px: e[e.len() - 1],
        peaks: e.len(),
        spurious,
        found_fraction: found as f64 / drawn.max(1) as f64,
        phase_bias_px: by_phase
            .iter()
            .filter(|b| b.1 > 0)
            .map(|b| (b.0 / b.1 as f64).abs())
            .fold(0.0, f64::max),
    }
}

/// Sub-pixel phase bins of the bias measure.
const PHASE_BINS: usize = 10;

/// The estimators compared: the shipped one first.
pub fn estimators(shipped: Estimator) -> Vec<Estimator> {
    let mut v = vec![shipped];
    for e in [
        Estimator::Argmax,
        Estimator::Parabola,
        Estimator::Gaussian,
        Estimator::Cog,
        Estimator::Refined,
    ] {
        if !v.contains(&e) {
            v.push(e);
        }
    }
    v
}

pub fn estimator_name(e: Estimator) -> &'static str {
    match e {
        Estimator::Refined => "refined",
        Estimator::Cog => "cog",
        Estimator::Gaussian => "gaussian",
        Estimator::Parabola => "parabola",
        Estimator::Argmax => "argmax",
    }
}

/// One imaging condition and every estimator's errors on its frames.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Condition {
    pub width_px: f64,
    pub peak_dn: f64,
    pub ambient_dn: f64,
    pub read_noise_dn: f64,
    /// peak / read noise σ.
    pub snr: f64,
    pub frames: usize,
    /// (estimator, errors), the shipped estimator first.
    pub errors: Vec<(&'static str, Errors)>,
}

/// Accuracy over the SNR sweep (line σ fixed) and the width sweep (noise fixed).
#[derive(Debug, Clone, serde::Serialize)]
pub struct Accuracy {
    pub shipped: &'static str,
    pub default_condition: Condition,
    pub snr_sweep: Vec<Condition>,
    pub width_sweep: Vec<Condition>,
}

/// Read noise σ (DN) of the SNR sweep; the workcell's default is 2 DN.
const NOISE_SWEEP_DN: [f64; 7] = [0.5, 1.0, 2.0, 4.0, 8.0, 12.0, 16.0];
/// Line σ (px) of the width sweep; the default is 1.5 px.
const WIDTH_SWEEP_PX: [f64; 7] = [0.6, 0.8, 1.0, 1.5, 2.0, 2.5, 3.0];

fn condition(
    frames_per: usize,
    laser: &LaserImage,
    sensor: &SensorConfig,
    config: &CamConfig,
) -> Result<Condition, String> {
    let frames = render_random(frames_per, laser, sensor, 7)?;
    let scans: Vec<Scan> = config.sheets.iter().map(|s| s.scan).collect();
    let errors = estimators(config.extraction.estimator)
        .into_iter()
        .map(|est| {
            let settings = ExtractSettings {
                estimator: est,
                ..config.extraction
            };
            (estimator_name(est), errors(&frames, settings, &scans))
        })
        .collect();
    Ok(Condition {
        width_px: laser.width_px,
        peak_dn: laser.peak_dn,
        ambient_dn: sensor.ambient_dn,
        read_noise_dn: sensor.read_noise_dn,
        snr: laser.peak_dn / sensor.read_noise_dn.max(1e-9),
        frames: frames_per,
        errors,
    })
}

/// The accuracy part, `frames_per` frames per condition.
pub fn accuracy(frames_per: usize, config: &CamConfig) -> Result<Accuracy, String> {
    let (laser, sensor) = (LaserImage::default(), SensorConfig::default());
    let default_condition = condition(frames_per, &laser, &sensor, config)?;
    let mut snr_sweep = Vec::new();
    for noise in NOISE_SWEEP_DN {
        let sensor = SensorConfig {
            read_noise_dn: noise,
            ..SensorConfig::default()
        };
        snr_sweep.push(condition(frames_per, &laser, &sensor, config)?);
    }
    let mut width_sweep = Vec::new();
    for width in WIDTH_SWEEP_PX {
        let laser = LaserImage {
            width_px: width,
            ..LaserImage::default()
        };
        width_sweep.push(condition(frames_per, &laser, &sensor, config)?);
    }
    Ok(Accuracy {
        shipped: estimator_name(config.extraction.estimator),
        default_condition,
        snr_sweep,
        width_sweep,
    })
}

/// One frame's bytes summed: every byte read once, nothing else. The sum
/// is returned through `black_box`, so the pass cannot be removed.
#[inline(never)]
fn floor_pass(bytes: &[u8]) -> u64 {
    let bytes = black_box(bytes);
    // Wrapping u32 lanes vectorise (the release profile keeps overflow
    // checks, which would make a plain `sum` a checked, scalar loop); a
    // 640×480 frame sums to < 2^32.
    let sum = bytes
        .iter()
        .fold(0u32, |acc, &b| acc.wrapping_add(u32::from(b)));
    black_box(u64::from(sum))
}

/// The timing of one region: per-frame series and back-to-back throughput.
#[derive(Debug, Clone)]
pub struct RegionTiming {
    pub name: String,
    pub region: Region,
    pub tracked: Series,
    pub untracked: Series,
    pub floor: Series,
    /// Frames per second, one core, tracked extraction back to back.
    pub fps_tracked: f64,
    pub fps_untracked: f64,
    pub fps_floor: f64,
    /// Peaks per frame, tracked (mean).
    pub peaks_per_frame: f64,
}

/// Times `frames` (played forwards, then backwards, so every frame is
/// tracked from its neighbour) over `passes` rounds of each series.
fn time_region(
    name: &str,
    frames: &[Frame],
    region: Region,
    config: &CamConfig,
    passes: usize,
) -> RegionTiming {
    let scans: Vec<Scan> = config.sheets.iter().map(|s| s.scan).collect();
    let mut tracked = Extractor::new(config.extraction, &scans, 255.0);
    let mut untracked = Extractor::new(config.extraction, &scans, 255.0);
    let roi_bytes = region.y0 * WIDTH..region.y1 * WIDTH;
    let mut out = RegionTiming {
        name: name.to_string(),
        region,
        tracked: Series::new(&format!(
            "{name}: shipped extractor, tracked (as reach-cam runs it)"
        )),
        untracked: Series::new(&format!(
            "{name}: shipped extractor, windows reset (whole-ROI search)"
        )),
        floor: Series::new(&format!("{name}: floor: sum of every byte of the ROI")),
        fps_tracked: 0.0,
        fps_untracked: 0.0,
        fps_floor: 0.0,
        peaks_per_frame: 0.0,
    };
    let order: Vec<usize> = (0..frames.len()).chain((0..frames.len()).rev()).collect();
    let (mut t_tracked, mut t_untracked, mut t_floor, mut n) = (0.0, 0.0, 0.0, 0usize);
    let mut peaks = 0u64;
    // One warm-up round, not recorded.
    for pass in 0..=passes {
        let record = pass > 0;
        let started = Instant::now();
        for &k in &order {
            let t0 = Instant::now();
            let s = floor_pass(&frames[k].pixels[roi_bytes.clone()]);
            let dt = t0.elapsed();
            black_box(s);
            if record {
                out.floor.push(dt.as_nanos() as i64);
            }
        }
        let floor_s = started.elapsed().as_secs_f64();
        let started = Instant::now();
        for &k in &order {
            let t0 = Instant::now();
            let verdict = Image::new(&frames[k].pixels, WIDTH, HEIGHT, WIDTH, false).map(|image| {
                let counts = tracked.extract(&image, region);
                (
                    counts.found,
                    reach_cam::check::peaks(&counts, &config.extraction),
                )
            });
            let dt = t0.elapsed();
            let verdict = black_box(verdict);
            if record {
                out.tracked.push(dt.as_nanos() as i64);
                peaks += verdict.map_or(0, |(found, _)| u64::from(found));
            }
        }
        let tracked_s = started.elapsed().as_secs_f64();
        let started = Instant::now();
        for &k in &order {
            let t0 = Instant::now();
            untracked.reset();
            let counts = Image::new(&frames[k].pixels, WIDTH, HEIGHT, WIDTH, false)
                .map(|image| untracked.extract(&image, region));
            let dt = t0.elapsed();
            black_box(counts);
            if record {
                out.untracked.push(dt.as_nanos() as i64);
            }
        }
        let untracked_s = started.elapsed().as_secs_f64();
        if record {
            t_floor += floor_s;
            t_tracked += tracked_s;
            t_untracked += untracked_s;
            n += order.len();
        }
    }
    out.fps_tracked = n as f64 / t_tracked;
    out.fps_untracked = n as f64 / t_untracked;
    out.fps_floor = n as f64 / t_floor;
    out.peaks_per_frame = peaks as f64 / n.max(1) as f64;
    out
}

/// The timing part: `frames` frames along a path, `passes` rounds, at the
/// whole 640×480 frame and at a 640×128 ROI around the image's centre.
pub fn timing(
    frames: usize,
    passes: usize,
    config: &CamConfig,
) -> Result<Vec<RegionTiming>, String> {
    let path = render_path(frames)?;
    let roi = Region {
        x0: 0,
        x1: WIDTH,
        y0: HEIGHT / 2 - 64,
        y1: HEIGHT / 2 + 64,
    };
    Ok(vec![
        time_region("640×480", &path, full_frame(), config, passes),
        time_region("640×128 ROI", &path, roi, config, passes),
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_floor_reads_every_byte() {
        let mut bytes = vec![1u8; 640 * 480];
        assert_eq!(floor_pass(&bytes), 640 * 480);
        bytes[640 * 480 - 1] = 0;
        assert_eq!(floor_pass(&bytes), 640 * 480 - 1);
    }

    #[test]
    fn a_peak_off_the_drawn_line_is_an_error_of_its_size() {
        // The shipped extractor on rendered frames matches the truth to well
        // under a pixel; the same frames against truth moved by 1 px do not.
        let config = shipped_config().unwrap();
        let mut frames =
            render_random(3, &LaserImage::default(), &SensorConfig::default(), 1).unwrap();
        let scans: Vec<Scan> = config.sheets.iter().map(|s| s.scan).collect();
        let good = errors(&frames, config.extraction, &scans);
        assert!(good.peaks > 500 && good.rms_px < 0.1, "{good:?}");
        for f in &mut frames {
            for line in f.truth.iter_mut() {
                for c in &mut line.centre_px {
                    *c += 1.0;
                }
            }
        }
        let moved = errors(&frames, config.extraction, &scans);
        assert!((moved.rms_px - 1.0).abs() < 0.1, "{moved:?}");
    }
}
