//! The per-frame work, whatever the frames' source: check the header,
//! extract every sheet's peaks, judge the frame, and write the stripe
//! sample. The binary runs it on each frame it acquires; `reach replay`
//! runs it again on a recording's frames (reach-rec), so a replay extracts
//! exactly as reach-cam did.

use crate::check::{self, Expected, FrameRejection};
use crate::config::CamConfig;
use crate::extract::{Extractor, Image, PeakCounts, Region, Scan};
use ipc_types::frame::FrameInfo;
use ipc_types::{Header, MAX_SHEETS, POINT_WIDTH_UNIT_PX, StripePoint, StripeSample};

/// A head's extraction with its state between frames (tracking windows,
/// the last usable frame's id).
#[derive(Debug, Clone)]
pub struct FrameExtraction {
    config: CamConfig,
    extractor: Extractor,
    expected: Expected,
    region: Region,
    full: f32,
    last_frame_id: Option<u64>,
}

impl FrameExtraction {
    /// The instruction set the extraction runs on (`Extractor::instruction_set`).
    #[must_use]
    pub fn instruction_set(&self) -> &'static str {
        self.extractor.instruction_set()
    }

    /// The extraction `config` asks for.
    #[must_use]
    pub fn new(config: &CamConfig) -> Self {
        let full = ((1u32 << config.camera.bit_depth) - 1) as f32;
        let scans: Vec<Scan> = config.sheets.iter().map(|s| s.scan).collect();
        Self {
            config: config.clone(),
            extractor: Extractor::new(config.extraction, &scans, full),
            expected: Expected {
                pixel_format: config.pixel_code(),
                bit_depth: config.camera.bit_depth,
                width: config.camera.width,
                height: config.camera.height,
            },
            region: region(config),
            full,
            last_frame_id: None,
        }
    }

    /// The extractor (its peaks of the last frame).
    #[must_use]
    pub const fn extractor(&self) -> &Extractor {
        &self.extractor
    }

    /// Forgets the tracking windows (a camera opened again).
    pub fn reset(&mut self) {
        self.extractor.reset();
    }

    /// The last usable frame's id.
    #[must_use]
    pub const fn last_frame_id(&self) -> Option<u64> {
        self.last_frame_id
    }

    /// Checks one frame (`data`: its pixels, `None` if there are none) and
    /// extracts its peaks; the counts of what the extraction dropped come
    /// back with the verdict (zero when the header was refused). A frame
    /// without laser or saturated resets the tracking windows.
    pub fn process(
        &mut self,
        info: &FrameInfo,
        data: Option<&[u8]>,
    ) -> (PeakCounts, Result<(), FrameRejection>) {
        let mut counts = PeakCounts::default();
        let verdict = check::header(info, &self.expected, self.last_frame_id).and_then(|()| {
            let data = data.ok_or(FrameRejection::Size)?;
            let image = Image::new(
                data,
                info.width as usize,
                info.height as usize,
                info.stride_bytes as usize,
                info.bit_depth > 8,
            )
            .ok_or(FrameRejection::Size)?;
            counts = self.extractor.extract(&image, self.region);
            check::peaks(&counts, &self.config.extraction)
        });
        match verdict {
            Ok(()) => self.last_frame_id = Some(info.frame_id),
            Err(FrameRejection::Saturated | FrameRejection::Empty) => {
                self.last_frame_id = Some(info.frame_id);
                // The tracks are no longer trustworthy: search whole.
                self.extractor.reset();
            }
            Err(_) => {}
        }
        (counts, verdict)
    }

    /// Writes the last frame's profiles into a zeroed stripe sample: seq =
    /// frame id, stamp = mid-exposure, points in full-sensor pixels.
    pub fn fill_sample(&self, out: &mut StripeSample, info: &FrameInfo) {
        out.header = Header::new(
            info.frame_id,
            info.exposure_mid_ns(),
            info.header.sim_time_ns,
        );
        out.sheet_count = self.config.sheets.len() as u32;
        let (ox, oy) = (info.offset_x as f32, info.offset_y as f32);
        for (s, sheet) in self.config.sheets.iter().enumerate().take(MAX_SHEETS) {
            let profile = &mut out.sheets[s];
            profile.sheet_id = sheet.id;
            let peaks = self.extractor.peaks(s);
            profile.point_count = peaks.len() as u32;
            for (dst, p) in profile.points.iter_mut().zip(peaks) {
                let (u, v) = match sheet.scan {
                    Scan::Columns => (p.scan as f32, p.centre_px),
                    Scan::Rows => (p.centre_px, p.scan as f32),
                };
                *dst = StripePoint {
                    u: u + ox,
                    v: v + oy,
                    intensity: (p.intensity_dn / self.full).clamp(1e-6, 1.0),
                    flags: (p.width_px / POINT_WIDTH_UNIT_PX)
                        .round()
                        .clamp(0.0, 65_535.0) as u32,
                };
            }
        }
    }
}

/// The search region of a config, frame pixels.
#[must_use]
pub fn region(config: &CamConfig) -> Region {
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
