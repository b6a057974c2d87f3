//! reach-cam's extraction against the camera renderer's truth (issue 24):
//! frames of the workcell rendered by reach-sim's `camera` module at poses
//! around the goal, the peaks found by `reach_cam::extract`, each compared
//! with the centre the renderer drew on the same scan line. Error
//! percentiles are printed per noise level and per estimator.
//!
//! Bounds and why: the note `camera.md` measured on synthetic 8-bit frames
//! (σ = 1.6 px, 200 DN over 12 DN, ±2 DN) 0.012 px RMS for the centre of
//! gravity, 0.020 for the 3-point Gaussian, 0.025 for the parabola; issue 24
//! asks ≤ 0.03 px RMS at the workcell's default SNR (σ ≈ 1.5, 200 DN over
//! 10, 2 DN). Whole-pixel argmax is uniform quantisation: RMS 1/√12 ≈ 0.289
//! px. Without noise the 3-point Gaussian is exact on a Gaussian sampled at
//! pixel centres; here pixels integrate the profile, which leaves it a few
//! thousandths of a pixel, while the parabola keeps its known bias.

use nalgebra::{UnitQuaternion, Vector3};
use reach_cam::extract::{Estimator, ExtractSettings, Extractor, Image, Region, Scan};
use reach_sim::Simulator;
use reach_sim::camera::{FrameRenderer, LaserImage, SensorConfig};
use reach_sim::rng::Rng;
use reach_tests::scenario;

/// Frames per measurement.
const FRAMES: usize = 40;

#[derive(Debug)]
struct Errors {
    rms: f64,
    p50: f64,
    p95: f64,
    max: f64,
    /// Peaks compared.
    n: usize,
    /// Truth scan lines (outside the crossing mask) the extraction found.
    found_fraction: f64,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// Renders `FRAMES` frames at poses around the goal and extracts them.
fn measure(read_noise_dn: f64, width_px: f64, estimator: Estimator) -> Errors {
    let s = scenario("workcell");
    let sim = Simulator::new(s.clone()).expect("workcell");
    let mut renderer = FrameRenderer::new(&s, 7).expect("renderer");
    let laser = LaserImage {
        width_px,
        ..LaserImage::default()
    };
    let sensor = SensorConfig {
        read_noise_dn,
        ..SensorConfig::default()
    };
    renderer.set_imaging(laser, sensor).expect("imaging");
    let settings = ExtractSettings {
        estimator,
        ..ExtractSettings::default()
    };
    let mask = settings.crossing_mask_px;
    let mut extractor = Extractor::new(settings, &[Scan::Rows, Scan::Columns], 255.0);
    let mut pixels = vec![0u8; renderer.data_bytes()];
    let region = Region {
        x0: 0,
        x1: 640,
        y0: 0,
        y1: 480,
    };
    let mut pose_rng = Rng::new(11);
    let mut errors = Vec::new();
    let (mut truth_lines, mut found_lines) = (0usize, 0usize);
    for _ in 0..FRAMES {
        // Poses around the goal (the world frame is the goal camera frame).
        let q = UnitQuaternion::from_scaled_axis(Vector3::new(
            pose_rng.range(-0.05, 0.05),
            pose_rng.range(-0.05, 0.05),
            pose_rng.range(-0.3, 0.3),
        ));
        let c = Vector3::new(
            pose_rng.range(-0.02, 0.02),
            pose_rng.range(-0.02, 0.02),
            pose_rng.range(-0.03, 0.03),
        );
        renderer.render(sim.world(), &q, &c, &mut pixels);
        let image = Image::new(&pixels, 640, 480, 640, false).expect("image");
        // Each frame on its own: no tracking window from an unrelated pose.
        extractor.reset();
        let _ = extractor.extract(&image, region);
        let lines = renderer.lines();
        // Where the two drawn lines cross (sheet 0 scans rows, sheet 1 columns).
        let crossing = (0..480).find_map(|v| {
            let u = lines[0].centre_px[v];
            (u.is_finite() && (lines[1].centre_px[u.round() as usize] - v as f32).abs() < 1.0)
                .then_some((f64::from(u), v as f64))
        });
        for s in 0..2 {
            let truth = &lines[s];
            let at_crossing = |scan: usize| {
                crossing.is_some_and(|(u, v)| {
                    let x = if s == 0 { v } else { u };
                    (scan as f64 - x).abs() < mask + 2.0
                })
            };
            let lit = (0..truth.scan_count as usize)
                .filter(|&i| truth.centre_px[i].is_finite() && !at_crossing(i))
                .count();
            truth_lines += lit;
            for p in extractor.peaks(s) {
                let i = p.scan as usize;
                let t = truth.centre_px[i];
                if at_crossing(i) {
                    continue;
                }
                // A peak where nothing was drawn is an error of its own size.
                let e = if t.is_finite() {
                    found_lines += 1;
                    f64::from(p.centre_px - t).abs()
                } else {
                    f64::INFINITY
                };
                errors.push(e);
            }
        }
    }
    errors.sort_by(f64::total_cmp);
    let rms = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
    Errors {
        rms,
        p50: percentile(&errors, 0.5),
        p95: percentile(&errors, 0.95),
        max: *errors.last().unwrap(),
        n: errors.len(),
        found_fraction: found_lines as f64 / truth_lines as f64,
    }
}

#[test]
fn centre_of_gravity_meets_the_issue_target_and_degrades_with_noise() {
    let mut rms = Vec::new();
    for noise in [0.5, 2.0, 5.0, 10.0] {
        let e = measure(noise, 1.5, Estimator::Cog);
        println!(
            "cog, read noise {noise} DN: RMS {:.4} px, p50 {:.4}, p95 {:.4}, max {:.4}, {} peaks, {:.1} % of drawn scan lines",
            e.rms,
            e.p50,
            e.p95,
            e.max,
            e.n,
            100.0 * e.found_fraction
        );
        assert!(e.n > 10_000, "too few peaks to judge: {}", e.n);
        assert!(e.max.is_finite(), "a peak where no line was drawn");
        assert!(
            e.found_fraction > 0.97,
            "{:.3} of the drawn line found",
            e.found_fraction
        );
        rms.push(e.rms);
    }
    // The workcell's default SNR (2 DN): the issue's target.
    assert!(rms[1] <= 0.03, "RMS {:.4} px at 2 DN", rms[1]);
    // More noise, more error: the estimator sees the noise it is fed.
    assert!(rms.windows(2).all(|w| w[0] < w[1]), "{rms:?}");
}

#[test]
fn estimators_rank_as_the_note_measured() {
    let cog = measure(2.0, 1.5, Estimator::Cog);
    let gauss = measure(2.0, 1.5, Estimator::Gaussian);
    let parabola = measure(2.0, 1.5, Estimator::Parabola);
    let argmax = measure(2.0, 1.5, Estimator::Argmax);
    let noiseless_gauss = measure(0.0, 1.5, Estimator::Gaussian);
    let noiseless_parabola = measure(0.0, 1.5, Estimator::Parabola);
    for (name, e) in [
        ("cog", &cog),
        ("gaussian", &gauss),
        ("parabola", &parabola),
        ("argmax", &argmax),
        ("gaussian, no noise", &noiseless_gauss),
        ("parabola, no noise", &noiseless_parabola),
    ] {
        println!(
            "{name}: RMS {:.4} px, p50 {:.4}, p95 {:.4}, max {:.4} ({} peaks)",
            e.rms, e.p50, e.p95, e.max, e.n
        );
    }
    // Whole pixels: uniform quantisation error, RMS 1/√12.
    assert!(
        (argmax.rms - 12f64.sqrt().recip()).abs() < 0.03,
        "{}",
        argmax.rms
    );
    // Sub-pixel estimators beat whole pixels several times over, and rank
    // as the note measured them: centre of gravity, Gaussian, parabola.
    for e in [&cog, &gauss, &parabola] {
        assert!(e.rms < 0.2 * argmax.rms, "{e:?}");
    }
    assert!(
        cog.rms < gauss.rms && gauss.rms < parabola.rms,
        "{cog:?} {gauss:?} {parabola:?}"
    );
    // The parabola is biased on a Gaussian profile; the Gaussian fit is not.
    assert!(noiseless_gauss.rms < 0.01, "{noiseless_gauss:?}");
    assert!(
        noiseless_parabola.rms > 2.0 * noiseless_gauss.rms,
        "{noiseless_parabola:?}"
    );
}

#[test]
fn wider_lines_are_still_found_to_a_few_hundredths() {
    for width in [1.0, 2.5] {
        let e = measure(2.0, width, Estimator::Cog);
        println!(
            "cog, σ {width} px: RMS {:.4} px, p95 {:.4}, {} peaks",
            e.rms, e.p95, e.n
        );
        assert!(e.rms < 0.06, "σ {width}: {e:?}");
    }
}
