//! Camera frames in the recording (issue 24, "Frames a person can see"):
//! `{ns}/frame` as `/camera/image` (foxglove.RawImage), the peaks reach-cam
//! found in each recorded frame as `/camera/peaks` (foxglove.ImageAnnotations)
//! and the scenario's nominal intrinsics as `/camera/calibration`
//! (foxglove.CameraCalibration), so Foxglove's Image panel shows what the
//! camera saw with the detected line on top.
//!
//! A frame payload is 2 MiB of capacity, of which a 640 × 480 Mono8 frame
//! uses 300 KiB. The receive thread reads each frame's header in shared
//! memory, decides there whether it is recorded (the decimation, by the
//! frames' own sim-time stamps) and copies only the meaningful pixel bytes
//! of a recorded frame into one of a fixed pool of buffers. A frame arriving
//! while every buffer is queued or being written is counted, not waited
//! for: frames never hold up the recorder's other streams.

use crate::encode::timestamp;
use foxglove::Encode;
use foxglove::messages::{
    CameraCalibration, Color, ImageAnnotations, Point2, PointsAnnotation, RawImage,
    points_annotation,
};
use ipc_types::frame::{Frame, FrameInfo, PIXEL_MONO8, PIXEL_MONO16};
use ipc_types::{LAYOUT_VERSION, MAX_SHEETS, StripeSample};
use std::sync::atomic::{AtomicU64, Ordering};

/// The frame the camera's channels are in: the frame `/tf` and the point
/// cloud already call the camera (x right, y down, z forward: optical).
pub const CAMERA_FRAME_ID: &str = "camera";

/// `--image-rate` when not given, Hz.
pub const DEFAULT_IMAGE_RATE_HZ: f64 = 10.0;

/// Highest `--image-rate` in Hz that is not `full` (a frame per 10 µs of
/// sim time; faster than any camera this cell drives).
pub const MAX_IMAGE_RATE_HZ: f64 = 100_000.0;

/// Recorded frames in flight between the receive thread and the writer at
/// most (each one frame's pixels; 16 × 300 KiB for the workcell's frames).
pub const FRAME_BUFFERS: usize = 16;

/// How many camera frames go into the recording.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ImageRate {
    /// Every frame (what a replay from frames needs).
    Full,
    /// At most this many frames per second of the frames' own time.
    Hz(f64),
}

/// A `--image-rate` value that is neither `full` nor a rate in range.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "--image-rate `{0}`: expected `full` or a rate in Hz, greater than 0 and at most {MAX_IMAGE_RATE_HZ}"
)]
pub struct ImageRateError(pub String);

impl std::str::FromStr for ImageRate {
    type Err = ImageRateError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s.eq_ignore_ascii_case("full") {
            return Ok(Self::Full);
        }
        match s.trim().parse::<f64>() {
            Ok(hz) if hz.is_finite() && hz > 0.0 && hz <= MAX_IMAGE_RATE_HZ => Ok(Self::Hz(hz)),
            _ => Err(ImageRateError(s.to_string())),
        }
    }
}

impl Default for ImageRate {
    fn default() -> Self {
        Self::Hz(DEFAULT_IMAGE_RATE_HZ)
    }
}

/// Picks the frames to record by their sim-time stamps: the first frame,
/// then the first frame at or after each point of a grid `1 / rate` apart,
/// so the recorded rate is the asked one on average whatever the camera's
/// rate (and the wall clock plays no part).
#[derive(Debug, Clone, Copy)]
pub struct Decimator {
    period_ns: u64,
    next_due_ns: Option<u64>,
}

impl Decimator {
    /// For `rate`.
    #[must_use]
    pub fn new(rate: ImageRate) -> Self {
        let period_ns = match rate {
            ImageRate::Full => 0,
            ImageRate::Hz(hz) => (1e9 / hz).round() as u64,
        };
        Self {
            period_ns,
            next_due_ns: None,
        }
    }

    /// Whether the frame stamped `sim_time_ns` is recorded.
    pub fn take(&mut self, sim_time_ns: u64) -> bool {
        if self.period_ns == 0 {
            return true;
        }
        match self.next_due_ns {
            Some(due) if sim_time_ns < due => false,
            Some(due) => {
                // Stay on the grid; a frame far past it (a pause, a time
                // jump) starts the grid again from itself.
                let next = due + self.period_ns;
                self.next_due_ns = Some(if sim_time_ns >= next {
                    sim_time_ns + self.period_ns
                } else {
                    next
                });
                true
            }
            None => {
                self.next_due_ns = Some(sim_time_ns + self.period_ns);
                true
            }
        }
    }
}

/// Frames lost before the recorder took them, from the frame counter: a
/// camera's counter may advance by more than one per frame (reach-sim in
/// realtime numbers its frames by simulation step), so the smallest advance
/// seen is taken as the camera's step and a larger one counts the frames
/// between. A counter going back (a camera restarted) starts again.
#[derive(Debug, Clone, Copy, Default)]
pub struct FrameGaps {
    last: Option<u64>,
    step: Option<u64>,
}

impl FrameGaps {
    /// Accounts frame `seq`; returns how many frames are missing before it.
    pub fn see(&mut self, seq: u64) -> u64 {
        let gap = match self.last {
            Some(last) if seq > last => {
                let advance = seq - last;
                let step = self.step.map_or(advance, |s| s.min(advance));
                self.step = Some(step);
                (advance / step).saturating_sub(1)
            }
            Some(_) => {
                self.step = None;
                0
            }
            None => 0,
        };
        self.last = Some(seq);
        gap
    }
}

/// Why a frame was not recorded although it was due.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameRejection {
    /// Written by another layout of the frame types.
    #[error("frame header of another layout version")]
    Layout,
    /// A pixel format this recorder cannot name, or a bit depth its format cannot hold.
    #[error("unknown pixel format or a bit depth the format cannot hold")]
    Format,
    /// No pixels, a stride under one row, or more bytes than a payload holds.
    #[error("frame size or stride inconsistent")]
    Size,
}

/// The Foxglove encoding of a frame whose header is consistent.
pub fn encoding(info: &FrameInfo) -> Result<&'static str, FrameRejection> {
    if info.header.layout_version != LAYOUT_VERSION {
        return Err(FrameRejection::Layout);
    }
    let name = match (info.pixel_format, info.bit_depth) {
        (PIXEL_MONO8, 8) => "mono8",
        (PIXEL_MONO16, 9..=16) => "mono16",
        _ => return Err(FrameRejection::Format),
    };
    if info.width == 0 || info.height == 0 || info.data_bytes().is_none() {
        return Err(FrameRejection::Size);
    }
    Ok(name)
}

/// One recorded frame, copied out of shared memory: its header and its
/// `stride × height` pixel bytes.
#[derive(Debug, Default)]
pub struct CapturedFrame {
    /// The frame's header.
    pub info: FrameInfo,
    /// `mono8` or `mono16`.
    pub encoding: &'static str,
    /// The meaningful pixel bytes, row-major, `info.stride_bytes` per row.
    pub data: Vec<u8>,
}

impl CapturedFrame {
    /// Copies `frame` in (reusing this buffer's memory), if its header is consistent.
    pub fn copy_from(&mut self, frame: &Frame) -> Result<(), FrameRejection> {
        self.encoding = encoding(&frame.info)?;
        let data = frame.data().ok_or(FrameRejection::Size)?;
        self.info = frame.info;
        self.data.clear();
        self.data.extend_from_slice(data);
        Ok(())
    }
}

/// The receive thread's account of `{ns}/frame`, read by the writer for the
/// file's totals (all counts since start).
#[derive(Debug, Default)]
pub struct FrameTally {
    /// Frames received.
    pub seen: AtomicU64,
    /// Frames missing from the seq range received (overwritten in the
    /// subscriber's queue before the recorder took them).
    pub gaps: AtomicU64,
    /// Frames not due at the configured `--image-rate`.
    pub skipped: AtomicU64,
    /// Due frames dropped because every frame buffer was still in use (the writer behind).
    pub dropped_busy: AtomicU64,
    /// Due frames of another layout version.
    pub rejected_layout: AtomicU64,
    /// Due frames of an unknown format or bit depth.
    pub rejected_format: AtomicU64,
    /// Due frames with an inconsistent size or stride.
    pub rejected_size: AtomicU64,
}

impl FrameTally {
    /// Counts one rejection under its cause.
    pub fn reject(&self, why: FrameRejection) {
        let slot = match why {
            FrameRejection::Layout => &self.rejected_layout,
            FrameRejection::Format => &self.rejected_format,
            FrameRejection::Size => &self.rejected_size,
        };
        slot.fetch_add(1, Ordering::Relaxed);
    }

    /// Every counter by its name in the file's totals (`frame.NAME`).
    #[must_use]
    pub fn entries(&self) -> [(&'static str, u64); 7] {
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        [
            ("seen", get(&self.seen)),
            ("gaps", get(&self.gaps)),
            ("skipped", get(&self.skipped)),
            ("dropped_busy", get(&self.dropped_busy)),
            ("rejected_layout", get(&self.rejected_layout)),
            ("rejected_format", get(&self.rejected_format)),
            ("rejected_size", get(&self.rejected_size)),
        ]
    }
}

/// `/camera/image`: the frame as foxglove.RawImage, stamped with its sim
/// time at mid-exposure (the log time of every other channel is sim time).
/// The pixels are lent to the message and come back into `frame`'s buffer,
/// so encoding copies them once, into `out`.
pub fn raw_image(frame: &mut CapturedFrame, out: &mut Vec<u8>) {
    let info = &frame.info;
    let image = RawImage {
        timestamp: Some(timestamp(info.header.sim_time_ns)),
        frame_id: CAMERA_FRAME_ID.into(),
        width: info.width,
        height: info.height,
        encoding: frame.encoding.into(),
        step: info.stride_bytes,
        data: foxglove::bytes::Bytes::from(std::mem::take(&mut frame.data)),
    };
    out.clear();
    out.reserve(image.encoded_len().unwrap_or(0));
    let _ = image.encode(out);
    frame.data = Vec::from(image.data);
}

/// Colour of each sheet's peaks in the Image panel.
const SHEET_COLOURS: [(f64, f64, f64); 4] = [
    (1.0, 0.15, 0.1),
    (0.1, 0.8, 1.0),
    (1.0, 0.85, 0.1),
    (0.6, 1.0, 0.2),
];

/// `/camera/peaks`: the peaks of stripe sample `s` (reach-cam's, for the
/// frame whose id is its seq), one points annotation per sheet, stamped
/// like that frame's image.
///
/// A stripe point's (u, v) puts pixel centres at integers (the renderer's
/// and reach-cam's convention); Foxglove's image annotations put the origin
/// at the top-left corner of the top-left pixel. Each point is therefore
/// drawn at (u + ½, v + ½): the same place in the image.
#[must_use]
pub fn peak_annotations(s: &StripeSample) -> Vec<u8> {
    let stamp = timestamp(s.header.sim_time_ns);
    let points = s
        .sheets
        .iter()
        .take((s.sheet_count as usize).min(MAX_SHEETS))
        .enumerate()
        .map(|(i, profile)| {
            let (r, g, b) = SHEET_COLOURS[i % SHEET_COLOURS.len()];
            PointsAnnotation {
                timestamp: Some(stamp),
                r#type: points_annotation::Type::Points as i32,
                points: profile
                    .points()
                    .unwrap_or(&[])
                    .iter()
                    .map(|p| Point2 {
                        x: f64::from(p.u) + PIXEL_CENTRE,
                        y: f64::from(p.v) + PIXEL_CENTRE,
                    })
                    .collect(),
                outline_color: Some(Color { r, g, b, a: 1.0 }),
                thickness: 2.0,
                ..PointsAnnotation::default()
            }
        })
        .collect();
    let annotations = ImageAnnotations {
        timestamp: Some(stamp),
        points,
        ..ImageAnnotations::default()
    };
    let mut buf = Vec::with_capacity(annotations.encoded_len().unwrap_or(0));
    let _ = annotations.encode(&mut buf);
    buf
}

/// From a stripe point's pixel coordinate to Foxglove's image coordinate.
pub const PIXEL_CENTRE: f64 = 0.5;

/// `/camera/calibration` for a frame of `info`'s size and offset: K from
/// the intrinsics [α_u, α_v, u0, v0] (the principal point moved by the
/// frame's ROI offset), no distortion (plumb_bob, zeros), R = I, P = [K|0].
#[must_use]
pub fn calibration(intrinsics: [f64; 4], info: &FrameInfo) -> Vec<u8> {
    let [au, av, u0, v0] = intrinsics;
    let (cx, cy) = (u0 - f64::from(info.offset_x), v0 - f64::from(info.offset_y));
    let message = CameraCalibration {
        timestamp: Some(timestamp(info.header.sim_time_ns)),
        frame_id: CAMERA_FRAME_ID.into(),
        width: info.width,
        height: info.height,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: vec![au, 0.0, cx, 0.0, av, cy, 0.0, 0.0, 1.0],
        r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: vec![au, 0.0, cx, 0.0, 0.0, av, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
    };
    let mut buf = Vec::with_capacity(message.encoded_len().unwrap_or(0));
    let _ = message.encode(&mut buf);
    buf
}

#[cfg(test)]
mod tests {
    use super::*;
    use foxglove::Decode;
    use ipc_types::Header;

    #[test]
    fn image_rates_parse_and_a_bad_one_names_the_flag() {
        assert_eq!("full".parse::<ImageRate>(), Ok(ImageRate::Full));
        assert_eq!("2.5".parse::<ImageRate>(), Ok(ImageRate::Hz(2.5)));
        for bad in ["0", "-3", "nan", "inf", "fast", "", "1e9"] {
            let e = bad.parse::<ImageRate>().unwrap_err().to_string();
            assert!(e.starts_with("--image-rate"), "{bad}: {e}");
        }
    }

    #[test]
    fn decimation_follows_the_stamps_at_the_asked_rate() {
        // A 100 Hz camera (10 ms of sim time apart), recorded at 10 Hz.
        let mut d = Decimator::new(ImageRate::Hz(10.0));
        let taken: Vec<u64> = (0..100u64)
            .map(|k| 5_000_000 + k * 10_000_000)
            .filter(|&t| d.take(t))
            .collect();
        assert_eq!(taken.len(), 10);
        assert!(taken.windows(2).all(|w| w[1] - w[0] == 100_000_000));
        // A 30 Hz camera at 7 Hz: the grid keeps the average rate.
        let mut d = Decimator::new(ImageRate::Hz(7.0));
        let n = (0..300u64)
            .map(|k| k * 1_000_000_000 / 30)
            .filter(|&t| d.take(t))
            .count();
        assert_eq!(n, 70);
        let mut d = Decimator::new(ImageRate::Full);
        assert!((0..5).all(|_| d.take(0)));
    }

    #[test]
    fn lost_frames_are_counted_in_the_cameras_own_step() {
        let count = |seqs: &[u64]| {
            let mut g = FrameGaps::default();
            seqs.iter().map(|&s| g.see(s)).sum::<u64>()
        };
        assert_eq!(count(&[1, 2, 3, 5, 9]), 4);
        assert_eq!(count(&[1, 11, 21, 51, 61]), 2);
        assert_eq!(count(&[1, 11, 21, 3, 4, 6]), 1);
        assert_eq!(count(&[7]), 0);
    }

    fn info(format: u32, bit_depth: u32, width: u32, height: u32, stride: u32) -> FrameInfo {
        FrameInfo {
            header: Header::new(1, 2, 3),
            pixel_format: format,
            bit_depth,
            width,
            height,
            stride_bytes: stride,
            ..FrameInfo::default()
        }
    }

    #[test]
    fn inconsistent_headers_are_refused_under_their_cause() {
        assert_eq!(encoding(&info(PIXEL_MONO8, 8, 640, 480, 640)), Ok("mono8"));
        assert_eq!(
            encoding(&info(PIXEL_MONO16, 12, 640, 480, 1280)),
            Ok("mono16")
        );
        let size = Err(FrameRejection::Size);
        assert_eq!(encoding(&info(PIXEL_MONO8, 8, 640, 480, 639)), size);
        assert_eq!(encoding(&info(PIXEL_MONO16, 16, 640, 480, 640)), size);
        assert_eq!(encoding(&info(PIXEL_MONO8, 8, 0, 480, 640)), size);
        assert_eq!(encoding(&info(PIXEL_MONO8, 8, 1024, 4096, 1024)), size);
        let format = Err(FrameRejection::Format);
        assert_eq!(encoding(&info(0x0101_0101, 8, 640, 480, 640)), format);
        assert_eq!(encoding(&info(PIXEL_MONO8, 12, 640, 480, 640)), format);
        assert_eq!(encoding(&info(PIXEL_MONO16, 8, 640, 480, 1280)), format);
        let mut old = info(PIXEL_MONO8, 8, 640, 480, 640);
        old.header.layout_version = LAYOUT_VERSION + 1;
        assert_eq!(encoding(&old), Err(FrameRejection::Layout));
    }

    #[test]
    fn the_calibration_is_k_of_the_intrinsics_shifted_by_the_roi() {
        let mut i = info(PIXEL_MONO8, 8, 320, 200, 320);
        i.offset_x = 100;
        i.offset_y = 40;
        let c =
            CameraCalibration::decode(&calibration([600.0, 610.0, 320.0, 240.0], &i)[..]).unwrap();
        assert_eq!((c.width, c.height), (320, 200));
        assert_eq!(
            c.k,
            vec![600.0, 0.0, 220.0, 0.0, 610.0, 200.0, 0.0, 0.0, 1.0]
        );
        assert_eq!(&c.p[..3], &c.k[..3]);
        assert_eq!(c.p[3], 0.0);
        assert_eq!(c.frame_id, CAMERA_FRAME_ID);
    }
}
