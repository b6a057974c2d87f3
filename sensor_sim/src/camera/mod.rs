//! Camera frames from the scene (issue 24; architecture.md, reach-sim):
//! what a real camera behind a laser-line filter records, so that an
//! extractor (reach-cam) can be measured against where the lines truly are.
//!
//! The geometry is the scene renderer's (`scene::Renderer`, noise-free): on
//! every scan line it gives where each sheet's stripe crosses and on which
//! face. This module turns those crossings into photons and counts:
//!
//! - the line's cross-section is a Gaussian of σ = `[camera.laser] width_px`
//!   across the line, so along a scan line σ_s = σ √(1 + k²) with k the
//!   line's slope against the scan line, integrated over each pixel;
//! - its peak is `peak_dn` × the face's albedo × cos(incidence) × r_ref/d
//!   (a fan's irradiance falls as 1/d with the emitter distance d; the face
//!   is Lambertian, so the viewing distance does not change the radiance);
//! - optional speckle multiplies the laser light per pixel by 1 + C·N(0,1);
//! - ambient light adds `ambient_dn` everywhere, shot noise (with
//!   `electrons_per_dn` > 0) adds N(0, signal / electrons_per_dn), read
//!   noise N(0, read_noise_dn²); then the count is rounded and clamped to
//!   the bit depth's full scale (saturation);
//! - both lines of a cross-hair add into the same frame.
//!
//! What an extraction should find, the sub-pixel centre of each sheet's
//! cross-section on each scan line, is kept in [`LineTruth`] and published
//! on `{ns}/frame_truth` with the frame's seq.

mod render;

pub use render::FrameRenderer;

use ipc_types::frame::{PIXEL_MONO8, PIXEL_MONO16};
use reach_config::{ConfigError, in_range, in_range_open_low};

pub use ipc_types::frame::LineTruth;

/// `[camera.laser]`: the laser line as the camera sees it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LaserImage {
    /// Gaussian σ of the line's cross-section across the line, pixels.
    pub width_px: f64,
    /// Peak above ambient, DN, on a face of albedo 1 at normal incidence
    /// `reference_distance_m` from the emitter.
    pub peak_dn: f64,
    /// Emitter distance at which the peak is `peak_dn`, metres.
    pub reference_distance_m: f64,
    /// Reflectance of each face at the laser's wavelength, in the scene's
    /// face order (grasping face first); faces beyond the list have 1.
    pub face_albedo: Vec<f64>,
    /// Speckle contrast C (0: none): the laser light of each pixel is
    /// multiplied by max(0, 1 + C·N(0, 1)).
    pub speckle_contrast: f64,
}

impl Default for LaserImage {
    fn default() -> Self {
        Self {
            width_px: 1.5,
            peak_dn: 200.0,
            reference_distance_m: 0.25,
            face_albedo: Vec::new(),
            speckle_contrast: 0.0,
        }
    }
}

/// `[camera.sensor]`: the image sensor.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorConfig {
    /// `mono8` or `mono16`.
    pub pixel_format: String,
    /// Significant bits: 8 for mono8; 10, 12 or 16 for mono16.
    pub bit_depth: u32,
    /// Ambient light, DN, everywhere in the frame.
    pub ambient_dn: f64,
    /// Read noise σ, DN.
    pub read_noise_dn: f64,
    /// Conversion gain, electrons per DN, for shot noise; 0: no shot noise.
    pub electrons_per_dn: f64,
    /// Exposure time, µs (stamped into each frame).
    pub exposure_us: f64,
}

impl Default for SensorConfig {
    fn default() -> Self {
        Self {
            pixel_format: "mono8".into(),
            bit_depth: 8,
            ambient_dn: 10.0,
            read_noise_dn: 2.0,
            electrons_per_dn: 0.0,
            exposure_us: 1000.0,
        }
    }
}

impl SensorConfig {
    /// The PFNC code of `pixel_format` (validated first).
    #[must_use]
    pub fn pixel_code(&self) -> u32 {
        if self.pixel_format == "mono16" {
            PIXEL_MONO16
        } else {
            PIXEL_MONO8
        }
    }

    /// Full scale, DN.
    #[must_use]
    pub fn full_scale(&self) -> f64 {
        f64::from((1u32 << self.bit_depth) - 1)
    }
}

/// Checks `[camera.laser]` and `[camera.sensor]`; errors name the key.
pub fn validate(laser: &LaserImage, sensor: &SensorConfig) -> Result<(), ConfigError> {
    in_range_open_low("camera.laser.width_px", laser.width_px, 0.0, 50.0)?;
    in_range("camera.laser.peak_dn", laser.peak_dn, 0.0, 1e6)?;
    in_range_open_low(
        "camera.laser.reference_distance_m",
        laser.reference_distance_m,
        0.0,
        100.0,
    )?;
    for (i, a) in laser.face_albedo.iter().enumerate() {
        in_range(&format!("camera.laser.face_albedo[{i}]"), *a, 0.0, 1.0)?;
    }
    in_range(
        "camera.laser.speckle_contrast",
        laser.speckle_contrast,
        0.0,
        1.0,
    )?;
    match (sensor.pixel_format.as_str(), sensor.bit_depth) {
        ("mono8", 8) | ("mono16", 10 | 12 | 16) => {}
        ("mono8" | "mono16", _) => {
            return Err(ConfigError::new(
                "camera.sensor.bit_depth",
                "8 for mono8; 10, 12 or 16 for mono16",
            ));
        }
        _ => {
            return Err(ConfigError::new(
                "camera.sensor.pixel_format",
                "`mono8` or `mono16`",
            ));
        }
    }
    let full = sensor.full_scale();
    in_range("camera.sensor.ambient_dn", sensor.ambient_dn, 0.0, full)?;
    in_range(
        "camera.sensor.read_noise_dn",
        sensor.read_noise_dn,
        0.0,
        full,
    )?;
    in_range(
        "camera.sensor.electrons_per_dn",
        sensor.electrons_per_dn,
        0.0,
        1e6,
    )?;
    in_range_open_low("camera.sensor.exposure_us", sensor.exposure_us, 0.0, 1e7)
}
