//! What a frame must be before it is searched, and what makes a searched
//! frame unusable. Each cause is counted on its own (`CamCounters`); an
//! unusable frame publishes no sample, so reachd halts on staleness as it
//! does for a silent sensor.

use crate::extract::{ExtractSettings, PeakCounts};
use ipc_types::LAYOUT_VERSION;
use ipc_types::frame::{CamCounters, FrameInfo, bytes_per_pixel};

/// Why a frame was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameRejection {
    /// Written by another layout of the frame types.
    #[error("frame header of another layout version")]
    Layout,
    /// Another pixel format or bit depth than configured.
    #[error("pixel format or bit depth other than configured")]
    Format,
    /// Another size than configured, or an inconsistent stride.
    #[error("frame size other than configured")]
    Size,
    /// The frame id did not advance.
    #[error("frame id did not advance")]
    Repeated,
    /// Too many detected peaks at full scale.
    #[error("saturated")]
    Saturated,
    /// Too few peaks: no laser in view.
    #[error("no laser line in view")]
    Empty,
}

impl FrameRejection {
    /// Adds one to this cause's counter.
    pub fn count(self, c: &mut CamCounters) {
        let slot = match self {
            Self::Layout => &mut c.rejected_layout,
            Self::Format => &mut c.rejected_format,
            Self::Size => &mut c.rejected_size,
            Self::Repeated => &mut c.rejected_repeated,
            Self::Saturated => &mut c.rejected_saturated,
            Self::Empty => &mut c.rejected_empty,
        };
        *slot += 1;
    }
}

/// The frames the config asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Expected {
    /// PFNC code.
    pub pixel_format: u32,
    /// Significant bits.
    pub bit_depth: u32,
    /// Pixels per row.
    pub width: u32,
    /// Rows.
    pub height: u32,
}

/// Checks a frame's header before its pixels are read.
pub fn header(
    info: &FrameInfo,
    expected: &Expected,
    last_frame_id: Option<u64>,
) -> Result<(), FrameRejection> {
    if info.header.layout_version != LAYOUT_VERSION {
        return Err(FrameRejection::Layout);
    }
    if info.pixel_format != expected.pixel_format
        || info.bit_depth != expected.bit_depth
        || bytes_per_pixel(info.pixel_format).is_none()
    {
        return Err(FrameRejection::Format);
    }
    if info.width != expected.width || info.height != expected.height || info.data_bytes().is_none()
    {
        return Err(FrameRejection::Size);
    }
    if last_frame_id.is_some_and(|last| info.frame_id <= last) {
        return Err(FrameRejection::Repeated);
    }
    Ok(())
}

/// Judges a searched frame by its peaks.
pub fn peaks(counts: &PeakCounts, settings: &ExtractSettings) -> Result<(), FrameRejection> {
    if f64::from(counts.saturated)
        > settings.max_saturated_fraction * f64::from(counts.found.max(1))
    {
        return Err(FrameRejection::Saturated);
    }
    if counts.found < settings.min_points {
        return Err(FrameRejection::Empty);
    }
    Ok(())
}
