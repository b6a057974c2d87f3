//! From a laser profile to the grasping face's stripe line (method.md §2, "Profiles").
//!
//! One sheet crossing several faces of a polyhedron gives a polyline of peaks
//! ordered along the image rows. The pipeline, all on fixed-capacity buffers:
//!
//! 1. copy the valid peaks (intensity > 0) and refuse NaN/Inf outright;
//! 2. flag isolated outliers (specular spots) whose distance from the chords
//!    of their neighbours exceeds a threshold;
//! 3. split the ordered polyline recursively at the point farthest from the
//!    chord (split-and-merge), then merge neighbours that one line fits;
//! 4. fit each segment by total least squares (the principal axis of the 2×2
//!    scatter), refit on the inliers, and report (θ, ρ) with its covariance;
//! 5. track the grasping face's segment from sample to sample: the nearest
//!    segment in (θ, ρ) to the last one, inside a gate.
//!
//! Fitting is done in pixels, where the peak noise is isotropic; the servo
//! maps the line to normalised coordinates with the intrinsics in use.

use crate::geometry::{ImageLine, wrap_angle};
use core::f64::consts::{FRAC_PI_2, PI};
use ipc_types::{MAX_POINTS, StripePoint};
use nalgebra::{Matrix2, Vector2};
use reach_config::{ConfigError, count_in_range, in_range, in_range_open_low};

/// Most segments one profile may split into.
pub const MAX_SEGMENTS: usize = 16;
const MAX_RANGES: usize = 64;

/// Tuning of the profile processing; pixels and radians.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProfileConfig {
    /// A range splits where a point lies farther than this from its chord.
    pub split_threshold_px: f64,
    /// Points farther than this from the fitted line are not inliers.
    pub inlier_threshold_px: f64,
    /// An isolated peak farther than this from its neighbours' chords is an outlier.
    pub outlier_threshold_px: f64,
    /// Segments with fewer inliers are discarded.
    pub min_segment_points: usize,
    /// Tracking gate on θ between samples.
    pub gate_theta_rad: f64,
    /// Tracking gate on ρ between samples.
    pub gate_rho_px: f64,
    /// Assumed peak noise, a floor for the covariance.
    pub noise_floor_px: f64,
}

impl ProfileConfig {
    /// Checks every key under `key` (e.g. `servo.profileconfig`).
    pub fn validate(&self, key: &str) -> Result<(), ConfigError> {
        let p = self;
        in_range_open_low(
            &format!("{key}.split_threshold_px"),
            p.split_threshold_px,
            0.0,
            1e3,
        )?;
        in_range_open_low(
            &format!("{key}.inlier_threshold_px"),
            p.inlier_threshold_px,
            0.0,
            1e3,
        )?;
        in_range_open_low(
            &format!("{key}.outlier_threshold_px"),
            p.outlier_threshold_px,
            0.0,
            1e3,
        )?;
        count_in_range(
            &format!("{key}.min_segment_points"),
            p.min_segment_points,
            2,
            MAX_POINTS,
        )?;
        in_range_open_low(&format!("{key}.gate_theta_rad"), p.gate_theta_rad, 0.0, 4.0)?;
        in_range_open_low(&format!("{key}.gate_rho_px"), p.gate_rho_px, 0.0, 1e6)?;
        in_range(
            &format!("{key}.noise_floor_px"),
            p.noise_floor_px,
            0.0,
            100.0,
        )?;
        Ok(())
    }
}

impl Default for ProfileConfig {
    fn default() -> Self {
        Self {
            split_threshold_px: 2.0,
            inlier_threshold_px: 1.0,
            outlier_threshold_px: 3.0,
            min_segment_points: 5,
            gate_theta_rad: 0.2,
            gate_rho_px: 40.0,
            noise_floor_px: 0.05,
        }
    }
}

/// Why a profile gave no line. `Copy`: it reaches the hot path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ProfileError {
    /// A coordinate is NaN or infinite.
    #[error("a profile point is NaN or infinite")]
    NonFinite,
    /// More points than the capacity.
    #[error("the profile has more points than its capacity")]
    OverCapacity,
    /// Fewer valid points than a segment needs.
    #[error("too few valid points for a line")]
    TooFewPoints,
    /// The points do not spread along a line.
    #[error("the points do not form a line")]
    Degenerate,
    /// No segment fell inside the tracking gate.
    #[error("no segment inside the tracking gate")]
    TrackLost,
}

/// A total-least-squares line fit of one segment, in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineFit {
    /// The fitted line.
    pub line: ImageLine,
    /// Covariance of (θ, ρ).
    pub covariance: Matrix2<f64>,
    /// Inliers used.
    pub inliers: usize,
    /// RMS orthogonal residual of the inliers, pixels.
    pub rms_px: f64,
    /// First index (into the kept points) of the segment.
    pub first: usize,
    /// Last index, inclusive.
    pub last: usize,
}

/// Raw moments of a set of points about an origin: the count, the sums of
/// the coordinates and of their products, gathered in the same pass that
/// looks at the points for another reason.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Moments {
    n: f64,
    sx: f64,
    sy: f64,
    sxx: f64,
    sxy: f64,
    syy: f64,
}

impl Moments {
    /// Adds the point (dx, dy), relative to the origin.
    #[inline]
    fn push(&mut self, dx: f64, dy: f64) {
        self.n += 1.0;
        self.sx += dx;
        self.sy += dy;
        self.sxx += dx * dx;
        self.sxy += dx * dy;
        self.syy += dy * dy;
    }

    /// The moments of the points in `self` and not in `part` (a subset).
    #[inline]
    fn without(&self, part: &Self) -> Self {
        Self {
            n: self.n - part.n,
            sx: self.sx - part.sx,
            sy: self.sy - part.sy,
            sxx: self.sxx - part.sxx,
            sxy: self.sxy - part.sxy,
            syy: self.syy - part.syy,
        }
    }

    /// The moments about `origin` of `points` where `mask` is true.
    #[must_use]
    pub fn of(points: &[Vector2<f64>], mask: &[bool], origin: &Vector2<f64>) -> Self {
        let mut m = Self::default();
        for (p, _) in points.iter().zip(mask).filter(|(_, k)| **k) {
            m.push(p.x - origin.x, p.y - origin.y);
        }
        m
    }

    /// The total-least-squares line through the points (the principal axis
    /// of their 2×2 scatter), in the frame the moments were taken in shifted
    /// back by `origin`, with the covariance of (θ, ρ).
    pub fn fit(&self, origin: &Vector2<f64>, noise_floor_px: f64) -> Result<LineFit, ProfileError> {
        // The count is a sum of 0/1 weights: exact in f64.
        let n = self.n as usize;
        if n < 2 {
            return Err(ProfileError::TooFewPoints);
        }
        let nf = self.n;
        let (mx, my) = (self.sx / nf, self.sy / nf);
        let sxx = (self.sxx - nf * mx * mx).max(0.0);
        let syy = (self.syy - nf * my * my).max(0.0);
        let sxy = self.sxy - nf * mx * my;
        let half_trace = 0.5 * (sxx + syy);
        let root = (0.25 * (sxx - syy) * (sxx - syy) + sxy * sxy).sqrt();
        let lambda_max = half_trace + root;
        let lambda_min = (half_trace - root).max(0.0);
        if !(lambda_max.is_finite() && lambda_max > 1e-18) {
            return Err(ProfileError::Degenerate);
        }
        if lambda_min > 0.25 * lambda_max {
            return Err(ProfileError::Degenerate);
        }
        let phi = 0.5 * (2.0 * sxy).atan2(sxx - syy);
        let (sin_phi, cos_phi) = phi.sin_cos();
        let normal = Vector2::new(-sin_phi, cos_phi);
        let centroid = Vector2::new(origin.x + mx, origin.y + my);
        let mut rho = normal.dot(&centroid);
        // normal = (cos θ, sin θ) with θ = φ + π/2 ∈ [0, π] (φ ∈ [−π/2, π/2]).
        let mut theta = phi + FRAC_PI_2;
        let mut along_dir = Vector2::new(-normal.y, normal.x);
        if rho < 0.0 {
            // The opposite normal: θ ± π, kept in (−π, π].
            rho = -rho;
            theta = if theta > 0.0 { theta - PI } else { theta + PI };
            along_dir = -along_dir;
        }
        // Covariance of (θ, ρ): residual variance σ² over the spread along the
        // line for θ; σ²/N at the centroid for ρ, carried to the origin by the
        // centroid's along-line coordinate (direction (−sin θ, cos θ)).
        let dof = if n > 2 { nf - 2.0 } else { 1.0 };
        let sigma2 = (lambda_min / dof).max(noise_floor_px * noise_floor_px);
        let var_theta = sigma2 / lambda_max;
        let along = along_dir.dot(&centroid);
        let covariance = Matrix2::new(
            var_theta,
            along * var_theta,
            along * var_theta,
            sigma2 / nf + along * along * var_theta,
        );
        Ok(LineFit {
            line: ImageLine { theta, rho },
            covariance,
            inliers: n,
            rms_px: (lambda_min / nf).sqrt(),
            first: 0,
            last: 0,
        })
    }
}

/// Fits a line by total least squares to `points` where `mask` is true.
/// The scatter is accumulated about a provisional origin (the first point)
/// so large pixel coordinates do not cancel.
pub fn tls_fit(
    points: &[Vector2<f64>],
    mask: &[bool],
    noise_floor_px: f64,
) -> Result<LineFit, ProfileError> {
    let origin = match points.iter().zip(mask).find(|(_, m)| **m) {
        Some((p, _)) => *p,
        None => return Err(ProfileError::TooFewPoints),
    };
    Moments::of(points, mask, &origin).fit(&origin, noise_floor_px)
}

/// The chord from `a` to `b`, ready to measure many points against: the
/// length is taken once, not per point (the profile loops are the step's
/// hottest code).
#[derive(Clone, Copy)]
struct Chord {
    a: Vector2<f64>,
    d: Vector2<f64>,
    len: f64,
    inv_len: f64,
}

impl Chord {
    fn new(a: &Vector2<f64>, b: &Vector2<f64>) -> Self {
        let d = b - a;
        let len = d.norm();
        Self {
            a: *a,
            d,
            len,
            inv_len: if len < 1e-12 { 0.0 } else { 1.0 / len },
        }
    }

    /// |cross(d, p − a)|: the distance times the chord's length.
    fn scaled_distance(&self, p: &Vector2<f64>) -> f64 {
        (self.d.x * (p.y - self.a.y) - self.d.y * (p.x - self.a.x)).abs()
    }

    /// Distance of `p` from the chord's line (from `a` for a degenerate chord).
    fn distance(&self, p: &Vector2<f64>) -> f64 {
        if self.len < 1e-12 {
            (p - self.a).norm()
        } else {
            self.scaled_distance(p) * self.inv_len
        }
    }
}

/// Whether `p` lies farther than `threshold` from the chord `a`–`b` (from
/// `a` when the chord is degenerate), with neither a square root nor a
/// division: the outlier test runs on every point of every profile.
fn farther_than(a: &Vector2<f64>, b: &Vector2<f64>, p: &Vector2<f64>, threshold: f64) -> bool {
    let d = b - a;
    let len2 = d.norm_squared();
    let t2 = threshold * threshold;
    if len2 < 1e-24 {
        (p - a).norm_squared() > t2
    } else {
        let cross = d.x * (p.y - a.y) - d.y * (p.x - a.x);
        cross * cross > t2 * len2
    }
}

/// A line with its direction cosines taken once, to measure many points.
#[derive(Clone, Copy)]
struct LineEval {
    c: f64,
    s: f64,
    rho: f64,
}

impl LineEval {
    fn new(line: &ImageLine) -> Self {
        let (s, c) = line.theta.sin_cos();
        Self {
            c,
            s,
            rho: line.rho,
        }
    }

    fn distance(&self, p: &Vector2<f64>) -> f64 {
        (p.x * self.c + p.y * self.s - self.rho).abs()
    }
}

/// Segments a profile and tracks the grasping face's line. All buffers are
/// owned and sized at construction.
#[derive(Debug, Clone)]
pub struct ProfileProcessor {
    config: ProfileConfig,
    points: [Vector2<f64>; MAX_POINTS],
    kept: usize,
    mask: [bool; MAX_POINTS],
    /// The first kept point: the origin of the moments.
    origin: Vector2<f64>,
    segments: heapless::Vec<LineFit, MAX_SEGMENTS>,
    tracked: Option<ImageLine>,
    tracked_index: usize,
}

impl ProfileProcessor {
    /// A processor with the given tuning.
    #[must_use]
    pub fn new(config: ProfileConfig) -> Self {
        Self {
            config,
            points: [Vector2::zeros(); MAX_POINTS],
            kept: 0,
            mask: [false; MAX_POINTS],
            origin: Vector2::zeros(),
            segments: heapless::Vec::new(),
            tracked: None,
            tracked_index: 0,
        }
    }

    /// Forgets the tracked segment; the next profile picks the longest one.
    pub fn reset_tracking(&mut self) {
        self.tracked = None;
    }

    /// Seeds the tracker with the line to look for first (for example the
    /// previous run's, or the goal's).
    pub fn seed_tracking(&mut self, line: ImageLine) {
        self.tracked = Some(line);
    }

    /// Segments found in the last profile.
    #[must_use]
    pub fn segments(&self) -> &[LineFit] {
        &self.segments
    }

    /// Inlier pixels of the tracked segment of the last profile.
    pub fn tracked_points(&self) -> impl Iterator<Item = Vector2<f64>> + '_ {
        let seg = self.segments.get(self.tracked_index).copied();
        // No segment: an empty range (the line is then never evaluated).
        let (range, line) = seg.map_or(
            (
                0..0,
                LineEval::new(&ImageLine {
                    theta: 0.0,
                    rho: 0.0,
                }),
            ),
            |s| (s.first..s.last + 1, LineEval::new(&s.line)),
        );
        let threshold = self.config.inlier_threshold_px;
        self.points[range.clone()]
            .iter()
            .zip(&self.mask[range])
            .filter_map(move |(p, m)| (*m && line.distance(p) <= threshold).then_some(*p))
    }

    /// Processes one profile; returns the tracked face's fit.
    pub fn process(&mut self, profile: &[StripePoint]) -> Result<LineFit, ProfileError> {
        self.load(profile)?;
        self.process_loaded()
    }

    /// The first stage alone: copies the valid peaks (intensity > 0) into
    /// the processor's buffer and refuses a profile over capacity or with a
    /// NaN or infinite coordinate anywhere. The check and the copy are one
    /// pass over the sample (the only pass that reads shared memory). The
    /// tracking is untouched: a profile loaded and never processed (another
    /// sheet's was refused) changes nothing.
    pub fn load(&mut self, profile: &[StripePoint]) -> Result<(), ProfileError> {
        const EXP: u32 = 0x7f80_0000;
        self.segments.clear();
        self.kept = 0;
        if profile.len() > MAX_POINTS {
            return Err(ProfileError::OverCapacity);
        }
        let nonfinite = |x: f32| u32::from(x.to_bits() & EXP == EXP);
        let mut bad = 0u32;
        let mut kept = 0;
        for p in profile {
            bad |= nonfinite(p.u) | nonfinite(p.v) | nonfinite(p.intensity);
            // Invalid peaks are rare: a predicted branch beats a branch-free copy.
            if p.intensity > 0.0 {
                self.points[kept] = Vector2::new(f64::from(p.u), f64::from(p.v));
                kept += 1;
            }
        }
        if bad != 0 {
            return Err(ProfileError::NonFinite);
        }
        self.kept = kept;
        Ok(())
    }

    /// Processes the profile [`Self::load`] took.
    pub fn process_loaded(&mut self) -> Result<LineFit, ProfileError> {
        self.segments.clear();
        if self.kept < self.config.min_segment_points.max(2) {
            return Err(ProfileError::TooFewPoints);
        }
        self.origin = self.points[0];
        self.flag_outliers();
        self.split_and_fit();
        if self.segments.is_empty() {
            return Err(ProfileError::Degenerate);
        }
        self.merge_neighbours();
        self.track()
    }

    fn flag_outliers(&mut self) {
        let n = self.kept;
        let thr = self.config.outlier_threshold_px;
        let pts = &self.points;
        let beyond = |i: usize, a: usize, b: usize| farther_than(&pts[a], &pts[b], &pts[i], thr);
        // Inside, an outlier is off both its near and its wide chord; the
        // wide chord is looked at only for a point off the near one.
        let inside = &mut self.mask[2..n.saturating_sub(2).max(2)];
        for (w, m) in pts[..n].windows(5).zip(inside) {
            *m =
                !(farther_than(&w[1], &w[3], &w[2], thr) && farther_than(&w[0], &w[4], &w[2], thr));
        }
        for i in (0..n.min(2)).chain(n.saturating_sub(2).max(2)..n) {
            let near = (i >= 1 && i + 1 < n).then(|| beyond(i, i - 1, i + 1));
            let wide = (i >= 2 && i + 2 < n).then(|| beyond(i, i - 2, i + 2));
            // At the ends, compare with the line through the next two inward points.
            let end = if i < 2 && i + 2 < n {
                Some(beyond(i, i + 1, i + 2))
            } else if i + 2 >= n && i >= 2 {
                Some(beyond(i, i - 1, i - 2))
            } else {
                None
            };
            let outlier = match (near, wide) {
                (Some(a), Some(b)) => a && b,
                (Some(a), None) => a && end.is_none_or(|e| e),
                (None, _) => end.is_some_and(|e| e),
            };
            self.mask[i] = !outlier;
        }
    }

    /// The moments of the unmasked points of [a, b], and whether one lies
    /// farther than the split threshold from the chord a–b: one pass gives a
    /// leaf its coarse fit. Only a range that splits looks for its farthest
    /// point ([`Self::farthest`]), so the pass carries no running maximum.
    fn scan(&self, a: usize, b: usize) -> (Moments, bool) {
        let chord = Chord::new(&self.points[a], &self.points[b]);
        let o = self.origin;
        let mut moments = Moments::default();
        // |cross| is the distance times the chord's constant length.
        let limit = self.config.split_threshold_px * chord.len;
        let mut beyond = false;
        let span = self.points[a..=b].iter().zip(&self.mask[a..=b]);
        for (p, _) in span.filter(|(_, m)| **m) {
            moments.push(p.x - o.x, p.y - o.y);
            beyond |= chord.scaled_distance(p) > limit;
        }
        if chord.len < 1e-12 {
            // A degenerate chord: distances from its end instead.
            beyond = self.farthest(a, b).0 > self.config.split_threshold_px;
        }
        (moments, beyond)
    }

    /// The unmasked point of (a, b) farthest from the chord a–b, with its
    /// distance in pixels (from `a` when the chord is degenerate).
    fn farthest(&self, a: usize, b: usize) -> (f64, usize) {
        let chord = Chord::new(&self.points[a], &self.points[b]);
        let mut worst = (0.0, a);
        for i in a + 1..b {
            if self.mask[i] {
                let d = chord.distance(&self.points[i]);
                if d > worst.0 {
                    worst = (d, i);
                }
            }
        }
        worst
    }

    fn split_and_fit(&mut self) {
        let n = self.kept;
        let mut stack = [(0usize, 0usize); MAX_RANGES];
        let mut depth = 0;
        // Skip leading and trailing outliers for the first chord.
        let Some(first) = (0..n).find(|&i| self.mask[i]) else {
            return;
        };
        let Some(last) = (0..n).rev().find(|&i| self.mask[i]) else {
            return;
        };
        stack[0] = (first, last);
        depth += 1;
        // Leaves come out left to right: push the right half first.
        while depth > 0 {
            depth -= 1;
            let (a, b) = stack[depth];
            let (coarse, beyond) = self.scan(a, b);
            if beyond && depth + 2 <= MAX_RANGES {
                let k = self.farthest(a, b).1;
                stack[depth] = (k, b);
                stack[depth + 1] = (a, k);
                depth += 2;
            } else if let Ok(fit) = self.fit_range(a, b, &coarse)
                && self.segments.push(fit).is_err()
            {
                return;
            }
        }
    }

    /// TLS on the masked points of [a, b] (their moments `coarse`), then
    /// once more on its inliers (one pass: each point is tested against the
    /// coarse line and accumulated in the same step).
    fn fit_range(
        &self,
        a: usize,
        b: usize,
        coarse_moments: &Moments,
    ) -> Result<LineFit, ProfileError> {
        let floor = self.config.noise_floor_px;
        let o = self.origin;
        let coarse = coarse_moments.fit(&o, floor)?;
        let line = LineEval::new(&coarse.line);
        let threshold = self.config.inlier_threshold_px;
        // The inliers are the coarse set less the few points off its line.
        let mut off = Moments::default();
        for (p, _) in self.points[a..=b]
            .iter()
            .zip(&self.mask[a..=b])
            .filter(|(_, m)| **m)
        {
            if line.distance(p) > threshold {
                off.push(p.x - o.x, p.y - o.y);
            }
        }
        let inliers = coarse_moments.without(&off);
        if (inliers.n as usize) < self.config.min_segment_points {
            return Err(ProfileError::TooFewPoints);
        }
        let mut fit = inliers.fit(&o, floor)?;
        fit.first = a;
        fit.last = b;
        Ok(fit)
    }

    fn merge_neighbours(&mut self) {
        let mut i = 0;
        while i + 1 < self.segments.len() {
            let (left, right) = (self.segments[i], self.segments[i + 1]);
            let similar = wrap_angle(left.line.theta - right.line.theta).abs()
                < 0.5 * self.config.gate_theta_rad;
            let merged = similar
                .then(|| {
                    let (a, b) = (left.first, right.last);
                    let coarse = Moments::of(&self.points[a..=b], &self.mask[a..=b], &self.origin);
                    self.fit_range(a, b, &coarse)
                })
                .and_then(Result::ok);
            match merged {
                Some(m)
                    if m.rms_px <= 0.5 * self.config.inlier_threshold_px
                        && m.inliers + 2 >= left.inliers + right.inliers =>
                {
                    self.segments[i] = m;
                    self.segments.remove(i + 1);
                }
                _ => i += 1,
            }
        }
    }

    fn track(&mut self) -> Result<LineFit, ProfileError> {
        let cfg = self.config;
        let chosen = match self.tracked {
            None => self
                .segments
                .iter()
                .enumerate()
                .max_by_key(|(_, s)| s.inliers)
                .map(|(i, _)| i),
            Some(last) => {
                let mut best: Option<(f64, usize)> = None;
                for (i, s) in self.segments.iter().enumerate() {
                    let dt = wrap_angle(s.line.theta - last.theta) / cfg.gate_theta_rad;
                    let dr = (s.line.rho - last.rho) / cfg.gate_rho_px;
                    let d = dt * dt + dr * dr;
                    if d <= 1.0 && best.is_none_or(|(bd, _)| d < bd) {
                        best = Some((d, i));
                    }
                }
                best.map(|(_, i)| i)
            }
        };
        let Some(index) = chosen else {
            return Err(ProfileError::TrackLost);
        };
        self.tracked_index = index;
        let fit = self.segments[index];
        self.tracked = Some(fit.line);
        Ok(fit)
    }
}

#[cfg(test)]
mod tests;
