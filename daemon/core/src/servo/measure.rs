//! The measuring stages (method.md §2–3): the checked sample (counts,
//! finiteness, time order, a usable robot pose), each sheet's fitted
//! grasping-face stripe line, and the features under the intrinsics in use:
//! pixel features, normalised lines, 3D stripe directions and the mean
//! stripe point per sheet; and the face distance along a normal.

use super::Rejection;
use crate::camera::Intrinsics;
use crate::control::LineFeatures;
use crate::geometry::{ImageLine, quaternion_from_wxyz};
use crate::intrinsics::model::Pose;
use crate::profile::{LineFit, ProfileConfig, ProfileError, ProfileProcessor};
use crate::sheet::LightSheet;
use ipc_types::{MAX_SHEETS, RobotState, StripeSample};
use nalgebra::{Matrix2, UnitQuaternion, Vector2, Vector3};

/// Stage 1: a sample the servo can use, with its robot state.
#[derive(Debug, Clone, Copy)]
pub(super) struct Checked<'a> {
    pub robot: &'a RobotState,
    /// R_WC.
    pub orientation: UnitQuaternion<f64>,
    /// Sim time, ns and s.
    pub time_ns: u64,
    pub time_s: f64,
    /// Since the last sample used, seconds (0 for the first).
    pub dt_s: f64,
}

impl Checked<'_> {
    /// The camera pose T_WC.
    pub fn pose(&self) -> Pose {
        Pose {
            orientation: self.orientation,
            centre: Vector3::from(self.robot.camera_in_world.position_m),
        }
    }
}

/// Stage 2: each sheet's fitted line (the first `sheet_count` are `Some`).
#[derive(Debug, Clone, Copy)]
pub(super) struct Lines {
    pub fits: [Option<LineFit>; MAX_SHEETS],
}

impl Lines {
    /// Each sheet's (θ, ρ) covariance (identity where none).
    pub fn covariances(&self) -> [Matrix2<f64>; MAX_SHEETS] {
        core::array::from_fn(|s| self.fits[s].map_or_else(Matrix2::identity, |f| f.covariance))
    }

    /// Each sheet's inlier count.
    pub fn inliers(&self) -> [Option<usize>; MAX_SHEETS] {
        core::array::from_fn(|s| self.fits[s].map(|f| f.inliers))
    }
}

/// Stage 4, the features: what one sample shows under the intrinsics in
/// use, per sheet (first `sheet_count` entries valid).
#[derive(Debug, Clone, Copy)]
pub(super) struct Measurement {
    /// Pixel (θ, ρ) per sheet.
    pub features: LineFeatures,
    /// The lines in normalised coordinates, under the intrinsics in use.
    pub lines_n: [ImageLine; MAX_SHEETS],
    /// Unit 3D stripe directions (camera frame).
    pub directions: [Vector3<f64>; MAX_SHEETS],
    /// Mean reverse-projected stripe point; NaN when no pixel reverse-projects.
    pub mean_points: [Vector3<f64>; MAX_SHEETS],
    /// The face segment's two end points, reverse-projected (camera frame),
    /// and their pixels: where the stripe leaves the face, or the image
    /// (docs/moving.md, sliding). NaN when no pixel reverse-projects.
    pub ends: [[Vector3<f64>; 2]; MAX_SHEETS],
    pub ends_px: [[Vector2<f64>; 2]; MAX_SHEETS],
}

impl Measurement {
    /// Whether sheet `s` has a reverse-projected mean point.
    pub fn has_point(&self, s: usize) -> bool {
        self.mean_points[s].iter().all(|c| c.is_finite())
    }
}

/// The head and the per-sheet profile processors.
#[derive(Debug, Clone)]
pub(super) struct Measurer {
    pub sheets: [LightSheet; MAX_SHEETS],
    pub sheet_count: usize,
    max_range_m: f64,
    processors: [ProfileProcessor; MAX_SHEETS],
    /// Sim time of the last sample used, ns.
    last_time_ns: Option<u64>,
}

impl Measurer {
    pub fn new(
        sheets: [LightSheet; MAX_SHEETS],
        sheet_count: usize,
        max_range_m: f64,
        profile: ProfileConfig,
    ) -> Self {
        Self {
            sheets,
            sheet_count,
            max_range_m,
            processors: core::array::from_fn(|_| ProfileProcessor::new(profile)),
            last_time_ns: None,
        }
    }

    /// Stripe points farther than this are ignored, metres.
    pub const fn max_range_m(&self) -> f64 {
        self.max_range_m
    }

    /// The head's sheets in use.
    pub fn head(&self) -> &[LightSheet] {
        &self.sheets[..self.sheet_count]
    }

    /// Checks what the transport cannot: counts, finiteness, time order and
    /// a usable robot pose. Each sheet's profile is checked as it is copied
    /// into its processor (one pass over the shared sample), ready for
    /// [`Self::fit_lines`].
    pub fn check<'a>(
        &mut self,
        sample: &'a StripeSample,
        robot: &'a RobotState,
    ) -> Result<Checked<'a>, Rejection> {
        if sample.sheet_count as usize != self.sheet_count {
            return Err(Rejection::SheetCount);
        }
        for (profile, processor) in sample.sheets[..self.sheet_count]
            .iter()
            .zip(&mut self.processors)
        {
            let points = profile.points().ok_or(Rejection::Capacity)?;
            processor.load(points).map_err(|e| match e {
                ProfileError::NonFinite => Rejection::NonFinite,
                _ => Rejection::Capacity,
            })?;
        }
        if self
            .last_time_ns
            .is_some_and(|t| sample.header.sim_time_ns < t)
        {
            return Err(Rejection::Backwards);
        }
        let pose = &robot.camera_in_world;
        let t = &robot.twist_in_camera;
        let finite = pose
            .position_m
            .iter()
            .chain(&t.linear_m_s)
            .chain(&t.angular_rad_s)
            .all(|c| c.is_finite());
        let orientation = match quaternion_from_wxyz(&pose.orientation_wxyz) {
            Some(q) if finite => q,
            _ => return Err(Rejection::RobotState),
        };
        let time_ns = sample.header.sim_time_ns;
        Ok(Checked {
            robot,
            orientation,
            time_ns,
            time_s: time_ns as f64 * 1e-9,
            dt_s: self
                .last_time_ns
                .map_or(0.0, |p| time_ns.saturating_sub(p) as f64 * 1e-9),
        })
    }

    /// Marks the checked sample as used (its time is the new floor).
    pub const fn accept(&mut self, checked: &Checked<'_>) {
        self.last_time_ns = Some(checked.time_ns);
    }

    /// The grasping face's pixel line per sheet. A lost track is forgotten
    /// so the next valid profile is acquired afresh, and Halted leaves by
    /// itself when the stripe returns. `_checked` is the proof that [`Self::check`] loaded this sample.
    pub fn fit_lines(&mut self, _checked: &Checked<'_>) -> Result<Lines, Rejection> {
        let mut fits = [None; MAX_SHEETS];
        for s in 0..self.sheet_count {
            match self.processors[s].process_loaded() {
                Ok(fit) => fits[s] = Some(fit),
                Err(e) => {
                    if e == ProfileError::TrackLost {
                        self.processors[s].reset_tracking();
                    }
                    return Err(Rejection::Profile(e));
                }
            }
        }
        Ok(Lines { fits })
    }

    /// Features, normalised lines, stripe directions and mean points under
    /// the intrinsics `k`.
    pub fn measure(&self, lines: &Lines, k: &Intrinsics) -> Result<Measurement, Rejection> {
        let mut m = Measurement {
            features: LineFeatures::zeros(),
            lines_n: [ImageLine {
                theta: 0.0,
                rho: 0.0,
            }; MAX_SHEETS],
            directions: [Vector3::zeros(); MAX_SHEETS],
            mean_points: [Vector3::zeros(); MAX_SHEETS],
            ends: [[Vector3::from_element(f64::NAN); 2]; MAX_SHEETS],
            ends_px: [[Vector2::from_element(f64::NAN); 2]; MAX_SHEETS],
        };
        // pixel_to_normalised with the divisions taken once per sample.
        let (iu, iv) = (1.0 / k.alpha_u, 1.0 / k.alpha_v);
        for s in 0..self.sheet_count {
            let fit = lines.fits[s].ok_or(Rejection::Profile(ProfileError::Degenerate))?;
            m.features[2 * s] = fit.line.theta;
            m.features[2 * s + 1] = fit.line.rho;
            let line_n = k.line_to_normalised(&fit.line).ok_or(Rejection::Line)?;
            m.lines_n[s] = line_n;
            m.directions[s] = self.sheets[s].stripe_direction(&line_n);
            // Σ P = Σ z (x, y, 1), summed in scalars.
            let (mut sx, mut sy, mut sz, mut count) = (0.0, 0.0, 0.0, 0u32);
            for p in self.processors[s].tracked_points() {
                let (x, y) = ((p.x - k.u0) * iu, (p.y - k.v0) * iv);
                if let Ok(z) = self.sheets[s].reverse_project_depth(x, y, self.max_range_m) {
                    sx += x * z;
                    sy += y * z;
                    sz += z;
                    let point = Vector3::new(x * z, y * z, z);
                    if count == 0 {
                        m.ends[s][0] = point;
                        m.ends_px[s][0] = p;
                    }
                    m.ends[s][1] = point;
                    m.ends_px[s][1] = p;
                    count += 1;
                }
            }
            // No pixel reverse-projects only when the intrinsics in use are far
            // off on a grazing sheet; the distance then comes from the line.
            m.mean_points[s] = if count == 0 {
                Vector3::from_element(f64::NAN)
            } else {
                Vector3::new(sx, sy, sz) / f64::from(count)
            };
        }
        Ok(m)
    }

    /// The face distance r along `normal_c` (method.md §3): the mean over
    /// sheets of n̂ᵀ P̄, or from the line where no point reverse-projects.
    pub fn distance(&self, m: &Measurement, normal_c: &Vector3<f64>) -> Result<f64, Rejection> {
        let mut distance = 0.0;
        for s in 0..self.sheet_count {
            distance += if m.has_point(s) {
                normal_c.dot(&m.mean_points[s])
            } else {
                self.sheets[s]
                    .distance_from_line(normal_c, &m.lines_n[s])
                    .ok_or(Rejection::Distance)?
            };
        }
        Ok(distance / self.sheet_count as f64)
    }
}
