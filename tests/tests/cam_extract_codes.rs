//! reach-cam's extraction is the same computation whatever runs it (issue
//! 24): the extractor works on blocks of 16 adjacent scan lines side by
//! side, compiled for AVX2 where the CPU has it, so two properties keep a
//! recording's replay exact on any machine and every scan line its own:
//!
//! - the AVX2 code and the baseline code find the same peaks, bit for bit,
//!   frame after frame (tracked windows included), in 8- and 16-bit frames,
//!   over the whole frame and over a ROI whose edges cut blocks;
//! - a scan line's peak does not depend on which block it falls in: the
//!   same frame searched over columns 0… and over columns 5… gives the same
//!   peaks on the columns both cover.

use nalgebra::{UnitQuaternion, Vector3};
use reach_cam::extract::{ExtractSettings, Extractor, Image, Peak, Region, Scan};
use reach_sim::Simulator;
use reach_sim::camera::{FrameRenderer, LaserImage, SensorConfig};
use reach_tests::scenario;

const W: usize = 640;
const H: usize = 480;

/// `n` frames of the workcell along a path near the goal, in `format`.
fn frames(n: usize, format: &str, bit_depth: u32) -> Vec<Vec<u8>> {
    let s = scenario("workcell");
    let sim = Simulator::new(s.clone()).expect("workcell");
    let mut renderer = FrameRenderer::new(&s, 11).expect("renderer");
    let sensor = SensorConfig {
        pixel_format: format.into(),
        bit_depth,
        ..SensorConfig::default()
    };
    renderer
        .set_imaging(LaserImage::default(), sensor)
        .expect("imaging");
    let q0 = UnitQuaternion::from_scaled_axis(Vector3::new(0.03, -0.02, 0.2));
    let q1 = UnitQuaternion::from_scaled_axis(Vector3::new(-0.02, 0.04, -0.25));
    let (c0, c1) = (
        Vector3::new(0.01, -0.015, 0.02),
        Vector3::new(-0.012, 0.01, -0.025),
    );
    (0..n)
        .map(|k| {
            let f = k as f64 / (n - 1) as f64;
            let mut pixels = vec![0u8; renderer.data_bytes()];
            renderer.render(
                sim.world(),
                &q0.slerp(&q1, f),
                &c0.lerp(&c1, f),
                &mut pixels,
            );
            pixels
        })
        .collect()
}

/// A peak as bits (scan, centre, intensity, width, saturated), so that
/// equality is exact.
type Bits = (u32, u32, u32, u32, bool);

fn bits(p: &Peak) -> Bits {
    (
        p.scan,
        p.centre_px.to_bits(),
        p.intensity_dn.to_bits(),
        p.width_px.to_bits(),
        p.saturated,
    )
}

fn peaks(e: &Extractor, sheets: usize) -> Vec<Vec<Bits>> {
    (0..sheets)
        .map(|s| e.peaks(s).iter().map(bits).collect())
        .collect()
}

#[test]
fn the_vector_and_the_baseline_code_find_the_same_peaks_bit_for_bit() {
    let scans = [Scan::Rows, Scan::Columns];
    let settings = ExtractSettings::default();
    let odd = Region {
        x0: 5,
        x1: 629,
        y0: 3,
        y1: 471,
    };
    let whole = Region {
        x0: 0,
        x1: W,
        y0: 0,
        y1: H,
    };
    // On a CPU with AVX2 the two are different code.
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        let e = Extractor::new(settings, &scans, 255.0);
        assert_eq!(e.instruction_set(), "avx2");
        assert_eq!(e.on_baseline_code().instruction_set(), "baseline");
    }
    for (format, depth, full) in [("mono8", 8, 255.0), ("mono16", 12, 4095.0)] {
        let frames = frames(24, format, depth);
        let wide = format == "mono16";
        let stride = if wide { 2 * W } else { W };
        for region in [whole, odd] {
            let mut vector = Extractor::new(settings, &scans, full);
            let mut baseline = Extractor::new(settings, &scans, full).on_baseline_code();
            let mut found = 0;
            for (k, frame) in frames.iter().enumerate() {
                if k == 12 {
                    // A rejected frame: both search the next one whole.
                    vector.reset();
                    baseline.reset();
                }
                let image = Image::new(frame, W, H, stride, wide).expect("frame");
                let a = vector.extract(&image, region);
                let b = baseline.extract(&image, region);
                assert_eq!(a, b, "{format} {region:?} frame {k}: counts");
                assert_eq!(
                    peaks(&vector, 2),
                    peaks(&baseline, 2),
                    "{format} {region:?} frame {k}: peaks"
                );
                found += a.found;
            }
            // Both sheets' lines are in view: most scan lines have a peak.
            assert!(found > 24 * 800, "{format} {region:?}: {found} peaks");
        }
    }
}

#[test]
fn a_scan_lines_peak_does_not_depend_on_the_block_it_falls_in() {
    // Without the crossing mask (which fits lines through all of a frame's
    // peaks, so depends on the region), windows reset every frame.
    let settings = ExtractSettings {
        crossing_mask_px: 0.0,
        ..ExtractSettings::default()
    };
    let frames = frames(6, "mono8", 8);
    for frame in &frames {
        let image = Image::new(frame, W, H, W, false).expect("frame");
        let peaks_over = |x0: usize| {
            let mut e = Extractor::new(settings, &[Scan::Columns], 255.0);
            e.extract(
                &image,
                Region {
                    x0,
                    x1: W,
                    y0: 0,
                    y1: H,
                },
            );
            e.peaks(0).iter().map(bits).collect::<Vec<_>>()
        };
        let (from0, from5) = (peaks_over(0), peaks_over(5));
        let common: Vec<_> = from0.iter().filter(|p| p.0 >= 5).copied().collect();
        assert!(common.len() > 500, "{} peaks", common.len());
        assert_eq!(common, from5);
    }
}
