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

    /// Appends the pixels `lo..hi` of column `x` (`Scan::Columns`) or of
    /// row `x` (`Scan::Rows`) to `out`, as integers: a row is one
    /// contiguous slice (widened in one vectorised pass), a column a
    /// strided walk with the index stepped rather than recomputed.
    #[inline]
    fn window_into(&self, scan: Scan, line: usize, lo: usize, hi: usize, out: &mut Vec<u16>) {
        match (scan, self.wide) {
            (Scan::Rows, false) => {
                let row = &self.data[line * self.stride..][lo..hi];
                out.extend(row.iter().map(|&b| u16::from(b)));
            }
            (Scan::Rows, true) => {
                let row = &self.data[line * self.stride..][2 * lo..2 * hi];
                out.extend(
                    row.chunks_exact(2)
                        .map(|b| u16::from_le_bytes([b[0], b[1]])),
                );
            }
            (Scan::Columns, false) => {
                // A strided walk: no index multiplied (and overflow-checked)
                // per pixel.
                let column = &self.data[lo * self.stride + line..];
                out.extend(
                    column
                        .iter()
                        .step_by(self.stride)
                        .take(hi - lo)
                        .map(|&b| u16::from(b)),
                );
            }
            (Scan::Columns, true) => {
                let column = &self.data[lo * self.stride + 2 * line..];
                out.extend(
                    column
                        .chunks(self.stride)
                        .take(hi - lo)
                        .map(|b| u16::from_le_bytes([b[0], b[1]])),
                );
            }
        }
    }

    /// The brightest pixel of each of the columns `first..first + out.len()`
    /// over the rows `rows`, into `out`: row by row, each row's stretch one
    /// contiguous slice.
    fn column_max(&self, first: usize, rows: (usize, usize), out: &mut [u16]) {
        out.fill(0);
        let n = out.len();
        for y in rows.0..rows.1 {
            let row = &self.data[y * self.stride..];
            if self.wide {
                for (m, b) in out
                    .iter_mut()
                    .zip(row[2 * first..2 * (first + n)].chunks_exact(2))
                {
                    *m = (*m).max(u16::from_le_bytes([b[0], b[1]]));
                }
            } else {
                for (m, &b) in out.iter_mut().zip(&row[first..first + n]) {
                    *m = (*m).max(u16::from(b));
                }
            }
        }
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

/// Why one scan line has no peak.
enum Drop {
    TooWide,
    Ambiguous,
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
    line: Vec<u16>,
    /// The brightest pixel of each column searched whole (`Scan::Columns`).
    column_max: Vec<u16>,
}

/// The extractor of a head's sheets.
#[derive(Debug, Clone)]
pub struct Extractor {
    settings: ExtractSettings,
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
                line: Vec::with_capacity(MAX_POINTS),
                column_max: vec![0; MAX_POINTS],
            })
            .collect();
        Self {
            settings,
            full_scale,
            sheets,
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
        // The frame is new to this core's caches: its windows' cache lines
        // are requested first, all at once, so that their misses overlap
        // instead of stalling the extraction one scan line at a time.
        let mut touched = 0u8;
        for sheet in &self.sheets {
            touched ^= touch_windows(sheet, image, region, &settings);
        }
        std::hint::black_box(touched);
        for sheet in &mut self.sheets {
            extract_sheet(sheet, image, region, &settings, full, &mut counts);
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

/// Reads one byte of each cache line the sheet's tracking windows cover
/// (of every 8th column for a sheet scanned by columns: a line holds 64),
/// and returns their XOR. The loads do not depend on each other.
fn touch_windows(
    sheet: &SheetState,
    image: &Image<'_>,
    region: Region,
    settings: &ExtractSettings,
) -> u8 {
    let (scans, along) = ranges(sheet.scan, region);
    let window = settings.window_px as usize;
    let bytes = if image.wide { 2 } else { 1 };
    let mut x = 0u8;
    for i in scans.0..scans.1.min(MAX_POINTS) {
        let previous = sheet.previous[i];
        if previous == NO_PEAK {
            continue;
        }
        let (lo, hi) = search_range(previous, window, along);
        if hi <= lo {
            continue;
        }
        match sheet.scan {
            Scan::Rows => {
                let row = i * image.stride;
                let (first, last) = (row + bytes * lo, row + bytes * hi - 1);
                let mut at = first;
                while at < last {
                    x ^= image.data[at];
                    at += 64;
                }
                x ^= image.data[last];
            }
            Scan::Columns if i % 8 == 0 => {
                for r in lo..hi {
                    x ^= image.data[r * image.stride + bytes * i];
                }
            }
            Scan::Columns => {}
        }
    }
    x
}

fn extract_sheet(
    sheet: &mut SheetState,
    image: &Image<'_>,
    region: Region,
    settings: &ExtractSettings,
    full: f32,
    counts: &mut PeakCounts,
) {
    sheet.peaks.clear();
    let (scans, along) = ranges(sheet.scan, region);
    let window = settings.window_px as usize;
    let threshold = Threshold::new(settings.threshold_dn);
    let end = scans.1.min(MAX_POINTS);
    if sheet.scan == Scan::Columns {
        // Columns without last frame's peak are searched whole: their
        // brightest pixels first, row by row over each run of such columns
        // (contiguous, vectorised reads instead of a strided walk down each
        // column); a column with nothing above the threshold has no peak
        // and is not walked at all.
        let mut k = scans.0;
        while k < end {
            if sheet.previous[k] != NO_PEAK {
                k += 1;
                continue;
            }
            let start = k;
            while k < end && sheet.previous[k] == NO_PEAK {
                k += 1;
            }
            image.column_max(start, along, &mut sheet.column_max[start..k]);
        }
    }
    for i in scans.0..end {
        let previous = sheet.previous[i];
        let (lo, hi) = search_range(previous, window, along);
        sheet.previous[i] = NO_PEAK;
        if hi <= lo + 2 {
            continue;
        }
        if previous == NO_PEAK
            && sheet.scan == Scan::Columns
            && sheet.column_max[i] <= threshold.above
        {
            continue;
        }
        sheet.line.clear();
        image.window_into(sheet.scan, i, lo, hi, &mut sheet.line);
        match find_peak(&sheet.line, settings, threshold, full) {
            Ok(Some(mut peak)) => {
                peak.scan = i as u32;
                peak.centre_px += lo as f32;
                // Centres are non-negative: floor by truncation.
                sheet.previous[i] = peak.centre_px.max(0.0) as u32;
                sheet.peaks.push(peak);
            }
            Ok(None) => {}
            Err(Drop::TooWide) => counts.too_wide += 1,
            Err(Drop::Ambiguous) => counts.ambiguous += 1,
        }
    }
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

/// The peak of one scan line's window `p` (centre relative to `p[0]`).
///
/// On integer pixels: the search, the run, the outside pass and the sums
/// of the centre of gravity are integer arithmetic (short dependency
/// chains, vectorised reductions); only the centre, the background and
/// the width are floating point.
fn find_peak(
    p: &[u16],
    s: &ExtractSettings,
    threshold: Threshold,
    full: f32,
) -> Result<Option<Peak>, Drop> {
    // The brightest pixel (the first of equals): the maximum in one
    // vectorised pass, then where it first is.
    let vmax = p.iter().fold(0u16, |m, &v| m.max(v));
    let above = |v: u16| v > threshold.above;
    if !above(vmax) {
        return Ok(None);
    }
    let imax = p.iter().position(|&v| v == vmax).unwrap_or(0);
    // The whole run above the threshold, and the support inside it.
    let (mut rl, mut rh) = (imax, imax);
    while rl > 0 && above(p[rl - 1]) {
        rl -= 1;
    }
    while rh + 1 < p.len() && above(p[rh + 1]) {
        rh += 1;
    }
    let hw = s.half_width_px as usize;
    let (lo, hi) = (rl.max(imax.saturating_sub(hw)), rh.min(imax + hw));
    let vmax_dn = f32::from(vmax);
    let second = (s.ambiguity_ratio as f32 * vmax_dn).max(threshold.dn);
    // One pass over the window outside the run: a second candidate line
    // (ambiguous), and the background (the pixels more than 2 clear of the
    // run).
    let (left, right) = (&p[..rl], &p[rh + 1..]);
    // A window is at most a frame's width or height (≤ 1024, checked by
    // the config) of 16-bit values: the sums fit in u32 and cannot wrap
    // (wrapping adds keep the loops free of the release profile's
    // overflow branches).
    let side = |q: &[u16]| {
        q.iter().fold((0u16, 0u32), |(m, sum), &v| {
            (m.max(v), sum.wrapping_add(u32::from(v)))
        })
    };
    let ((bl, sl), (br, sr)) = (side(left), side(right));
    if f32::from(bl.max(br)) > second {
        return Err(Drop::Ambiguous);
    }
    let near_left = &left[left.len().saturating_sub(2)..];
    let near_right = &right[..right.len().min(2)];
    let near: u32 = near_left
        .iter()
        .chain(near_right)
        .map(|&v| u32::from(v))
        .sum();
    let n = left.len() + right.len() - near_left.len() - near_right.len();
    let background = if n > 0 {
        (sl + sr - near) as f32 / n as f32
    } else {
        0.0
    };
    let saturated = vmax_dn >= full;
    // Thresholded centre of gravity, lo + Σ(v − t)·k / Σ(v − t) over the
    // support's pixels k = 0…, from the exact integer sums Σv and Σv·k
    // (k ≤ 2·half_width_px ≤ 128: Σv·k < 2³² of 16-bit values).
    let (mut sv, mut svk) = (0u32, 0u32);
    for (k, &v) in p[lo..=hi].iter().enumerate() {
        sv = sv.wrapping_add(u32::from(v));
        svk = svk.wrapping_add(u32::from(v).wrapping_mul(k as u32));
    }
    let count = (hi + 1 - lo) as f64;
    let sk = (count - 1.0) * count / 2.0;
    let t = f64::from(threshold.dn);
    let cog = (lo as f64 + (f64::from(svk) - t * sk) / (f64::from(sv) - t * count)) as f32;
    let three = (imax > 0 && imax + 1 < p.len()).then(|| {
        (
            f32::from(p[imax - 1]) - background,
            vmax_dn - background,
            f32::from(p[imax + 1]) - background,
        )
    });
    // The log-parabola through the three: its curvature
    // d2 = ln a − 2 ln b + ln c = ln(a·c/b²) gives σ = √(−1/d2) (one
    // logarithm); its vertex, 0.5·ln(a/c)/d2, only the Gaussian estimator
    // needs.
    let curvature = three.and_then(|(a, b, c)| {
        (a > 0.0 && b > 0.0 && c > 0.0).then(|| {
            let d2 = (a * c / (b * b)).ln();
            (d2 < 0.0).then_some((d2, a, c))
        })?
    });
    let gaussian = curvature.map(|(d2, a, c)| ((a, c, d2), (-1.0 / d2).sqrt()));
    let width = gaussian.map_or_else(
        || {
            let (mut m2, mut wt) = (0.0f32, 0.0f32);
            for (j, &v) in p.iter().enumerate().take(hi + 1).skip(lo) {
                let weight = f32::from(v) - background;
                m2 += weight * (j as f32 - cog).powi(2);
                wt += weight;
            }
            (m2 / wt.max(f32::MIN_POSITIVE)).sqrt()
        },
        |(_, sigma)| sigma,
    );
    if !saturated && width > s.max_width_px as f32 {
        return Err(Drop::TooWide);
    }
    let centre = if saturated {
        cog
    } else {
        match s.estimator {
            Estimator::Refined => {
                // ±2.5σ in whole half pixels: a window spanning a whole
                // number of pixels keeps its ends' weights complementary,
                // and the centroid unbiased (a fractional span is biased by
                // up to 0.01 px with the phase). Rounded by truncation (the
                // width is non-negative).
                let half = ((5.0 * width + 0.5) as u32) as f32 / 2.0;
                refine(p, background, cog, half.max(3.0).min(hw as f32))
            }
            Estimator::Cog => cog,
            Estimator::Argmax => imax as f32,
            Estimator::Gaussian => {
                gaussian.map_or(cog, |((a, c, d2), _)| imax as f32 + 0.5 * (a / c).ln() / d2)
            }
            Estimator::Parabola => three
                .and_then(|(a, b, c)| {
                    let d2 = a - 2.0 * b + c;
                    (d2 < 0.0).then(|| imax as f32 + 0.5 * (a - c) / d2)
                })
                .unwrap_or(cog),
        }
    };
    Ok(Some(Peak {
        scan: 0,
        centre_px: centre,
        intensity_dn: vmax_dn,
        width_px: width,
        saturated,
    }))
}

/// The centroid of `p` less `background` over the window `c ± half`
/// (pixel k covers k − ½…k + ½ and weighs by its overlap with the window),
/// recentred on the result and taken again; `c` if a window holds no
/// signal. For a profile symmetric about its centre the window's centroid
/// is that centre whatever the sampling phase, which a support cut at the
/// threshold is not.
fn refine(p: &[u16], background: f32, c: f32, half: f32) -> f32 {
    let (a, b) = (c - half, c + half);
    // A window past the scan line's ends keeps the estimate it has.
    if a < 0.5 || b + 1.5 > p.len() as f32 {
        return c;
    }
    // The pixels wholly inside, first..=last, and the two reaching in from
    // either side by `wl` and `wr`: ceil(a + ½) and floor(b − ½), of
    // positive values, by truncation (in i32: cheap conversions both ways).
    let t = a + 0.5;
    let floor = t as i32;
    let first = floor + i32::from((floor as f32) < t);
    let last = (b - 0.5) as i32;
    if last < first {
        return c;
    }
    let wl = (first as f32 - 0.5) - a;
    let wr = b - (last as f32 + 0.5);
    let (first, last) = (first as usize, last as usize);
    let inside = &p[first - 1..=last + 1];
    // Σv and Σv·j over the inside, j = k − first: exact integers (at most
    // 2·half_width_px + 1 pixels of 16 bits).
    let (mut sv, mut svj) = (0u32, 0u32);
    let mut j = 0u32;
    for &v in &inside[1..inside.len() - 1] {
        sv = sv.wrapping_add(u32::from(v));
        svj = svj.wrapping_add(u32::from(v).wrapping_mul(j));
        j += 1;
    }
    let n = j as f32;
    let el = wl * (f32::from(inside[0]) - background);
    let er = wr * (f32::from(inside[inside.len() - 1]) - background);
    let sw = sv as f32 - background * n + el + er;
    // Moments about `first`: the left end pixel is at −1, the right at n.
    let swj = svj as f32 - background * n * (n - 1.0) / 2.0 - el + er * n;
    if sw > 0.0 { first as f32 + swj / sw } else { c }
}

/// A straight fit `centre = a + b · scan` of a sheet's peaks, trimmed once
/// of peaks more than 2 px off; `None` with fewer than 4 peaks.
fn trimmed_fit(peaks: &[Peak]) -> Option<(f64, f64)> {
    let fit = |keep: &dyn Fn(&Peak) -> bool| {
        let (mut n, mut sx, mut sy, mut sxx, mut sxy) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for p in peaks.iter().filter(|p| keep(p)) {
            let (x, y) = (f64::from(p.scan), f64::from(p.centre_px));
            n += 1.0;
            sx += x;
            sy += y;
            sxx += x * x;
            sxy += x * y;
        }
        let det = n * sxx - sx * sx;
        (n >= 4.0 && det.abs() > 1e-9).then(|| {
            let b = (n * sxy - sx * sy) / det;
            ((sy - b * sx) / n, b)
        })
    };
    let (a, b) = fit(&|_| true)?;
    fit(&|p| (f64::from(p.centre_px) - (a + b * f64::from(p.scan))).abs() < 2.0).or(Some((a, b)))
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

    fn peak_of(p: &[u16], s: &ExtractSettings, full: f32) -> Result<Option<Peak>, Drop> {
        find_peak(p, s, Threshold::new(s.threshold_dn), full)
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
