//! Camera frames on `{ns}/frame` (architecture.md, "Services"): reach-sim
//! `--camera shm` (or a camera driver) → reach-cam, reach-rec.
//!
//! A frame is one fixed-capacity shared-memory payload: a [`FrameInfo`]
//! header, then the pixels, row-major, `stride_bytes` per row. The capacity
//! is [`FRAME_MAX_WIDTH`] × [`FRAME_MAX_HEIGHT`] at 16 bit (2 MiB): every
//! scan line of the largest frame then fits one [`crate::SheetProfile`]
//! ([`crate::MAX_POINTS`] = 1024 peaks), whether a sheet is scanned by
//! columns or by rows. Larger sensors are read through an ROI.
//!
//! Pixel formats carry their GenICam PFNC codes, so a GigE Vision driver
//! passes the camera's `PixelFormat` through unchanged.

use crate::Header;
use iceoryx2_bb_derive_macros::ZeroCopySend;
#[allow(unused_imports)]
use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;

/// Widest frame a payload holds, pixels.
pub const FRAME_MAX_WIDTH: u32 = 1024;
/// Tallest frame a payload holds, pixels.
pub const FRAME_MAX_HEIGHT: u32 = 1024;
/// Pixel bytes a payload holds: the largest frame at 16 bit.
pub const FRAME_MAX_BYTES: usize = FRAME_MAX_WIDTH as usize * FRAME_MAX_HEIGHT as usize * 2;

/// Leaf of the frame service: `{ns}/frame`.
pub const FRAME_SERVICE: &str = "frame";
/// Leaf of the event notified after each frame: `{ns}/frame_ready`.
pub const FRAME_READY_SERVICE: &str = "frame_ready";
/// Leaf of the renderer's truth about each frame: `{ns}/frame_truth`.
pub const FRAME_TRUTH_SERVICE: &str = "frame_truth";
/// Leaf of reach-cam's status: `{ns}/cam_status`.
pub const CAM_STATUS_SERVICE: &str = "cam_status";

/// GenICam PFNC `Mono8`: one byte per pixel.
pub const PIXEL_MONO8: u32 = 0x0108_0001;
/// GenICam PFNC `Mono16`: two bytes per pixel, little-endian, the
/// significant bits ([`FrameInfo::bit_depth`]) at the bottom.
pub const PIXEL_MONO16: u32 = 0x0110_0007;

/// Bytes per pixel of a PFNC code this crate knows, else `None`.
#[must_use]
pub const fn bytes_per_pixel(pixel_format: u32) -> Option<u32> {
    match pixel_format {
        PIXEL_MONO8 => Some(1),
        PIXEL_MONO16 => Some(2),
        _ => None,
    }
}

/// What a frame is: size, format, exposure.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("reach.FrameInfo.v9")]
pub struct FrameInfo {
    /// seq per frame; stamp when published; sim (or sensor) time at
    /// mid-exposure.
    pub header: Header,
    /// The camera's frame counter (GigE Vision block id; reach-sim: the
    /// frame number, which the matching `SimTruth` carries as its seq).
    pub frame_id: u64,
    /// CLOCK_MONOTONIC at the start of the exposure, ns.
    pub exposure_start_ns: u64,
    /// CLOCK_MONOTONIC at its end, ns.
    pub exposure_end_ns: u64,
    /// Pixels per row.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// [`PIXEL_MONO8`] or [`PIXEL_MONO16`].
    pub pixel_format: u32,
    /// Significant bits per pixel (8, 10, 12 or 16), full scale `2^bit_depth − 1`.
    pub bit_depth: u32,
    /// Bytes from one row to the next.
    pub stride_bytes: u32,
    /// Column of the sensor where this frame's column 0 lies (ROI).
    pub offset_x: u32,
    /// Row of the sensor where this frame's row 0 lies (ROI).
    pub offset_y: u32,
    /// Explicit padding, zero.
    pub reserved: u32,
}

impl FrameInfo {
    /// Mid-exposure, CLOCK_MONOTONIC ns: the instant the image shows.
    #[must_use]
    pub const fn exposure_mid_ns(&self) -> u64 {
        self.exposure_start_ns + (self.exposure_end_ns.saturating_sub(self.exposure_start_ns)) / 2
    }

    /// Bytes of pixel data the header claims (`stride × height`), if its
    /// format is known and it fits the payload.
    #[must_use]
    pub fn data_bytes(&self) -> Option<usize> {
        let bpp = bytes_per_pixel(self.pixel_format)?;
        let row = self.width.checked_mul(bpp)?;
        if self.stride_bytes < row {
            return None;
        }
        let total = (self.stride_bytes as usize).checked_mul(self.height as usize)?;
        (total <= FRAME_MAX_BYTES).then_some(total)
    }
}

/// One camera frame: header, then the pixels.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("reach.Frame.v9")]
pub struct Frame {
    /// Size, format, exposure.
    pub info: FrameInfo,
    /// Row-major pixels; only `..info.data_bytes()` are meaningful.
    pub pixels: [u8; FRAME_MAX_BYTES],
}

impl Frame {
    /// Zeroes a frame in place (shared memory or a `Box`) and returns it:
    /// a frame is 2 MiB and must never be built on the stack. All-zero
    /// bytes are a valid frame (plain integers only).
    pub fn zeroed_in_place(slot: &mut core::mem::MaybeUninit<Self>) -> &mut Self {
        // SAFETY: `Frame` is repr(C) of integers and an integer array, for
        // which all-zero bytes are a valid value; the pointer is the slot's.
        unsafe {
            slot.as_mut_ptr().write_bytes(0, 1);
            slot.assume_init_mut()
        }
    }

    /// The meaningful pixel bytes, or `None` when the header is inconsistent
    /// (unknown format, a stride under the row, more than the capacity).
    #[must_use]
    pub fn data(&self) -> Option<&[u8]> {
        self.info.data_bytes().map(|n| &self.pixels[..n])
    }
}

/// reach-cam's counters, monotonic over its life (`{ns}/cam_status`).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("reach.CamCounters.v9")]
pub struct CamCounters {
    /// Frames received.
    pub frames: u64,
    /// Stripe samples published (one per usable frame).
    pub samples_published: u64,
    /// Frames of another size than configured, or larger than the payload.
    pub rejected_size: u64,
    /// Frames of another pixel format or bit depth than configured.
    pub rejected_format: u64,
    /// Frames whose header is of another layout version.
    pub rejected_layout: u64,
    /// Frames in which too many detected peaks were saturated.
    pub rejected_saturated: u64,
    /// Frames without enough laser peaks (no laser in view).
    pub rejected_empty: u64,
    /// Frames whose frame id or exposure did not advance.
    pub rejected_repeated: u64,
    /// Peaks dropped for a line wider than `max_width_px`.
    pub peaks_too_wide: u64,
    /// Peaks dropped for a second candidate line inside the window.
    pub peaks_ambiguous: u64,
    /// Peaks dropped near the crossing of a cross-hair's two lines.
    pub peaks_masked: u64,
    /// Stripe samples that could not be published.
    pub publish_failures: u64,
    /// GigE Vision: buffers the stream delivered incomplete (missing
    /// packets after resend, a timeout, an aborted frame); none is used.
    pub incomplete_frames: u64,
    /// GigE Vision: frames the camera sent that never arrived (gaps in its
    /// frame ids, and frames lost for want of a free stream buffer).
    pub dropped_frames: u64,
    /// GigE Vision: times the camera went away (its control channel lost,
    /// or no frame within the configured timeout).
    pub camera_lost: u64,
    /// GigE Vision: times reach-cam opened the camera again after it went away.
    pub reconnects: u64,
    /// GigE Vision: feature writes the device refused (each named in the log
    /// at start-up).
    pub feature_refused: u64,
    /// Allocations the extraction loop's thread made since the loop started
    /// that reached the system heap (0 in a healthy reach-cam).
    pub loop_heap_allocations: u64,
    /// Allocations of that thread the loop allocator's pool served
    /// (iceoryx2's per-loan `Rc`): proves the counter above watches the loop.
    pub loop_pool_allocations: u64,
}

/// reach-cam's status after each frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("reach.CamStatus.v9")]
pub struct CamStatus {
    /// seq per status; stamp when published; sim time of the frame.
    pub header: Header,
    /// Frame id of the last frame handled.
    pub frame_id: u64,
    /// Peaks found per sheet in that frame.
    pub peaks: [u32; crate::MAX_SHEETS],
    /// Time the extraction of that frame took, ns (thread CPU time).
    pub extract_ns: u64,
    /// The longest extraction so far, ns.
    pub max_extract_ns: u64,
    /// Counters.
    pub counters: CamCounters,
}

/// Where the camera renderer drew one sheet's line: the sub-pixel centre on
/// every scan line (column or row), for measuring an extraction against.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("reach.LineTruth.v9")]
pub struct LineTruth {
    /// 1: scan lines are rows (the line runs vertically; `centre_px[v]` is
    /// a column); 0: columns (`centre_px[u]` is a row).
    pub scans_rows: u32,
    /// Scan lines in `centre_px` (the frame's width or height).
    pub scan_count: u32,
    /// Centre of the line's cross-section on each scan line, pixels of the
    /// frame (pixel centres at integers); NaN where the line is not drawn.
    pub centre_px: [f32; crate::MAX_POINTS],
    /// The line's peak before noise and quantisation on each scan line, DN.
    pub peak_dn: [f32; crate::MAX_POINTS],
}

impl LineTruth {
    /// No line: nothing rendered.
    pub const NONE: Self = Self {
        scans_rows: 0,
        scan_count: 0,
        centre_px: [f32::NAN; crate::MAX_POINTS],
        peak_dn: [0.0; crate::MAX_POINTS],
    };
}

impl Default for LineTruth {
    fn default() -> Self {
        Self::NONE
    }
}

/// The emulator's truth about one camera frame (`{ns}/frame_truth`, beside
/// `{ns}/truth` with the same seq): where each sheet's line was drawn, the
/// centres an extraction should find. Its own service rather than fields of
/// `SimTruth`: at 16 KiB it would multiply the size of every per-tick truth
/// that runs, tests and the demo keep (peaks mode has no frames).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("reach.FrameTruth.v9")]
pub struct FrameTruth {
    /// seq = the frame's seq (and frame id) and its `SimTruth`'s; stamp and
    /// sim time as the frame's.
    pub header: Header,
    /// Per sheet, in the scenario's order.
    pub lines: [LineTruth; crate::MAX_SHEETS],
}
