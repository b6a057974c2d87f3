//! The frame renderer (see the module above for the physics).

use super::{LaserImage, SensorConfig, validate};
use crate::rng::Rng;
use crate::scenario::{Scenario, World};
use crate::scene::{NoiseConfig, Peak, Renderer};
use ipc_types::frame::{FRAME_MAX_HEIGHT, FRAME_MAX_WIDTH, FrameInfo, LineTruth};
use ipc_types::{MAX_POINTS, MAX_SHEETS};
use nalgebra::{UnitQuaternion, Vector3};
use reach_config::ConfigError;

/// Entries of the normal-deviate table: 12 random bits pick one.
const NORMAL_TABLE: usize = 4096;

/// The cross-section is drawn out to this many σ on each side.
const DRAW_SIGMAS: f64 = 5.0;

/// Neighbouring crossings further apart than this (pixels) belong to
/// different faces: the slope is then taken from one side only.
const SLOPE_JUMP_PX: f64 = 4.0;

/// erf, Abramowitz & Stegun 7.1.26 (|error| < 1.5e-7).
fn erf(x: f64) -> f64 {
    let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
    let poly = t
        * (0.254_829_592
            + t * (-0.284_496_736
                + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    let y = 1.0 - poly * (-x * x).exp();
    if x < 0.0 { -y } else { y }
}

/// The standard normal CDF.
fn phi(x: f64) -> f64 {
    0.5 * (1.0 + erf(x * core::f64::consts::FRAC_1_SQRT_2))
}

/// The standard normal's quantiles at (k + ½)/N, by bisection: drawing an
/// entry with 12 random bits is a normal deviate truncated at ±3.5σ, cheap
/// enough for every pixel of every frame.
fn normal_table() -> Vec<f32> {
    (0..NORMAL_TABLE)
        .map(|k| {
            let p = (k as f64 + 0.5) / NORMAL_TABLE as f64;
            let (mut lo, mut hi) = (-8.0, 8.0);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if phi(mid) < p { lo = mid } else { hi = mid }
            }
            (0.5 * (lo + hi)) as f32
        })
        .collect()
}

/// Normal deviates from the table, 5 per 64 random bits.
#[derive(Debug, Clone)]
struct Normals {
    table: Vec<f32>,
    bits: u64,
    left: u32,
}

impl Normals {
    /// The next 12 random bits: a table entry.
    #[inline]
    fn index(&mut self, rng: &mut Rng) -> usize {
        if self.left == 0 {
            self.bits = rng.next_u64();
            self.left = 5;
        }
        let k = (self.bits & (NORMAL_TABLE as u64 - 1)) as usize;
        self.bits >>= 12;
        self.left -= 1;
        k
    }

    #[inline]
    fn next(&mut self, rng: &mut Rng) -> f32 {
        let k = self.index(rng);
        self.table[k]
    }
}

/// Renders camera frames of a scenario's scene; owns its buffers (sized
/// once) and its own noise stream.
#[derive(Debug, Clone)]
pub struct FrameRenderer {
    laser: LaserImage,
    sensor: SensorConfig,
    width: u32,
    height: u32,
    /// Laser light per pixel before noise, DN (row-major).
    signal: Vec<f32>,
    scene: Renderer,
    peaks: Vec<Peak>,
    rng: Rng,
    normals: Normals,
    /// An unlit pixel's count per entry of the normal table.
    dark: Vec<u16>,
    lines: Box<[LineTruth; MAX_SHEETS]>,
}

impl FrameRenderer {
    /// A renderer for `scenario`'s camera (its `[camera.laser]` and
    /// `[camera.sensor]`, else their defaults), noise seeded by `seed`.
    // The truth table (16 KiB) is built once, straight into its box.
    #[allow(clippy::large_stack_arrays)]
    pub fn new(scenario: &Scenario, seed: u64) -> Result<Self, ConfigError> {
        let laser = scenario.camera.laser.clone().unwrap_or_default();
        let sensor = scenario.camera.sensor.clone().unwrap_or_default();
        validate(&laser, &sensor)?;
        let [width, height] = scenario.camera.image_size;
        if width > FRAME_MAX_WIDTH || height > FRAME_MAX_HEIGHT {
            return Err(ConfigError::new(
                "camera.image_size",
                format!("camera frames hold at most {FRAME_MAX_WIDTH} × {FRAME_MAX_HEIGHT} pixels"),
            ));
        }
        let table = normal_table();
        let dark = Exposure::of(&laser, &sensor).dark_counts(&table);
        Ok(Self {
            laser,
            sensor,
            width,
            height,
            signal: vec![0.0; width as usize * height as usize],
            scene: Renderer::default(),
            peaks: Vec::with_capacity(MAX_POINTS),
            rng: Rng::new(seed ^ 0xca3e_7a00),
            normals: Normals {
                table,
                bits: 0,
                left: 0,
            },
            dark,
            lines: Box::new([LineTruth::NONE; MAX_SHEETS]),
        })
    }

    /// The sensor settings in use.
    #[must_use]
    pub const fn sensor(&self) -> &SensorConfig {
        &self.sensor
    }

    /// The laser settings in use.
    #[must_use]
    pub const fn laser(&self) -> &LaserImage {
        &self.laser
    }

    /// Sets the sensor's noise and the line's width and peak (for sweeps).
    pub fn set_imaging(
        &mut self,
        laser: LaserImage,
        sensor: SensorConfig,
    ) -> Result<(), ConfigError> {
        validate(&laser, &sensor)?;
        self.dark = Exposure::of(&laser, &sensor).dark_counts(&self.normals.table);
        self.laser = laser;
        self.sensor = sensor;
        Ok(())
    }

    /// Bytes of pixel data a frame of this camera has.
    #[must_use]
    pub fn data_bytes(&self) -> usize {
        self.stride_bytes() as usize * self.height as usize
    }

    fn bytes_per_pixel(&self) -> u32 {
        if self.sensor.bit_depth > 8 { 2 } else { 1 }
    }

    fn stride_bytes(&self) -> u32 {
        self.width * self.bytes_per_pixel()
    }

    /// Writes size and format into a frame header (the caller stamps it).
    pub fn describe(&self, info: &mut FrameInfo) {
        info.width = self.width;
        info.height = self.height;
        info.pixel_format = self.sensor.pixel_code();
        info.bit_depth = self.sensor.bit_depth;
        info.stride_bytes = self.stride_bytes();
        info.offset_x = 0;
        info.offset_y = 0;
    }

    /// Where the last frame's lines were drawn, per sheet.
    #[must_use]
    pub fn lines(&self) -> &[LineTruth; MAX_SHEETS] {
        &self.lines
    }

    /// Renders the frame seen from camera pose (R_WC, c) into `pixels`
    /// (at least [`Self::data_bytes`] long) and records the lines' truth.
    pub fn render(
        &mut self,
        world: &World,
        orientation: &UnitQuaternion<f64>,
        position: &Vector3<f64>,
        pixels: &mut [u8],
    ) {
        // `signal` is zero here: `expose` clears it as it reads it.
        for s in 0..MAX_SHEETS {
            self.lines[s] = LineTruth::NONE;
            if s < world.sheets.len() {
                self.draw_sheet(world, s, orientation, position);
            }
        }
        self.expose(pixels);
    }

    /// One sheet's line into `signal` and `lines[s]`.
    fn draw_sheet(
        &mut self,
        world: &World,
        s: usize,
        orientation: &UnitQuaternion<f64>,
        position: &Vector3<f64>,
    ) {
        let sheet = &world.sheets[s];
        self.scene.render(
            &world.faces,
            (orientation, position),
            &world.intrinsics,
            (self.width, self.height),
            sheet,
            &NoiseConfig::default(),
            &mut self.rng,
            &mut self.peaks,
        );
        let rows = sheet.scans_rows();
        let line = &mut self.lines[s];
        line.scans_rows = u32::from(rows);
        line.scan_count = if rows { self.height } else { self.width };
        let to_camera = orientation.inverse();
        let k = &world.intrinsics;
        let emitter = sheet.emitter();
        for p in &self.peaks {
            let (scan, centre) = if rows { (p.v, p.u) } else { (p.u, p.v) };
            let i = scan.round() as usize;
            if i >= MAX_POINTS {
                continue;
            }
            let face = &world.faces[p.face];
            let normal = to_camera * face.normal;
            let offset = face.offset - face.normal.dot(position);
            let ray = Vector3::new((p.u - k.u0) / k.alpha_u, (p.v - k.v0) / k.alpha_v, 1.0);
            let x = ray * (offset / normal.dot(&ray));
            let beam = x - emitter;
            let d = beam.norm();
            let incidence = (normal.dot(&beam) / d).abs();
            let albedo = self.laser.face_albedo.get(p.face).copied().unwrap_or(1.0);
            let amplitude =
                self.laser.peak_dn * albedo * incidence * (self.laser.reference_distance_m / d);
            line.centre_px[i] = centre as f32;
            line.peak_dn[i] = amplitude as f32;
        }
        let n = line.scan_count as usize;
        let len = if rows { self.width } else { self.height } as usize;
        for i in 0..n.min(MAX_POINTS) {
            let c = f64::from(line.centre_px[i]);
            if !c.is_finite() {
                continue;
            }
            let slope = slope_at(&line.centre_px[..n.min(MAX_POINTS)], i);
            let sigma = self.laser.width_px * slope.mul_add(slope, 1.0).sqrt();
            let amplitude = f64::from(line.peak_dn[i]);
            // Pixel j covers [j − ½, j + ½]: integrate the Gaussian over it,
            // scaled so that the continuous profile peaks at `amplitude`.
            let scale = amplitude * sigma * (2.0 * core::f64::consts::PI).sqrt();
            let lo = (c - DRAW_SIGMAS * sigma).floor().max(0.0) as usize;
            let hi = ((c + DRAW_SIGMAS * sigma).ceil() as usize).min(len - 1);
            for j in lo..=hi {
                let a = (j as f64 - 0.5 - c) / sigma;
                let b = (j as f64 + 0.5 - c) / sigma;
                let value = (scale * (phi(b) - phi(a))) as f32;
                let idx = if rows {
                    i * self.width as usize + j
                } else {
                    j * self.width as usize + i
                };
                self.signal[idx] += value;
            }
        }
    }

    /// Light to counts: speckle, ambient, shot and read noise, rounding and
    /// saturation, into the frame's pixel bytes; leaves `signal` zero for
    /// the next frame (cleared as it is read, not in a pass of its own).
    fn expose(&mut self, pixels: &mut [u8]) {
        let noise = Exposure::of(&self.laser, &self.sensor);
        let wide = self.bytes_per_pixel() == 2;
        let (speckle, shot) = (noise.speckle > 0.0, noise.per_electron > 0.0);
        let (signal, rng, normals) = (&mut self.signal, &mut self.rng, &mut self.normals);
        let dark = &self.dark;
        // One loop per combination, so that the per-pixel work has no
        // branches on the configuration.
        let run: ExposeFn = match (wide, speckle, shot) {
            (false, false, false) => Exposure::run::<false, false, false>,
            (false, false, true) => Exposure::run::<false, false, true>,
            (false, true, false) => Exposure::run::<false, true, false>,
            (false, true, true) => Exposure::run::<false, true, true>,
            (true, false, false) => Exposure::run::<true, false, false>,
            (true, false, true) => Exposure::run::<true, false, true>,
            (true, true, false) => Exposure::run::<true, true, false>,
            (true, true, true) => Exposure::run::<true, true, true>,
        };
        run(noise, signal, dark, rng, normals, pixels);
    }
}

/// One of [`Exposure::run`]'s loops.
type ExposeFn = fn(Exposure, &mut [f32], &[u16], &mut Rng, &mut Normals, &mut [u8]);

/// The sensor's response, DN: full scale, ambient light, read noise,
/// speckle contrast, and DN per electron (0: no shot noise).
#[derive(Debug, Clone, Copy)]
struct Exposure {
    full: f32,
    ambient: f32,
    read: f32,
    speckle: f32,
    per_electron: f32,
}

impl Exposure {
    fn of(laser: &LaserImage, sensor: &SensorConfig) -> Self {
        Self {
            full: sensor.full_scale() as f32,
            ambient: sensor.ambient_dn as f32,
            read: sensor.read_noise_dn as f32,
            speckle: laser.speckle_contrast as f32,
            per_electron: if sensor.electrons_per_dn > 0.0 {
                1.0 / sensor.electrons_per_dn as f32
            } else {
                0.0
            },
        }
    }

    /// The count of an unlit pixel for each entry of the normal table: its
    /// value is ambient plus read noise and the ambient's shot noise, one
    /// normal deviate of the two variances' sum, rounded and clamped.
    fn dark_counts(self, table: &[f32]) -> Vec<u16> {
        let sigma = self
            .read
            .mul_add(self.read, self.ambient * self.per_electron)
            .sqrt();
        table
            .iter()
            .map(|&n| (sigma.mul_add(n, self.ambient).clamp(0.0, self.full) + 0.5) as u16)
            .collect()
    }

    #[inline]
    fn run<const WIDE: bool, const SPECKLE: bool, const SHOT: bool>(
        self,
        signal: &mut [f32],
        dark: &[u16],
        rng: &mut Rng,
        normals: &mut Normals,
        pixels: &mut [u8],
    ) {
        for (idx, laser) in signal.iter_mut().enumerate() {
            let mut light = core::mem::take(laser);
            // Most of a frame is unlit: its count is one draw from a table.
            if light == 0.0 {
                let count = dark[normals.index(rng)];
                if WIDE {
                    pixels[2 * idx..2 * idx + 2].copy_from_slice(&count.to_le_bytes());
                } else {
                    pixels[idx] = count as u8;
                }
                continue;
            }
            if SPECKLE && light > 0.0 {
                light *= (self.speckle * normals.next(rng) + 1.0).max(0.0);
            }
            let mean = self.ambient + light;
            // Plain products, not `mul_add`, and rounding by truncation of
            // the clamped value plus ½: without FMA and SSE4.1 in the
            // target both would be library calls per pixel.
            let mut value = self.read * normals.next(rng) + mean;
            if SHOT {
                value += (mean * self.per_electron).sqrt() * normals.next(rng);
            }
            let count = (value.clamp(0.0, self.full) + 0.5) as u16;
            if WIDE {
                pixels[2 * idx..2 * idx + 2].copy_from_slice(&count.to_le_bytes());
            } else {
                pixels[idx] = count as u8;
            }
        }
    }
}

/// The line's slope d(centre)/d(scan) at scan line `i`, from the
/// neighbouring crossings on the same face (0 where there are none).
fn slope_at(centres: &[f32], i: usize) -> f64 {
    let c = f64::from(centres[i]);
    let near = |j: usize| {
        let x = f64::from(centres[j]);
        (x.is_finite() && (x - c).abs() < SLOPE_JUMP_PX).then_some(x)
    };
    let before = i.checked_sub(1).and_then(near);
    let after = (i + 1 < centres.len()).then(|| near(i + 1)).flatten();
    match (before, after) {
        (Some(b), Some(a)) => 0.5 * (a - b),
        (Some(b), None) => c - b,
        (None, Some(a)) => a - c,
        (None, None) => 0.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn erf_matches_known_values() {
        assert!((erf(0.5) - 0.520_499_877_8).abs() < 2e-7);
        assert!((erf(-1.0) + 0.842_700_792_9).abs() < 2e-7);
        assert!((phi(0.0) - 0.5).abs() < 1e-9);
    }

    #[test]
    fn the_normal_table_has_unit_variance_and_zero_mean() {
        let t = normal_table();
        let mean: f64 = t.iter().map(|&x| f64::from(x)).sum::<f64>() / t.len() as f64;
        let var: f64 = t.iter().map(|&x| f64::from(x).powi(2)).sum::<f64>() / t.len() as f64;
        assert!(mean.abs() < 1e-6, "{mean}");
        // Truncation at ±3.5σ loses a little variance.
        assert!((var - 1.0).abs() < 0.01, "{var}");
    }
}
