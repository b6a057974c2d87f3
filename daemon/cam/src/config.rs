//! `cam.toml` (config/cam.toml is the documented example). Every key is
//! checked; a bad one is reported with its full key, and the binary exits 2.

use crate::extract::{Estimator, ExtractSettings, Scan};
use ipc_types::MAX_SHEETS;
use ipc_types::frame::{FRAME_MAX_HEIGHT, FRAME_MAX_WIDTH, PIXEL_MONO8, PIXEL_MONO16};
use reach_config::{ConfigError, count_in_range, in_range, in_range_open_low};
use std::path::Path;

/// Where the installed config lives.
pub const SYSTEM_CONFIG: &str = "/etc/reach/cam.toml";

/// `[camera]`: what frames to expect (and, from a GigE Vision camera, what
/// to ask for).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraSettings {
    /// `mono8` or `mono16`; frames of another format are rejected.
    pub pixel_format: String,
    /// Significant bits (8 for mono8; 10, 12 or 16 for mono16).
    pub bit_depth: u32,
    /// Frame width, pixels; frames of another size are rejected.
    pub width: u32,
    /// Frame height, pixels.
    pub height: u32,
    /// Exposure, µs (GigE `ExposureTime`; shm frames carry their own).
    pub exposure_us: f64,
    /// Frame rate, Hz (GigE `AcquisitionFrameRate`; shm: the emulator's).
    pub frame_rate_hz: f64,
    /// The region searched for peaks, frame pixels.
    pub roi: Roi,
}

impl Default for CameraSettings {
    fn default() -> Self {
        Self {
            pixel_format: "mono8".into(),
            bit_depth: 8,
            width: 640,
            height: 480,
            exposure_us: 1000.0,
            frame_rate_hz: 100.0,
            roi: Roi::default(),
        }
    }
}

/// A rectangle of the frame; width or height 0: to the frame's edge.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Roi {
    /// First column.
    pub x: u32,
    /// First row.
    pub y: u32,
    /// Columns (0: to the right edge).
    pub width: u32,
    /// Rows (0: to the bottom edge).
    pub height: u32,
}

/// `[gige]`: how a GigE Vision camera is driven (unused with `shm`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GigeSettings {
    /// Sensor region read out: GenICam `OffsetX`/`OffsetY` (the frame is
    /// `camera.width` × `camera.height` from there; peaks are reported in
    /// full-sensor pixels).
    pub offset_x: u32,
    /// See `offset_x`.
    pub offset_y: u32,
    /// Stream buffers in the pool (frames the stream can hold while the
    /// loop works on one).
    pub stream_buffers: u32,
    /// Ask the camera to resend lost packets.
    pub packet_resend: bool,
    /// GVSP packet size, bytes; 0: the largest the path carries (negotiated).
    pub packet_size: u32,
    /// No frame for this long: the camera is lost, and reach-cam opens it
    /// again, ms.
    pub frame_timeout_ms: u64,
    /// Time between attempts to open a lost camera, ms.
    pub reconnect_interval_ms: u64,
    /// `device`: the frame's timestamp is the end of its exposure on the
    /// camera's clock, which is CLOCK_REALTIME (a PTP-synchronised camera);
    /// `arrival`: the host's time of the frame's first packet, taken as the
    /// end of the exposure (late by the read-out and transfer).
    pub timestamp: Timestamp,
}

/// Where a GigE frame's time comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Timestamp {
    /// The camera's clock (CLOCK_REALTIME, PTP-synchronised).
    Device,
    /// The host's clock at the first packet.
    Arrival,
}

impl Default for GigeSettings {
    fn default() -> Self {
        Self {
            offset_x: 0,
            offset_y: 0,
            stream_buffers: 8,
            packet_resend: true,
            packet_size: 0,
            frame_timeout_ms: 1000,
            reconnect_interval_ms: 500,
            timestamp: Timestamp::Device,
        }
    }
}

/// `[[sheets]]`: the head's light sheets, in the order reachd knows them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SheetSettings {
    /// The sheet's index in the head's calibration (the profile's `sheet_id`).
    pub id: u32,
    /// `columns`: the line runs across the image, one peak per column;
    /// `rows`: it runs down the image, one peak per row.
    pub scan: Scan,
}

/// The whole file.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CamConfig {
    /// `shm` (frames on `{ns}/frame`), `gige:ADDRESS` or `gige-name:NAME`.
    pub source: String,
    /// The camera.
    pub camera: CameraSettings,
    /// The extraction.
    pub extraction: ExtractSettings,
    /// The GigE Vision camera's stream.
    pub gige: GigeSettings,
    /// The sheets (the workcell's cross-hair by default).
    pub sheets: Vec<SheetSettings>,
}

impl Default for CamConfig {
    fn default() -> Self {
        Self {
            source: "shm".into(),
            camera: CameraSettings::default(),
            extraction: ExtractSettings::default(),
            gige: GigeSettings::default(),
            sheets: vec![
                SheetSettings {
                    id: 0,
                    scan: Scan::Rows,
                },
                SheetSettings {
                    id: 1,
                    scan: Scan::Columns,
                },
            ],
        }
    }
}

/// Where frames come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Source {
    /// `{ns}/frame`.
    Shm,
    /// A GigE Vision camera at an address.
    GigeAddress(String),
    /// A GigE Vision camera by its device name.
    GigeName(String),
}

impl CamConfig {
    /// Parses and checks TOML text.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let c: Self = reach_config::parse_toml(text)?;
        c.validate()?;
        Ok(c)
    }

    /// The config from `flag`, else `$REACH_CAM_CONFIG`, else
    /// [`SYSTEM_CONFIG`] if it exists, else the defaults; with where it came from.
    pub fn load(flag: Option<&Path>) -> Result<(Self, String), ConfigError> {
        let path = reach_config::config_source(flag, "REACH_CAM_CONFIG", SYSTEM_CONFIG);
        let Some(path) = path else {
            let c = Self::default();
            c.validate()?;
            return Ok((c, "built-in defaults".into()));
        };
        let text = std::fs::read_to_string(&path)
            .map_err(|e| ConfigError::new("<file>", format!("{}: {e}", path.display())))?;
        Ok((Self::from_toml(&text)?, path.display().to_string()))
    }

    /// The source, parsed.
    pub fn source(&self) -> Result<Source, ConfigError> {
        parse_source(&self.source)
    }

    /// The PFNC code of `camera.pixel_format`.
    #[must_use]
    pub fn pixel_code(&self) -> u32 {
        if self.camera.pixel_format == "mono16" {
            PIXEL_MONO16
        } else {
            PIXEL_MONO8
        }
    }

    /// Checks every key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        parse_source(&self.source)?;
        let c = &self.camera;
        match (c.pixel_format.as_str(), c.bit_depth) {
            ("mono8", 8) | ("mono16", 10 | 12 | 16) => {}
            ("mono8" | "mono16", _) => {
                return Err(ConfigError::new(
                    "camera.bit_depth",
                    "8 for mono8; 10, 12 or 16 for mono16",
                ));
            }
            _ => {
                return Err(ConfigError::new(
                    "camera.pixel_format",
                    "`mono8` or `mono16`",
                ));
            }
        }
        count_in_range(
            "camera.width",
            c.width as usize,
            2,
            FRAME_MAX_WIDTH as usize,
        )?;
        count_in_range(
            "camera.height",
            c.height as usize,
            2,
            FRAME_MAX_HEIGHT as usize,
        )?;
        in_range_open_low("camera.exposure_us", c.exposure_us, 0.0, 1e7)?;
        in_range_open_low("camera.frame_rate_hz", c.frame_rate_hz, 0.0, 10_000.0)?;
        count_in_range("camera.roi.x", c.roi.x as usize, 0, c.width as usize - 2)?;
        count_in_range("camera.roi.y", c.roi.y as usize, 0, c.height as usize - 2)?;
        count_in_range(
            "camera.roi.width",
            c.roi.width as usize,
            0,
            (c.width - c.roi.x) as usize,
        )?;
        count_in_range(
            "camera.roi.height",
            c.roi.height as usize,
            0,
            (c.height - c.roi.y) as usize,
        )?;
        let full = f64::from((1u32 << c.bit_depth) - 1);
        let e = &self.extraction;
        in_range_open_low("extraction.threshold_dn", e.threshold_dn, 0.0, full)?;
        count_in_range("extraction.window_px", e.window_px as usize, 2, 512)?;
        count_in_range("extraction.half_width_px", e.half_width_px as usize, 1, 64)?;
        in_range_open_low("extraction.max_width_px", e.max_width_px, 0.0, 100.0)?;
        in_range("extraction.ambiguity_ratio", e.ambiguity_ratio, 0.0, 1.0)?;
        in_range(
            "extraction.crossing_mask_px",
            e.crossing_mask_px,
            0.0,
            200.0,
        )?;
        count_in_range("extraction.min_points", e.min_points as usize, 1, 4096)?;
        in_range(
            "extraction.max_saturated_fraction",
            e.max_saturated_fraction,
            0.0,
            1.0,
        )?;
        let _: Estimator = e.estimator;
        let g = &self.gige;
        count_in_range(
            "gige.offset_x",
            g.offset_x as usize,
            0,
            (FRAME_MAX_WIDTH * 4) as usize,
        )?;
        count_in_range(
            "gige.offset_y",
            g.offset_y as usize,
            0,
            (FRAME_MAX_HEIGHT * 4) as usize,
        )?;
        count_in_range("gige.stream_buffers", g.stream_buffers as usize, 2, 64)?;
        count_in_range("gige.packet_size", g.packet_size as usize, 0, 65_536)?;
        if g.packet_size != 0 && g.packet_size < 576 {
            return Err(ConfigError::new(
                "gige.packet_size",
                "0 (negotiated) or 576…65536 bytes",
            ));
        }
        count_in_range(
            "gige.frame_timeout_ms",
            g.frame_timeout_ms as usize,
            10,
            60_000,
        )?;
        count_in_range(
            "gige.reconnect_interval_ms",
            g.reconnect_interval_ms as usize,
            10,
            60_000,
        )?;
        count_in_range("sheets", self.sheets.len(), 1, MAX_SHEETS)?;
        for (i, s) in self.sheets.iter().enumerate() {
            if self.sheets[..i].iter().any(|o| o.id == s.id) {
                return Err(ConfigError::new(
                    format!("sheets[{i}].id"),
                    format!("sheet {} is listed twice", s.id),
                ));
            }
        }
        Ok(())
    }
}

fn parse_source(text: &str) -> Result<Source, ConfigError> {
    if text == "shm" {
        return Ok(Source::Shm);
    }
    let (kind, rest) = text.split_once(':').unwrap_or((text, ""));
    match (kind, rest.is_empty()) {
        ("gige", false) => Ok(Source::GigeAddress(rest.to_string())),
        ("gige-name", false) => Ok(Source::GigeName(rest.to_string())),
        _ => Err(ConfigError::new(
            "source",
            format!("`{text}`: give `shm`, `gige:ADDRESS` or `gige-name:NAME`"),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_example_is_the_defaults() {
        let shipped = CamConfig::from_toml(include_str!("../../../config/cam.toml")).unwrap();
        assert_eq!(shipped, CamConfig::default());
    }

    #[test]
    fn a_bad_key_is_named() {
        let key = |t: &str| CamConfig::from_toml(t).unwrap_err().key;
        assert_eq!(
            key("[extraction]\nthreshold_dn = -1.0\n"),
            "extraction.threshold_dn"
        );
        assert_eq!(key("[camera]\nbit_depth = 12\n"), "camera.bit_depth");
        assert_eq!(key("source = \"usb\"\n"), "source");
        assert_eq!(key("[camera.roi]\nx = 900\n"), "camera.roi.x");
        assert_eq!(
            key("[extraction]\nestimator = \"best\"\n"),
            "extraction.estimator"
        );
        assert_eq!(key("[extraction]\nwindwo_px = 3\n"), "extraction.windwo_px");
        assert_eq!(key("[gige]\nstream_buffers = 1\n"), "gige.stream_buffers");
        assert_eq!(key("[gige]\npacket_size = 100\n"), "gige.packet_size");
        assert_eq!(key("[gige]\ntimestamp = \"ptp\"\n"), "gige.timestamp");
    }
}
