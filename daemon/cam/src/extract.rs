//! Sub-pixel laser-line extraction: one peak per scan line (a column for a
//! line that runs across the image, a row for one that runs down it), as
//! laser profilers compute on board (`../shared/notes/camera.md`).
//!
//! Per scan line: the search runs over a tracking window of ±`window_px`
//! around the previous frame's peak on that line (the whole ROI when there
//! is none); the brightest pixel above `threshold_dn` seeds the peak; the
//! run of pixels above the threshold around it, at most ±`half_width_px`,
//! is the peak's support. A second run inside the window reaching
//! `ambiguity_ratio` of the peak is a second candidate line: the scan line
//! is dropped (counted). The centre is the thresholded centre of gravity
//! over the support refined by a centroid over a window symmetric about it
//! (`refined`, the default), the thresholded centre of gravity alone
//! (`cog`), the 3-point Gaussian (log-parabola) or parabola fit at the
//! brightest pixel, or that pixel itself (`argmax`). The thresholded centre
//! locks to pixels: where the support's ends fall moves it by up to
//! 0.01–0.03 px with the line's sub-pixel phase, an error that does not
//! average away while the line stands still, so a servo converges off by
//! it; the refinement (pixels less the background, ±2.5σ in whole half
//! pixels, the end pixels weighed by their overlap) takes that to about
//! 0.002 px at no cost in noise. The 3-point
//! Gaussian, on the support minus the window's background, also gives the
//! line's width σ; a line wider than `max_width_px` is dropped (counted). A
//! saturated peak (flat top) keeps the centre of gravity, whatever the
//! estimator, and skips the width check; the frame's verdict on saturation
//! is the caller's.
//!
//! Where the two lines of a cross-hair cross, each lights the other's scan
//! lines from end to end: peaks within `crossing_mask_px` of the crossing
//! (found from a trimmed straight fit of each line) are dropped (counted).
//!
//! All buffers are sized at construction; [`Extractor::extract`] allocates
//! nothing.

// The passes over a block's lanes combine conditions with `&` and `|`:
// the lazy operators branch per lane, which keeps a pass scalar.
#![allow(clippy::needless_bitwise_bool)]

use ipc_types::MAX_POINTS;

/// How a sheet's line is scanned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Scan {
    /// One peak per column (the line runs across the image).
    Columns,
    /// One peak per row (the line runs down the image).
    Rows,
}

/// The sub-pixel estimator of a peak's centre.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Estimator {
    /// The thresholded centre of gravity, refined: the centroid of the
    /// pixels less the background over a window symmetric about the
    /// estimate (±2σ of the line, at least ±2.5 px, the end pixels weighed
    /// by their overlap), twice. The thresholded centre alone is biased by
    /// up to 0.02–0.03 px with the line's sub-pixel phase (where the
    /// support's ends fall); the symmetric window is not.
    Refined,
    /// Thresholded centre of gravity over the peak's support.
    Cog,
    /// 3-point Gaussian: a parabola through the logarithms.
    Gaussian,
    /// 3-point parabola (biased on a Gaussian profile; for comparison).
    Parabola,
    /// The brightest pixel (whole pixels; for comparison).
    Argmax,
}

/// `[extraction]`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExtractSettings {
    /// A peak's pixels are those above this, DN.
    pub threshold_dn: f64,
    /// Tracking window: ± this many pixels around the previous peak.
    pub window_px: u32,
    /// A peak's support extends at most this far from its brightest pixel.
    pub half_width_px: u32,
    /// The centre estimator.
    pub estimator: Estimator,
    /// Lines wider than this σ, pixels, are dropped.
    pub max_width_px: f64,
    /// A second run above the threshold reaching this fraction of the
    /// peak in the window makes the scan line ambiguous.
    pub ambiguity_ratio: f64,
    /// Peaks this close to a cross-hair's crossing (pixels along the scan
    /// direction) are dropped; 0: no mask.
    pub crossing_mask_px: f64,
    /// A frame with fewer peaks than this over all sheets shows no laser.
    pub min_points: u32,
    /// A frame with more than this fraction of saturated peaks is rejected.
    pub max_saturated_fraction: f64,
}

impl Default for ExtractSettings {
    fn default() -> Self {
        Self {
            threshold_dn: 30.0,
            window_px: 12,
            half_width_px: 6,
            estimator: Estimator::Refined,
            max_width_px: 5.0,
            ambiguity_ratio: 0.5,
            crossing_mask_px: 8.0,
            min_points: 16,
            max_saturated_fraction: 0.5,
        }
    }
}

/// A frame's pixels, read-only.
#[derive(Debug, Clone, Copy)]
pub struct Image<'a> {
    data: &'a [u8],
    width: usize,
    height: usize,
    stride: usize,
    wide: bool,
}

impl<'a> Image<'a> {
    /// A view of `data` (row-major, `stride` bytes a row; `wide`: 16-bit
    /// little-endian pixels); `None` when `data` is too short.
    #[must_use]
    pub fn new(
        data: &'a [u8],
        width: usize,
        height: usize,
        stride: usize,
        wide: bool,
    ) -> Option<Self> {
        let row = width * if wide { 2 } else { 1 };
        (stride >= row && height > 0 && data.len() >= stride * (height - 1) + row).then_some(Self {
            data,
            width,
            height,
            stride,
            wide,
        })
    }

    /// Pixels per row.
    #[must_use]
    pub const fn width(&self) -> usize {
        self.width
    }

    /// Rows.
    #[must_use]
    pub const fn height(&self) -> usize {
        self.height
    }

    /// The pixel at column `x`, row `y`.
    #[inline]
    #[must_use]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        if self.wide {
            let i = y * self.stride + 2 * x;
            f32::from(u16::from_le_bytes([self.data[i], self.data[i + 1]]))
        } else {
            f32::from(self.data[y * self.stride + x])
        }
    }
}

/// The search region, frame pixels: columns `x0..x1`, rows `y0..y1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Region {
    /// First column.
    pub x0: usize,
    /// One past the last column.
    pub x1: usize,
    /// First row.
    pub y0: usize,
    /// One past the last row.
    pub y1: usize,
}

/// One peak.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Peak {
    /// The scan line (column or row index in the frame).
    pub scan: u32,
    /// Sub-pixel centre along the scan line, frame pixels.
    pub centre_px: f32,
    /// The brightest pixel's value, DN.
    pub intensity_dn: f32,
    /// The line's Gaussian σ along the scan line, pixels.
    pub width_px: f32,
    /// The brightest pixel is at full scale.
    pub saturated: bool,
}

/// What one frame's extraction dropped and found.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PeakCounts {
    /// Peaks kept, all sheets.
    pub found: u32,
    /// Of those, saturated.
    pub saturated: u32,
    /// Dropped: line too wide.
    pub too_wide: u32,
    /// Dropped: two candidate lines in the window.
    pub ambiguous: u32,
    /// Dropped: at a cross-hair's crossing.
    pub masked: u32,
}

/// One sheet's state: its scan direction, the previous frame's peaks (the
/// tracking windows), this frame's peaks, a scan-line buffer.
#[derive(Debug, Clone)]
struct SheetState {
    scan: Scan,
    /// The pixel of the previous frame's peak on each scan line (its
    /// centre, floored), or `NO_PEAK`.
    previous: Vec<u32>,
    peaks: Vec<Peak>,
    /// A block of scan lines' pixels (up to one row per position along
    /// them).
    block: Vec<U16s>,
    /// The block rows' running maxima and sums.
    scans: Vec<Scans>,
}

/// The extractor of a head's sheets.
#[derive(Debug, Clone)]
pub struct Extractor {
    settings: ExtractSettings,
    code: Code,
    full_scale: f32,
    sheets: Vec<SheetState>,
}

impl Extractor {
    /// An extractor for sheets scanned as `scans`, on frames whose full
    /// scale is `full_scale` DN.
    #[must_use]
    pub fn new(settings: ExtractSettings, scans: &[Scan], full_scale: f32) -> Self {
        let sheets = scans
            .iter()
            .map(|&scan| SheetState {
                scan,
                previous: vec![NO_PEAK; MAX_POINTS],
                peaks: Vec::with_capacity(MAX_POINTS),
                block: vec![U16s([0; LANES]); MAX_POINTS],
                scans: vec![Scans::ZERO; MAX_POINTS + 1],
            })
            .collect();
        Self {
            settings,
            code: Code::detect(),
            full_scale,
            sheets,
        }
    }

    /// The same extractor running the code compiled for the target's
    /// baseline instruction set whatever the CPU. Its results are the same
    /// bit for bit: the vector code differs only in the width of the
    /// integer passes, and no floating-point operation is reordered or
    /// fused.
    #[must_use]
    pub fn on_baseline_code(mut self) -> Self {
        self.code = Code::Baseline;
        self
    }

    /// The instruction set the extraction runs on: `"avx2"` or
    /// `"baseline"`.
    #[must_use]
    pub fn instruction_set(&self) -> &'static str {
        match self.code {
            Code::Baseline => "baseline",
            #[cfg(target_arch = "x86_64")]
            Code::Avx2 => "avx2",
        }
    }

    /// Forgets the tracking windows (the next frame is searched whole).
    pub fn reset(&mut self) {
        for s in &mut self.sheets {
            s.previous.fill(NO_PEAK);
        }
    }

    /// The last frame's peaks of sheet `s` (in scan order).
    #[must_use]
    pub fn peaks(&self, s: usize) -> &[Peak] {
        &self.sheets[s].peaks
    }

    /// Extracts every sheet's peaks from `image` inside `region`.
    pub fn extract(&mut self, image: &Image<'_>, region: Region) -> PeakCounts {
        let mut counts = PeakCounts::default();
        let (settings, full) = (self.settings, self.full_scale);
        let kernel = Kernel {
            settings,
            threshold: Threshold::new(settings.threshold_dn),
            full,
        };
        match self.code {
            Code::Baseline => {
                // The frame is new to this core's caches: its windows'
                // cache lines are requested first, all at once (loads
                // that nothing waits on), so that their misses overlap
                // instead of stalling the extraction one scan line at a
                // time.
                let mut touched = 0u8;
                for sheet in &self.sheets {
                    window_lines(sheet, image, region, &settings, (0, MAX_POINTS), |at| {
                        touched ^= image.data[at];
                    });
                }
                std::hint::black_box(touched);
                for sheet in &mut self.sheets {
                    extract_sheet(sheet, image, region, &kernel, &mut counts, |_| {});
                }
            }
            #[cfg(target_arch = "x86_64")]
            #[allow(unsafe_code)]
            // SAFETY: `Code::Avx2` is chosen only on a CPU that reports
            // AVX2 (`Code::detect`).
            Code::Avx2 => unsafe {
                extract_sheets_avx2(&mut self.sheets, image, region, &kernel, &mut counts);
            },
        }
        if settings.crossing_mask_px > 0.0 {
            mask_crossings(&mut self.sheets, settings.crossing_mask_px, &mut counts);
        }
        for sheet in &self.sheets {
            counts.found += sheet.peaks.len() as u32;
            counts.saturated += sheet.peaks.iter().filter(|p| p.saturated).count() as u32;
        }
        counts
    }
}

/// No peak on this scan line last frame.
const NO_PEAK: u32 = u32::MAX;

/// The scan line's search range along it: the pixels within `window` of
/// the previous peak's pixel, and one more past it (the centre lies inside
/// that pixel); the whole of `along` when there is none.
#[inline]
fn search_range(previous: u32, window: usize, along: (usize, usize)) -> (usize, usize) {
    if previous == NO_PEAK {
        along
    } else {
        let at = previous as usize;
        (
            at.saturating_sub(window).max(along.0),
            (at + window + 2).min(along.1),
        )
    }
}

/// The scan and along ranges of `region` for a sheet scanned as `scan`.
const fn ranges(scan: Scan, region: Region) -> ((usize, usize), (usize, usize)) {
    match scan {
        Scan::Columns => ((region.x0, region.x1), (region.y0, region.y1)),
        Scan::Rows => ((region.y0, region.y1), (region.x0, region.x1)),
    }
}

/// Calls `each` with the offset in the frame of a byte of each cache line
/// the tracking windows of the sheet's scan lines `lines` cover: of each
/// row's window (a sheet scanned by rows), or, scanned by columns, of the
/// first and last of the columns over the rows their windows span.
#[allow(clippy::inline_always)]
#[inline(always)]
fn window_lines(
    sheet: &SheetState,
    image: &Image<'_>,
    region: Region,
    settings: &ExtractSettings,
    lines: (usize, usize),
    mut each: impl FnMut(usize),
) {
    let (scans, along) = ranges(sheet.scan, region);
    let window = settings.window_px as usize;
    let bytes = if image.wide { 2 } else { 1 };
    let (start, end) = (lines.0.max(scans.0), lines.1.min(scans.1).min(MAX_POINTS));
    if start >= end {
        return;
    }
    match sheet.scan {
        Scan::Rows => {
            for i in start..end {
                let previous = sheet.previous[i];
                let (lo, hi) = search_range(previous, window, along);
                if previous == NO_PEAK || hi <= lo {
                    continue;
                }
                let row = i * image.stride;
                let (first, last) = (row + bytes * lo, row + bytes * hi - 1);
                for at in (first..last).step_by(64) {
                    each(at);
                }
                each(last);
            }
        }
        Scan::Columns => {
            let (mut lo, mut hi) = (usize::MAX, 0);
            for &previous in &sheet.previous[start..end] {
                if previous != NO_PEAK {
                    let (l, h) = search_range(previous, window, along);
                    (lo, hi) = (lo.min(l), hi.max(h));
                }
            }
            // A row's stretch of these columns lies in one or two cache
            // lines; the first is skipped where the columns before these
            // began in it (its block requested it).
            let base = image.data.as_ptr() as usize;
            let (c0, c1) = (bytes * start, bytes * end - 1);
            let line = |r: usize, c: usize| (base + r * image.stride + c) / 64;
            for r in lo..hi {
                let (first, last) = (line(r, c0), line(r, c1));
                if start == scans.0 || line(r, c0 - bytes) != first {
                    each(r * image.stride + c0);
                }
                if last != first {
                    each(r * image.stride + c1);
                }
            }
        }
    }
}

/// Scan lines extracted side by side: a block of this many adjacent scan
/// lines is one set of lanes, each pass over the block one vector
/// operation per position along the lines.
const LANES: usize = 16;

/// One 16-bit value per lane (aligned, so that a pass keeps its lanes in
/// one vector register).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(C, align(32))]
struct U16s([u16; LANES]);

/// One 32-bit value per lane.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(C, align(64))]
struct U32s([u32; LANES]);

/// The instruction set the extraction's passes run on, chosen once per
/// extractor from what the CPU reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Code {
    /// The target's baseline (SSE2 on x86-64).
    Baseline,
    /// AVX2: a block's 16 lanes of 16 bits in one register, with the
    /// unsigned 16-bit minimum and maximum that SSE2 lacks.
    #[cfg(target_arch = "x86_64")]
    Avx2,
}

impl Code {
    fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            return Self::Avx2;
        }
        Self::Baseline
    }
}

/// What a block's peaks are found with: the settings, the threshold and
/// the frame's full scale.
#[derive(Debug, Clone, Copy)]
struct Kernel {
    settings: ExtractSettings,
    threshold: Threshold,
    full: f32,
}

/// [`extract_sheet`] on every sheet, compiled for AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn extract_sheets_avx2(
    sheets: &mut [SheetState],
    image: &Image<'_>,
    region: Region,
    kernel: &Kernel,
    counts: &mut PeakCounts,
) {
    use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
    for sheet in sheets {
        // The cache lines of the windows two blocks ahead are prefetched
        // while a block is extracted (as the baseline code touches them
        // all first, but without holding the pipeline on their misses).
        extract_sheet(sheet, image, region, kernel, counts, |at| {
            _mm_prefetch::<_MM_HINT_T0>(image.data[at..].as_ptr().cast());
        });
    }
}

/// One sheet's peaks, a block of [`LANES`] adjacent scan lines at a time.
// This and what it calls are inlined into each instruction set's caller,
// so that all of it is compiled for that set.
#[allow(clippy::inline_always)]
#[inline(always)]
fn extract_sheet(
    sheet: &mut SheetState,
    image: &Image<'_>,
    region: Region,
    kernel: &Kernel,
    counts: &mut PeakCounts,
    mut prefetch: impl FnMut(usize),
) {
    sheet.peaks.clear();
    let (scans, along) = ranges(sheet.scan, region);
    let ahead = 2 * LANES;
    window_lines(
        sheet,
        image,
        region,
        &kernel.settings,
        (scans.0, scans.0 + ahead),
        &mut prefetch,
    );
    let along = (along.0.min(MAX_POINTS), along.1.min(MAX_POINTS));
    let window = kernel.settings.window_px as usize;
    let end = scans.1.min(MAX_POINTS);
    let mut first = scans.0;
    while first < end {
        let next = first + ahead;
        window_lines(
            sheet,
            image,
            region,
            &kernel.settings,
            (next, next + LANES),
            &mut prefetch,
        );
        let n = (end - first).min(LANES);
        // Each lane's search window wlo..whi along its scan line (empty:
        // the lane is idle); the block covers the union of them.
        let (mut wlo, mut whi) = (U16s([0; LANES]), U16s([0; LANES]));
        let (mut r0, mut r1) = (usize::MAX, 0);
        for j in 0..n {
            let i = first + j;
            let (lo, hi) = search_range(sheet.previous[i], window, along);
            sheet.previous[i] = NO_PEAK;
            if hi > lo + 2 {
                (wlo.0[j], whi.0[j]) = (lo as u16, hi as u16);
                (r0, r1) = (r0.min(lo), r1.max(hi));
            }
        }
        if r1 > r0 {
            let rows = &mut sheet.block[..r1 - r0];
            fill_block(image, sheet.scan, first, n, r0, &wlo, &whi, rows);
            let bounds = (r0 as u16, wlo, whi);
            block_peaks(
                rows,
                &mut sheet.scans,
                bounds,
                kernel,
                first,
                &mut sheet.peaks,
                counts,
            );
        }
        first += n;
    }
    for peak in &sheet.peaks {
        // Centres are non-negative: floor by truncation.
        sheet.previous[peak.scan as usize] = peak.centre_px.max(0.0) as u32;
    }
}

/// The pixels of the scan lines `first..first + n` at the positions
/// `r0..r0 + rows.len()` along them into `rows` (row k, lane j: position
/// r0 + k of scan line first + j), zero outside each lane's window
/// `wlo..whi` and in the lanes past `n`. Scanned by columns, a block row
/// is a stretch of one image row; by rows, the block is the image's
/// transpose.
#[allow(clippy::inline_always)]
#[inline(always)]
fn fill_block(
    image: &Image<'_>,
    scan: Scan,
    first: usize,
    n: usize,
    r0: usize,
    wlo: &U16s,
    whi: &U16s,
    rows: &mut [U16s],
) {
    match scan {
        Scan::Columns => {
            for (row, r) in rows.iter_mut().zip(r0..) {
                let mut v = [0u16; LANES];
                let start = r * image.stride;
                if image.wide {
                    let bytes = &image.data[start + 2 * first..][..2 * n];
                    for (v, b) in v.iter_mut().zip(bytes.chunks_exact(2)) {
                        *v = u16::from_le_bytes([b[0], b[1]]);
                    }
                } else {
                    for (v, &b) in v.iter_mut().zip(&image.data[start + first..][..n]) {
                        *v = u16::from(b);
                    }
                }
                let r = r as u16;
                for j in 0..LANES {
                    let inside = (r >= wlo.0[j]) & (r < whi.0[j]);
                    row.0[j] = if inside { v[j] } else { 0 };
                }
            }
        }
        Scan::Rows => {
            rows.fill(U16s([0; LANES]));
            for j in 0..n {
                let (lo, hi) = (usize::from(wlo.0[j]), usize::from(whi.0[j]));
                if hi <= lo {
                    continue;
                }
                let start = (first + j) * image.stride;
                let rows = &mut rows[lo - r0..hi - r0];
                if image.wide {
                    let bytes = &image.data[start + 2 * lo..][..2 * (hi - lo)];
                    for (row, b) in rows.iter_mut().zip(bytes.chunks_exact(2)) {
                        row.0[j] = u16::from_le_bytes([b[0], b[1]]);
                    }
                } else {
                    for (row, &b) in rows.iter_mut().zip(&image.data[start + lo..hi + start]) {
                        row.0[j] = u16::from(b);
                    }
                }
            }
        }
    }
}

/// A block of scan lines: `rows[k].0[j]` is the pixel at position
/// `r0 + k` along lane j's scan line, zero outside its window `wlo..whi`;
/// with, from the passes over it, each lane's running maximum from either
/// end and running sums (`scans`).
struct Block<'a> {
    rows: &'a [U16s],
    scans: &'a [Scans],
    r0: u16,
    wlo: U16s,
    whi: U16s,
}

/// The running values at one block row k, per lane: the maximum of the
/// pixels before it (`before`) and from it on (`after`), and Σv and Σv·k
/// over the rows before it (wrapping, so a difference of two is exact
/// whenever the sum it stands for fits in 32 bits). A block of n rows has
/// n + 1 of them, the last the totals.
#[derive(Debug, Clone, Copy)]
#[repr(C, align(64))]
struct Scans {
    before: U16s,
    after: U16s,
    sum: U32s,
    moment: U32s,
}

impl Scans {
    const ZERO: Self = Self {
        before: U16s([0; LANES]),
        after: U16s([0; LANES]),
        sum: U32s([0; LANES]),
        moment: U32s([0; LANES]),
    };
}

impl Block<'_> {
    /// The pixel at position `r` along lane `j` (inside the block).
    #[allow(clippy::inline_always)]
    #[inline(always)]
    fn at(&self, r: u16, j: usize) -> u16 {
        self.rows[usize::from(r - self.r0)].0[j]
    }

    /// Σv and Σv·(r − a) over lane `j`'s pixels at positions a..=b (inside
    /// the block, a ≤ b + 1): two differences of running sums, exact as
    /// integers (Σv·(r − a) over at most 129 pixels of 16 bits with
    /// r − a ≤ 128 fits in 32 bits).
    #[allow(clippy::inline_always)]
    #[inline(always)]
    fn sums(&self, j: usize, a: u16, b: u16) -> (u32, u32) {
        let (a, b) = (usize::from(a - self.r0), usize::from(b + 1 - self.r0));
        let (from, to) = (&self.scans[a], &self.scans[b]);
        let sum = to.sum.0[j].wrapping_sub(from.sum.0[j]);
        let moment = to.moment.0[j]
            .wrapping_sub(from.moment.0[j])
            .wrapping_sub((a as u32).wrapping_mul(sum));
        (sum, moment)
    }

    /// Σv over all of lane `j`'s pixels (its window: it is zero outside).
    #[allow(clippy::inline_always)]
    #[inline(always)]
    fn total(&self, j: usize) -> u32 {
        self.scans[self.rows.len()].sum.0[j]
    }

    /// The brightest of lane `j`'s pixels outside the positions rl..=rh.
    #[allow(clippy::inline_always)]
    #[inline(always)]
    fn max_outside(&self, j: usize, rl: u16, rh: u16) -> u16 {
        let (rl, rh) = (usize::from(rl - self.r0), usize::from(rh - self.r0));
        self.scans[rl].before.0[j].max(self.scans[rh + 1].after.0[j])
    }
}

/// The running maxima and sums of a block's rows into `scans`, and each
/// lane's brightest pixel and where it first is (block rows): two passes
/// over the rows, forwards and backwards, each computing every lane at
/// once (the lanes' conditions combined with `&` and `|`, not `&&` and
/// `||`, as a branch per lane would keep a pass scalar).
#[allow(clippy::inline_always)]
#[inline(always)]
fn scan_block(rows: &[U16s], scans: &mut [Scans]) -> ([u16; LANES], [u16; LANES]) {
    let (mut vmax, mut imax) = ([0u16; LANES], [0u16; LANES]);
    let (mut sum, mut moment) = (U32s([0; LANES]), U32s([0; LANES]));
    let mut k = 0u16;
    for (row, out) in rows.iter().zip(scans.iter_mut()) {
        out.before = U16s(vmax);
        out.sum = sum;
        out.moment = moment;
        for j in 0..LANES {
            let v = row.0[j];
            imax[j] = if v > vmax[j] { k } else { imax[j] };
            vmax[j] = vmax[j].max(v);
            sum.0[j] = sum.0[j].wrapping_add(u32::from(v));
            moment.0[j] = moment.0[j].wrapping_add(u32::from(v).wrapping_mul(u32::from(k)));
        }
        k = k.wrapping_add(1);
    }
    let end = &mut scans[rows.len()];
    (end.before, end.sum, end.moment, end.after) = (U16s(vmax), sum, moment, U16s([0; LANES]));
    let mut after = [0u16; LANES];
    for (row, out) in rows.iter().zip(scans.iter_mut()).rev() {
        for j in 0..LANES {
            after[j] = after[j].max(row.0[j]);
        }
        out.after = U16s(after);
    }
    (vmax, imax)
}

/// The peaks of a block's lanes (the scan lines `first`…) appended to
/// `peaks` in scan order, the lanes dropped counted in `counts`.
///
/// Per lane, as for one scan line alone: the brightest pixel (the first of
/// equals) seeds the peak; the run above the threshold around it,
/// rl..=rh, bounded by the window; the support lo..=hi, the run within
/// ±`half_width_px` of the brightest; outside the run, a second candidate
/// line and the background (the pixels more than 2 clear of the run).
/// The block's rows are passed over three times, every lane at once (the
/// running maxima and sums, then the run); each lane's maxima and sums
/// over any stretch are then differences of running values, and the
/// support's, the background's and the refinement's sums cost the same
/// whatever their length. On integer pixels: the search, the run, the
/// outside maximum and the sums of the centres of gravity are exact
/// integer arithmetic; only each lane's centre, background and width are
/// floating point.
#[allow(clippy::inline_always)]
#[inline(always)]
fn block_peaks(
    rows: &[U16s],
    scans: &mut [Scans],
    (r0, wlo, whi): (u16, U16s, U16s),
    kernel: &Kernel,
    first: usize,
    peaks: &mut Vec<Peak>,
    counts: &mut PeakCounts,
) {
    let t = kernel.threshold.above;
    let scans = &mut scans[..=rows.len()];
    let (vmax, imax) = scan_block(rows, scans);
    if vmax.iter().all(|&v| v <= t) {
        return;
    }
    // The run: one past the last pixel at or below the threshold before
    // the brightest, one short of the first after it (pixels outside the
    // window are zero, at or below any threshold). Block rows.
    let (mut rl, mut rh) = ([0u16; LANES], [u16::MAX; LANES]);
    let mut k = 0u16;
    for row in rows {
        for j in 0..LANES {
            let low = row.0[j] <= t;
            let before = if (k < imax[j]) & low {
                k.wrapping_add(1)
            } else {
                0
            };
            let after = if (k > imax[j]) & low {
                k.wrapping_sub(1)
            } else {
                u16::MAX
            };
            rl[j] = rl[j].max(before);
            rh[j] = rh[j].min(after);
        }
        k = k.wrapping_add(1);
    }
    let block = Block {
        rows,
        scans,
        r0,
        wlo,
        whi,
    };
    lane_peaks(
        &block,
        (&vmax, &imax, &rl, &rh),
        kernel,
        first,
        peaks,
        counts,
    );
}

/// Each lane's peak from its brightest pixel and run (block rows), in
/// phases over all lanes: the integer sums, the floating-point centre of
/// gravity and three-point values, their logarithms, the widths and
/// centres, the refinement. Each phase's lanes are independent, so that
/// they overlap (or vectorise) instead of one lane's chain of divisions,
/// logarithm, square root and conversions waiting on the last's.
#[allow(clippy::inline_always)]
#[inline(always)]
fn lane_peaks(
    block: &Block<'_>,
    (vmax, imax, rl, rh): (&[u16; LANES], &[u16; LANES], &[u16; LANES], &[u16; LANES]),
    kernel: &Kernel,
    first: usize,
    peaks: &mut Vec<Peak>,
    counts: &mut PeakCounts,
) {
    let (s, threshold) = (&kernel.settings, kernel.threshold);
    let (r0, last) = (block.r0, block.rows.len() as u16 - 1);
    let hw = s.half_width_px.min(u32::from(u16::MAX)) as u16;
    // Integer sums: the lanes with a peak not ambiguous (`live`), their
    // brightest pixel, support lo..=hi with Σv and Σv·(r − lo), and
    // background sum and count. Positions along the scan line.
    let mut live = [false; LANES];
    let (mut top, mut lo, mut hi) = ([0u16; LANES], [0u16; LANES], [0u16; LANES]);
    let (mut sv, mut svk, mut bg_sum, mut bg_n) =
        ([0u32; LANES], [0u32; LANES], [0u32; LANES], [0u16; LANES]);
    for j in 0..LANES {
        if vmax[j] <= threshold.above {
            continue;
        }
        let (im, rl, rh) = (imax[j] + r0, rl[j] + r0, rh[j].min(last) + r0);
        let second = (s.ambiguity_ratio as f32 * f32::from(vmax[j])).max(threshold.dn);
        if f32::from(block.max_outside(j, rl, rh)) > second {
            counts.ambiguous += 1;
            continue;
        }
        live[j] = true;
        top[j] = im;
        // The background: the window less rl − 2…rh + 2 (which overlaps
        // it, as rl…rh is inside it).
        let (w0, w1) = (block.wlo.0[j], block.whi.0[j] - 1);
        let (n0, n1) = (rl.saturating_sub(2).max(w0), rh.saturating_add(2).min(w1));
        bg_n[j] = (w1 + 1 - w0) - (n1 + 1 - n0);
        bg_sum[j] = block.total(j) - block.sums(j, n0, n1).0;
        lo[j] = rl.max(im.saturating_sub(hw));
        hi[j] = rh.min(im.saturating_add(hw));
        (sv[j], svk[j]) = block.sums(j, lo[j], hi[j]);
    }
    // From here on, every phase is one pass over all the lanes without a
    // branch per lane (the lanes that are not live compute values that
    // are never used; their positions are clamped into the block).
    let t = f64::from(threshold.dn);
    // The background, and the thresholded centre of gravity
    // lo + Σ(v − t)·k / Σ(v − t) over the support's pixels k = 0… (in
    // f64: Σv·k of 16-bit pixels is exact there, and the differences with
    // the threshold's share do not lose it).
    let (mut background, mut cog) = ([0.0f32; LANES], [0.0f32; LANES]);
    for j in 0..LANES {
        let n = bg_n[j];
        let bg = bg_sum[j] as f32 / f32::from(n.max(1));
        background[j] = if n > 0 { bg } else { 0.0 };
        let count = f64::from(hi[j].wrapping_sub(lo[j]).wrapping_add(1));
        let sk = (count - 1.0) * count / 2.0;
        let ratio = (f64::from(svk[j]) - t * sk) / (f64::from(sv[j]) - t * count);
        cog[j] = (f64::from(lo[j]) + ratio) as f32;
    }
    // The three pixels about the brightest less the background (where the
    // brightest is inside the window), and the log-parabola's argument
    // a·c/b² where all three are positive (1 elsewhere: ln 1 = 0).
    let top_row = r0 + last;
    let (mut three, mut has_three) = ([(0.0f32, 0.0f32, 0.0f32); LANES], [false; LANES]);
    let (mut fits, mut curvature_of) = ([false; LANES], [1.0f32; LANES]);
    for j in 0..LANES {
        let im = top[j];
        let below = block.at(im.saturating_sub(1).clamp(r0, top_row), j);
        let above = block.at(im.saturating_add(1).clamp(r0, top_row), j);
        let bg = background[j];
        let (a, b, c) = (
            f32::from(below) - bg,
            f32::from(vmax[j]) - bg,
            f32::from(above) - bg,
        );
        let inside = live[j] & (im > block.wlo.0[j]) & (im.saturating_add(1) < block.whi.0[j]);
        let positive = inside & (a > 0.0) & (b > 0.0) & (c > 0.0);
        three[j] = (a, b, c);
        has_three[j] = inside;
        fits[j] = positive;
        curvature_of[j] = if positive { a * c / (b * b) } else { 1.0 };
    }
    // The log-parabola's curvature d2 = ln a − 2 ln b + ln c = ln(a·c/b²)
    // gives σ = √(−1/d2).
    let d2 = ln_lanes(&curvature_of);
    let mut gaussian = [false; LANES];
    let mut width = [0.0f32; LANES];
    for j in 0..LANES {
        gaussian[j] = fits[j] & (d2[j] < 0.0);
        let q = if gaussian[j] { -1.0 / d2[j] } else { 0.0 };
        width[j] = q.sqrt();
    }
    for j in 0..LANES {
        if live[j] && !gaussian[j] {
            // No three-point fit: the support's second moment.
            let (mut m2, mut wt) = (0.0f32, 0.0f32);
            for r in lo[j]..=hi[j] {
                let weight = f32::from(block.at(r, j)) - background[j];
                m2 += weight * (f32::from(r) - cog[j]).powi(2);
                wt += weight;
            }
            width[j] = (m2 / wt.max(f32::MIN_POSITIVE)).sqrt();
        }
    }
    // The lines too wide (a saturated peak, its top flat, skips the
    // check) and the centres.
    let (mut saturated, mut kept) = ([false; LANES], [false; LANES]);
    let max_width = s.max_width_px as f32;
    for j in 0..LANES {
        saturated[j] = f32::from(vmax[j]) >= kernel.full;
        let wide = !saturated[j] & (width[j] > max_width);
        counts.too_wide += u32::from(live[j] & wide);
        kept[j] = live[j] & !wide;
    }
    let mut centre = cog;
    match s.estimator {
        Estimator::Refined => refine_lanes(block, &cog, &width, &background, hw, &mut centre),
        Estimator::Cog => {}
        Estimator::Argmax => {
            for j in 0..LANES {
                centre[j] = f32::from(top[j]);
            }
        }
        Estimator::Gaussian => {
            // The vertex: 0.5·ln(a/c)/d2.
            let mut ratio = [1.0f32; LANES];
            for j in 0..LANES {
                let (a, _, c) = three[j];
                ratio[j] = if gaussian[j] { a / c } else { 1.0 };
            }
            let ln_ratio = ln_lanes(&ratio);
            for j in 0..LANES {
                let vertex = f32::from(top[j]) + 0.5 * ln_ratio[j] / d2[j];
                centre[j] = if gaussian[j] { vertex } else { cog[j] };
            }
        }
        Estimator::Parabola => {
            for j in 0..LANES {
                let (a, b, c) = three[j];
                let d2 = a - 2.0 * b + c;
                let vertex = f32::from(top[j]) + 0.5 * (a - c) / d2;
                centre[j] = if has_three[j] & (d2 < 0.0) {
                    vertex
                } else {
                    cog[j]
                };
            }
        }
    }
    for j in 0..LANES {
        if kept[j] {
            peaks.push(Peak {
                scan: (first + j) as u32,
                // A flat top keeps the centre of gravity, whatever the
                // estimator.
                centre_px: if saturated[j] { cog[j] } else { centre[j] },
                intensity_dn: f32::from(vmax[j]),
                width_px: width[j],
                saturated: saturated[j],
            });
        }
    }
}

/// The refined centres: each lane's centroid of its pixels less the
/// background over the window c ± half about its thresholded centre c,
/// half = 2.5σ in whole half pixels (at least 3, at most
/// `half_width_px`), into `centre` (left at c where the window reaches
/// past the search window or holds no signal).
///
/// Pixel k covers k − ½…k + ½ and weighs by its overlap with the window:
/// the pixels wholly inside, first..=last, weigh 1, the two reaching in
/// from either side `wl` and `wr`. A window spanning a whole number of
/// pixels keeps its ends' weights complementary, and the centroid
/// unbiased (a fractional span is biased by up to 0.01 px with the
/// phase); for a profile symmetric about its centre the window's centroid
/// is that centre whatever the sampling phase, which a support cut at the
/// threshold is not.
#[allow(clippy::inline_always)]
#[inline(always)]
fn refine_lanes(
    block: &Block<'_>,
    cog: &[f32; LANES],
    width: &[f32; LANES],
    background: &[f32; LANES],
    hw: u16,
    centre: &mut [f32; LANES],
) {
    let (r0, top_row) = (block.r0, block.r0 + block.rows.len() as u16 - 1);
    // (Rounded with `floor` and `ceil` rather than by integer conversion,
    // which the compiler keeps scalar.)
    let (mut from, mut to) = ([0.0f32; LANES], [0.0f32; LANES]);
    let (mut wl, mut wr, mut valid) = ([0.0f32; LANES], [0.0f32; LANES], [false; LANES]);
    for j in 0..LANES {
        let half = (5.0 * width[j] + 0.5).floor() / 2.0;
        let half = half.max(3.0).min(f32::from(hw));
        let (a, b) = (cog[j] - half, cog[j] + half);
        // The pixels wholly inside: ceil(a + ½)…floor(b − ½).
        let (f, l) = ((a + 0.5).ceil(), (b - 0.5).floor());
        let inside =
            (a >= f32::from(block.wlo.0[j]) + 0.5) & (b + 1.5 <= f32::from(block.whi.0[j]));
        valid[j] = inside & (l >= f);
        (from[j], to[j]) = (f, l);
        wl[j] = (f - 0.5) - a;
        wr[j] = b - (l + 0.5);
    }
    // Clamped into the block (the lanes not valid keep their centre).
    let (mut first, mut last) = ([0u16; LANES], [0u16; LANES]);
    for j in 0..LANES {
        let f = (from[j] as i32).clamp(i32::from(r0) + 1, i32::from(top_row) - 1);
        first[j] = f as u16;
        last[j] = (to[j] as i32).clamp(f - 1, i32::from(top_row) - 1) as u16;
    }
    let (mut sv, mut svj) = ([0u32; LANES], [0u32; LANES]);
    let (mut left, mut right) = ([0.0f32; LANES], [0.0f32; LANES]);
    for j in 0..LANES {
        (sv[j], svj[j]) = block.sums(j, first[j], last[j]);
        left[j] = f32::from(block.at(first[j] - 1, j));
        right[j] = f32::from(block.at(last[j] + 1, j));
    }
    for j in 0..LANES {
        let bg = background[j];
        let n = f32::from(last[j].wrapping_add(1).wrapping_sub(first[j]));
        let el = wl[j] * (left[j] - bg);
        let er = wr[j] * (right[j] - bg);
        let sw = sv[j] as f32 - bg * n + el + er;
        // Moments about `first`: the left end pixel is at −1, the right at n.
        let swj = svj[j] as f32 - bg * n * (n - 1.0) / 2.0 - el + er * n;
        let refined = f32::from(first[j]) + swj / sw;
        centre[j] = if valid[j] & (sw > 0.0) {
            refined
        } else {
            cog[j]
        };
    }
}

/// The natural logarithm of each lane's positive, normal `x`, to about
/// 1e-7 (its exponent and a series in s = (m − 1)/(m + 1) for the mantissa
/// m in [√½, √2)); arithmetic only, so that the lanes vectorise where a
/// library call per lane would not.
#[allow(clippy::inline_always)]
#[inline(always)]
fn ln_lanes(x: &[f32; LANES]) -> [f32; LANES] {
    let mut out = [0.0f32; LANES];
    for j in 0..LANES {
        let bits = x[j].to_bits();
        let mantissa = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
        let big = mantissa > std::f32::consts::SQRT_2;
        let m = if big { mantissa * 0.5 } else { mantissa };
        let e = ((bits >> 23) & 0xff) as i32 - 127 + i32::from(big);
        let s = (m - 1.0) / (m + 1.0);
        let s2 = s * s;
        let series = 1.0 + s2 * (1.0 / 3.0 + s2 * (1.0 / 5.0 + s2 * (1.0 / 7.0 + s2 / 9.0)));
        out[j] = e as f32 * std::f32::consts::LN_2 + 2.0 * s * series;
    }
    out
}

/// `threshold_dn` (> 0, checked by the config) for integer pixels:
/// `v > dn` exactly when `v > above`, since v > t ⇔ v > ⌊t⌋ for an integer.
#[derive(Debug, Clone, Copy)]
struct Threshold {
    dn: f32,
    above: u16,
}

impl Threshold {
    fn new(dn: f64) -> Self {
        Self {
            dn: dn as f32,
            above: dn.floor().clamp(0.0, f64::from(u16::MAX)) as u16,
        }
    }
}

/// A straight fit `centre = a + b · scan` of a sheet's peaks, trimmed once
/// of peaks more than 2 px off; `None` with fewer than 4 peaks.
fn trimmed_fit(peaks: &[Peak]) -> Option<(f64, f64)> {
    let (a, b) = fit_line(peaks, |_| true)?;
    fit_line(peaks, |p| {
        (f64::from(p.centre_px) - (a + b * f64::from(p.scan))).abs() < 2.0
    })
    .or(Some((a, b)))
}

/// The least-squares line `centre = a + b · scan` through the peaks `keep`
/// accepts (each weighed 1 or 0: one pass without a branch per peak);
/// `None` with fewer than 4.
fn fit_line(peaks: &[Peak], keep: impl Fn(&Peak) -> bool) -> Option<(f64, f64)> {
    let (mut n, mut sx, mut sy, mut sxx, mut sxy) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for p in peaks {
        let w = f64::from(u8::from(keep(p)));
        let (x, y) = (f64::from(p.scan), f64::from(p.centre_px));
        n += w;
        sx += w * x;
        sy += w * y;
        sxx += w * x * x;
        sxy += w * x * y;
    }
    let det = n * sxx - sx * sx;
    (n >= 4.0 && det.abs() > 1e-9).then(|| {
        let b = (n * sxy - sx * sy) / det;
        ((sy - b * sx) / n, b)
    })
}

/// Drops the peaks of each (columns, rows) pair of sheets near where their
/// lines cross.
fn mask_crossings(sheets: &mut [SheetState], mask_px: f64, counts: &mut PeakCounts) {
    for a in 0..sheets.len() {
        for b in 0..sheets.len() {
            if sheets[a].scan != Scan::Columns || sheets[b].scan != Scan::Rows {
                continue;
            }
            // Sheet a: v = a0 + a1 u; sheet b: u = b0 + b1 v.
            let (Some((a0, a1)), Some((b0, b1))) =
                (trimmed_fit(&sheets[a].peaks), trimmed_fit(&sheets[b].peaks))
            else {
                continue;
            };
            let det = 1.0 - a1 * b1;
            if det.abs() < 1e-6 {
                continue;
            }
            let u = (b0 + b1 * a0) / det;
            let v = a0 + a1 * u;
            for (s, at) in [(a, u), (b, v)] {
                let before = sheets[s].peaks.len();
                sheets[s]
                    .peaks
                    .retain(|p| (f64::from(p.scan) - at).abs() >= mask_px);
                counts.masked += (before - sheets[s].peaks.len()) as u32;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Why one scan line has no peak.
    #[derive(Debug)]
    enum Drop {
        TooWide,
        Ambiguous,
    }

    /// A sampled Gaussian of peak `amp` at `c`, σ, over `bg`, rounded to
    /// counts.
    fn profile(len: usize, c: f32, sigma: f32, amp: f32, bg: f32) -> Vec<u16> {
        (0..len)
            .map(|j| {
                let x = j as f32 - c;
                (bg + amp * (-x * x / (2.0 * sigma * sigma)).exp()).round() as u16
            })
            .collect()
    }

    /// erf, to 1.5e-7 (Abramowitz & Stegun 7.1.26).
    fn erf(x: f64) -> f64 {
        let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
        let y = 1.0
            - t * (0.254_829_592
                + t * (-0.284_496_736
                    + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))))
                * (-x * x).exp();
        y.copysign(x)
    }

    /// A Gaussian line of peak `amp` at `c`, σ, over `bg`, as a sensor
    /// sees it: each pixel k the mean over k − ½…k + ½, rounded to counts.
    fn integrated(len: usize, c: f64, sigma: f64, amp: f64, bg: f64) -> Vec<u16> {
        let cdf = |x: f64| 0.5 * (1.0 + erf((x - c) / (sigma * std::f64::consts::SQRT_2)));
        let area = sigma * (2.0 * std::f64::consts::PI).sqrt();
        (0..len)
            .map(|k| {
                let k = k as f64;
                (bg + amp * area * (cdf(k + 0.5) - cdf(k - 0.5))).round() as u16
            })
            .collect()
    }

    /// The peak of the scan line `p` searched whole, as the extractor
    /// finds it: `p` as a one-pixel-wide column (16-bit pixels when `full`
    /// is above 255), and as a one-pixel-high row, on the vector code and
    /// on the baseline code; all four agree bit for bit.
    fn peak_of(p: &[u16], s: &ExtractSettings, full: f32) -> Result<Option<Peak>, Drop> {
        let wide = full > 255.0;
        let data: Vec<u8> = if wide {
            p.iter().flat_map(|v| v.to_le_bytes()).collect()
        } else {
            p.iter().map(|&v| u8::try_from(v).unwrap()).collect()
        };
        let bytes = if wide { 2 } else { 1 };
        let column = Image::new(&data, 1, p.len(), bytes, wide).unwrap();
        let row = Image::new(&data, p.len(), 1, bytes * p.len(), wide).unwrap();
        let mut results = vec![];
        for (image, scan, region) in [
            (
                column,
                Scan::Columns,
                Region {
                    x0: 0,
                    x1: 1,
                    y0: 0,
                    y1: p.len(),
                },
            ),
            (
                row,
                Scan::Rows,
                Region {
                    x0: 0,
                    x1: p.len(),
                    y0: 0,
                    y1: 1,
                },
            ),
        ] {
            for baseline in [false, true] {
                let mut extractor = Extractor::new(*s, &[scan], full);
                if baseline {
                    extractor = extractor.on_baseline_code();
                }
                let counts = extractor.extract(&image, region);
                let peak = extractor.peaks(0).first().map(|p| Peak { scan: 0, ..*p });
                results.push((counts, peak));
            }
        }
        assert!(results.iter().all(|r| *r == results[0]), "{results:?}");
        let (counts, peak) = results[0];
        if counts.ambiguous > 0 {
            Err(Drop::Ambiguous)
        } else if counts.too_wide > 0 {
            Err(Drop::TooWide)
        } else {
            Ok(peak)
        }
    }

    #[test]
    fn the_lanes_logarithm_is_within_2e_7_of_the_library_one() {
        // Over the arguments the curvature and the vertex take (a·c/b² and
        // a/c of a line's three pixels: about 1e-4…1e4) and beyond.
        let mut worst = 0.0f64;
        let mut x = 1e-6f32;
        while x < 1e6 {
            let mut lanes = [0.0f32; LANES];
            for (j, l) in lanes.iter_mut().enumerate() {
                *l = x * (1.0 + j as f32 / 16.0);
            }
            let ln = ln_lanes(&lanes);
            for j in 0..LANES {
                let exact = f64::from(lanes[j]).ln();
                worst = worst.max((f64::from(ln[j]) - exact).abs() / exact.abs().max(1.0));
            }
            x *= 1.37;
        }
        assert!(worst < 2e-7, "{worst}");
    }

    #[test]
    fn the_gaussian_fit_finds_a_sampled_gaussian_exactly() {
        let s = ExtractSettings {
            estimator: Estimator::Gaussian,
            ..ExtractSettings::default()
        };
        // 16-bit counts: rounding to whole counts moves the centre by
        // less than 1e-4 px at this peak.
        for c in [10.0, 10.25, 10.5, 11.9] {
            let p = profile(25, c, 1.5, 60_000.0, 0.0);
            let peak = peak_of(&p, &s, 65_535.0).ok().flatten().unwrap();
            assert!((peak.centre_px - c).abs() < 1e-3, "{c}: {}", peak.centre_px);
            assert!((peak.width_px - 1.5).abs() < 1e-2, "{}", peak.width_px);
        }
    }

    #[test]
    fn the_centre_of_gravity_weighs_each_pixel_by_its_excess_over_the_threshold() {
        // Weights 35 − 30, 100 − 30, 60 − 30 at 1, 2, 3: (5 + 140 + 90) / 105.
        let s = ExtractSettings {
            estimator: Estimator::Cog,
            ..ExtractSettings::default()
        };
        let p = [0, 35, 100, 60, 0, 0, 0, 0];
        let peak = peak_of(&p, &s, 255.0).ok().flatten().unwrap();
        assert!(
            (peak.centre_px - 235.0 / 105.0).abs() < 1e-5,
            "{}",
            peak.centre_px
        );
        assert_eq!(peak.intensity_dn, 100.0);
        // A pixel at the threshold is not above it; one count more is.
        let at = [0, 30, 100, 30, 0];
        let peak = peak_of(&at, &s, 255.0).ok().flatten().unwrap();
        assert!((peak.centre_px - 2.0).abs() < 1e-6);
        let half = ExtractSettings {
            threshold_dn: 30.5,
            ..s
        };
        let p = [0, 31, 100, 0, 0];
        let peak = peak_of(&p, &half, 255.0).ok().flatten().unwrap();
        let expected = (0.5 + 2.0 * 69.5) / 70.0;
        assert!(
            (peak.centre_px - expected).abs() < 1e-5,
            "{}",
            peak.centre_px
        );
    }

    #[test]
    fn the_refined_centre_does_not_lock_to_pixels_as_the_thresholded_one_does() {
        // A line of σ 1.5 px integrated over each pixel, peak 2000 over
        // 100 (16-bit counts: rounding is negligible), the threshold at
        // 15 % of the peak, as the shipped settings are at 8 bits; its
        // centre swept over a pixel.
        let refined = ExtractSettings {
            threshold_dn: 400.0,
            ..ExtractSettings::default()
        };
        let cog = ExtractSettings {
            estimator: Estimator::Cog,
            ..refined
        };
        let (mut worst_refined, mut worst_cog) = (0.0f32, 0.0f32);
        for k in 0..20u8 {
            let c = 12.0 + f64::from(k) / 20.0;
            let p = integrated(25, c, 1.5, 2000.0, 100.0);
            let c = c as f32;
            let at = |s: &ExtractSettings| peak_of(&p, s, 65_535.0).ok().flatten().unwrap();
            worst_refined = worst_refined.max((at(&refined).centre_px - c).abs());
            worst_cog = worst_cog.max((at(&cog).centre_px - c).abs());
        }
        assert!(
            worst_refined < 0.003 && worst_refined < worst_cog / 3.0,
            "refined: {worst_refined}, thresholded: {worst_cog}"
        );
        assert!(worst_cog > 0.005, "thresholded: {worst_cog}");
    }

    #[test]
    fn two_lines_in_one_window_are_ambiguous_and_a_wide_one_too_wide() {
        let s = ExtractSettings::default();
        let mut p = profile(40, 10.0, 1.5, 200.0, 10.0);
        for (x, y) in p.iter_mut().zip(profile(40, 28.0, 1.5, 150.0, 0.0)) {
            *x += y;
        }
        assert!(matches!(peak_of(&p, &s, 255.0), Err(Drop::Ambiguous)));
        let wide = profile(60, 30.0, 8.0, 200.0, 10.0);
        assert!(matches!(peak_of(&wide, &s, 255.0), Err(Drop::TooWide)));
        let dark = profile(40, 10.0, 1.5, 15.0, 10.0);
        assert!(matches!(peak_of(&dark, &s, 255.0), Ok(None)));
    }
}
