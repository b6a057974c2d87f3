//! Stage 3, the σ view: the intrinsics σ = (α_u, α_v, u0, v0) in use
//! (method.md §6), and the dispatch over how they are known, as the law's
//! is inside `Law`: known, integrated by the paper's adaptive law (§6.1), or
//! self-calibrated from keyframes of robot poses and pixel lines (§6.2),
//! which also gates the face and flies the acquisition motion it designed.
//! Owns what depends on σ̂: the goal lines in normalised coordinates.

use super::config::IntrinsicsMode;
use super::law::LawOutput;
use super::measure::{Checked, Lines, Measurement};
use crate::camera::Intrinsics;
use crate::control::CameraTwist;
use crate::geometry::ImageLine;
use crate::intrinsics::excitation::{DesignInputs, Flight, design};
use crate::intrinsics::model::Face;
use crate::intrinsics::{EkfConfig, SelfCalibration, Verdict, pixel_line_jacobians};
use crate::linalg::damped_pinv;
use crate::sheet::LightSheet;
use ipc_types::MAX_SHEETS;
use nalgebra::{UnitQuaternion, Vector3};

/// What the face stage needs from the measuring stages, for the
/// self-calibration's start and its motion design.
#[derive(Debug, Clone, Copy)]
pub(super) struct Seen<'a> {
    pub checked: &'a Checked<'a>,
    pub lines: &'a Lines,
    pub features: &'a Measurement,
    pub sheets: &'a [LightSheet],
    /// The angular-rate limit, rad/s.
    pub w_max: f64,
    /// r*, the fallback distance of a face seen through no point.
    pub goal_distance_m: f64,
}

/// The σ stage's verdict on the face the normal estimator offers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Gate {
    /// Use the estimator's face.
    Open,
    /// σ̂ was just identified: use the face the solver found.
    Identified(Face),
    /// Keep acquiring.
    Wait,
    /// σ cannot be identified from this motion.
    NotIdentifiable,
}

/// The self-calibration's state while and after acquiring.
#[derive(Debug, Clone)]
struct SelfCalibrating {
    config: EkfConfig,
    calibration: Option<SelfCalibration>,
    /// The designed acquisition motion, as flown.
    excitation: Option<Flight>,
    /// The identified face has been handed to the normal estimator.
    face_taken: bool,
    /// When self-calibration started, seconds (its time limit counts from here).
    started_s: f64,
    /// The motion has been designed again on the settled estimate.
    redesigned: bool,
}

/// How σ̂ is obtained.
// One servo holds one estimator for its lifetime, inline: a box would only
// add an indirection to the hot path.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
enum Estimator {
    Known,
    Adaptive,
    SelfCalibrated(SelfCalibrating),
}

/// σ̂ and its estimator.
#[derive(Debug, Clone)]
pub(super) struct Sigma {
    /// σ̂ in use.
    pub intrinsics: Intrinsics,
    nominal: Intrinsics,
    bound: f64,
    estimator: Estimator,
    /// The goal lines as configured (pixels) and under σ̂ (normalised).
    goal_pixel_lines: [ImageLine; MAX_SHEETS],
    pub goal_lines_normalised: [ImageLine; MAX_SHEETS],
    sheet_count: usize,
    /// One-sigma of σ̂ (self-calibration).
    pub std: [f64; 4],
}

/// Builds the excitation design's inputs at the current pose (each sheet's
/// measured line covariance, the sample rate) and hands them, with each
/// sheet's inlier count, to `f`.
fn with_design_inputs<R>(
    seen: &Seen<'_>,
    (intrinsics, face): (&Intrinsics, &Face),
    f: impl FnOnce(&DesignInputs<'_>, [usize; MAX_SHEETS]) -> R,
) -> R {
    let covariances = seen.lines.covariances();
    let start = seen.checked.pose();
    let dt = seen.checked.dt_s;
    let inputs = DesignInputs {
        intrinsics,
        face,
        start: &start,
        sheets: seen.sheets,
        covariances: &covariances[..seen.sheets.len()],
        sample_rate_hz: if dt > 0.0 { 1.0 / dt } else { 1000.0 },
        w_max: seen.w_max,
    };
    let inliers = core::array::from_fn(|s| seen.lines.fits[s].map_or(0, |fit| fit.inliers));
    f(&inputs, inliers)
}

impl SelfCalibrating {
    /// Seeds self-calibration with the face seen through the nominal σ and
    /// designs the acquisition motion from the pose it starts at.
    fn start(&mut self, seen: &Seen<'_>, nominal: &Intrinsics, normal_w: &Vector3<f64>) {
        let (c, m) = (seen.checked, seen.features);
        let n_c = c.orientation.inverse() * normal_w;
        let r = if m.has_point(0) {
            n_c.dot(&m.mean_points[0])
        } else {
            seen.sheets[0]
                .distance_from_line(&n_c, &m.lines_n[0])
                .unwrap_or(seen.goal_distance_m)
        };
        let centre = Vector3::from(c.robot.camera_in_world.position_m);
        let face = Face {
            normal: *normal_w,
            offset: r.abs().max(1e-3) + normal_w.dot(&centre),
        };
        let now_s = c.time_s;
        let excitation = with_design_inputs(seen, (nominal, &face), |inputs, inliers| {
            let e = design(&self.config.excitation, inputs);
            Flight::new(e, now_s, inputs.start.orientation, inliers)
        });
        self.calibration = Some(SelfCalibration::new(self.config, nominal, face));
        self.excitation = Some(excitation);
        self.started_s = now_s;
        self.redesigned = false;
    }

    /// Designs the motion again, once, from the settled estimate of σ and the
    /// face (the first design had only the nominal σ's view of the face).
    fn redesign(&mut self, seen: &Seen<'_>) {
        let Some(cal) = self.calibration.as_ref() else {
            return;
        };
        let (k, face) = (cal.intrinsics(), cal.face());
        let now_s = seen.checked.time_s;
        let config = self.config.excitation;
        self.excitation = Some(with_design_inputs(seen, (&k, &face), |inputs, inliers| {
            Flight::new(
                design(&config, inputs),
                now_s,
                inputs.start.orientation,
                inliers,
            )
        }));
        self.redesigned = true;
    }

    /// Whether the motion should be designed again now: it has not been,
    /// and the estimate has settled, or two seconds of the first design have
    /// not settled it (then the best estimate so far beats the nominal σ's
    /// view of the face).
    fn wants_redesign(&self, now_s: f64) -> bool {
        let waited = now_s - self.started_s >= 2.0;
        !self.redesigned
            && self
                .calibration
                .as_ref()
                .is_some_and(|c| c.verdict() == Verdict::Collecting && (c.settled_once() || waited))
    }

    fn identified(&self) -> bool {
        self.calibration
            .as_ref()
            .is_some_and(|c| c.verdict() == Verdict::Identified)
    }
}

impl Sigma {
    pub fn new(
        mode: IntrinsicsMode,
        intrinsics: Intrinsics,
        bound: f64,
        ekf_config: EkfConfig,
        goal_pixel_lines: [ImageLine; MAX_SHEETS],
        goal_lines_normalised: [ImageLine; MAX_SHEETS],
        sheet_count: usize,
    ) -> Self {
        let estimator = match mode {
            IntrinsicsMode::Known => Estimator::Known,
            IntrinsicsMode::Paper => Estimator::Adaptive,
            IntrinsicsMode::Ekf => Estimator::SelfCalibrated(SelfCalibrating {
                config: ekf_config,
                calibration: None,
                excitation: None,
                face_taken: false,
                started_s: 0.0,
                redesigned: false,
            }),
        };
        Self {
            intrinsics,
            nominal: intrinsics,
            bound,
            estimator,
            goal_pixel_lines,
            goal_lines_normalised,
            sheet_count,
            std: [0.0; 4],
        }
    }

    /// Whether σ̂ is estimated (goals need then not be explained by a face
    /// under the nominal σ).
    pub const fn estimated(&self) -> bool {
        !matches!(self.estimator, Estimator::Known)
    }

    /// The self-calibration and its flight, when self-calibrating.
    pub fn self_calibration(&self) -> Option<(&SelfCalibration, Option<Flight>)> {
        match &self.estimator {
            Estimator::SelfCalibrated(s) => s.calibration.as_ref().map(|c| (c, s.excitation)),
            _ => None,
        }
    }

    /// The goal lines in pixels (to restore after a refused goal).
    pub const fn clone_goal(&self) -> [ImageLine; MAX_SHEETS] {
        self.goal_pixel_lines
    }

    /// Replaces the goal lines (a new goal at run time); false, and nothing
    /// changed, when a line has no image under σ̂.
    pub fn set_goal(&mut self, pixel: &[ImageLine; MAX_SHEETS]) -> bool {
        let mut normalised = self.goal_lines_normalised;
        for s in 0..self.sheet_count {
            match self.intrinsics.line_to_normalised(&pixel[s]) {
                Some(l) => normalised[s] = l,
                None => return false,
            }
        }
        self.goal_pixel_lines = *pixel;
        self.goal_lines_normalised = normalised;
        true
    }

    /// Keeps σ̂ inside nominal × (1 ± bound) (u0, v0: ± bound × focal
    /// length) and refreshes the goal lines under it.
    fn set(&mut self, k: Intrinsics) {
        if !k.is_valid() {
            return;
        }
        let (n, b) = (&self.nominal, self.bound);
        let f = 0.5 * (n.alpha_u + n.alpha_v);
        self.intrinsics = Intrinsics {
            alpha_u: k
                .alpha_u
                .clamp(n.alpha_u * (1.0 - b), n.alpha_u * (1.0 + b)),
            alpha_v: k
                .alpha_v
                .clamp(n.alpha_v * (1.0 - b), n.alpha_v * (1.0 + b)),
            u0: k.u0.clamp(n.u0 - b * f, n.u0 + b * f),
            v0: k.v0.clamp(n.v0 - b * f, n.v0 + b * f),
        };
        for s in 0..self.sheet_count {
            if let Some(l) = self
                .intrinsics
                .line_to_normalised(&self.goal_pixel_lines[s])
            {
                self.goal_lines_normalised[s] = l;
            }
        }
    }

    /// The σ view of a sample: self-calibration adds the sample's pixel
    /// lines at the camera pose and runs one solver iteration (σ̂ follows
    /// the best hypothesis while acquiring, the refinement every 50 samples
    /// once identified, nothing once not identifiable); the other modes
    /// change nothing here. Returns σ̂ to measure the sample with.
    pub fn observe(
        &mut self,
        checked: &Checked<'_>,
        lines: &Lines,
        sheets: &[LightSheet],
    ) -> Intrinsics {
        let Estimator::SelfCalibrated(sc) = &mut self.estimator else {
            return self.intrinsics;
        };
        let Some(cal) = sc.calibration.as_mut() else {
            return self.intrinsics;
        };
        if cal.verdict() == Verdict::NotIdentifiable {
            return self.intrinsics;
        }
        cal.add_sample(&checked.pose(), sheets, &lines.fits[..sheets.len()]);
        cal.iterate();
        let identified = cal.verdict() == Verdict::Identified;
        if !identified || cal.samples().0.is_multiple_of(50) {
            let k = cal.intrinsics();
            self.std = cal.bound_px();
            self.set(k);
        }
        self.intrinsics
    }

    /// The face stage's gate (armed only): self-calibration starts (or
    /// redesigns its motion) here and holds the face back until its
    /// verdict; the other modes let it through.
    pub fn gate(&mut self, seen: &Seen<'_>, normal_w: &Vector3<f64>) -> Gate {
        let nominal = self.nominal;
        let Estimator::SelfCalibrated(sc) = &mut self.estimator else {
            return Gate::Open;
        };
        let now_s = seen.checked.time_s;
        if sc.calibration.is_none() {
            sc.start(seen, &nominal, normal_w);
        } else if sc.wants_redesign(now_s) {
            sc.redesign(seen);
        }
        let Some(cal) = sc.calibration.as_mut() else {
            return Gate::Open;
        };
        let before = cal.verdict();
        let verdict = cal.judge(now_s - sc.started_s);
        match verdict {
            Verdict::Collecting => Gate::Wait,
            Verdict::NotIdentifiable => Gate::NotIdentifiable,
            Verdict::Identified => {
                let face = (!sc.face_taken).then(|| cal.face());
                sc.face_taken = true;
                if before != Verdict::Identified {
                    let k = cal.intrinsics();
                    self.std = cal.bound_px();
                    self.set(k);
                }
                face.map_or(Gate::Open, Gate::Identified)
            }
        }
    }

    /// The acquisition motion the self-calibration designed, if it flies one.
    pub fn acquisition_twist(
        &mut self,
        checked: &Checked<'_>,
        lines: &Lines,
    ) -> Option<CameraTwist> {
        match &mut self.estimator {
            Estimator::SelfCalibrated(SelfCalibrating {
                excitation: Some(flight),
                ..
            }) => Some(flight.twist(checked.time_s, &checked.orientation, &lines.inliers())),
            _ => None,
        }
    }

    /// The twist back to where the designed motion started, when it carried
    /// the stripe off the face (see `Flight::recover`).
    pub fn recover(
        &mut self,
        now_s: f64,
        orientation: &UnitQuaternion<f64>,
    ) -> Option<CameraTwist> {
        match &mut self.estimator {
            Estimator::SelfCalibrated(SelfCalibrating {
                excitation: Some(flight),
                ..
            }) => Some(flight.recover(now_s, orientation)),
            _ => None,
        }
    }

    /// Whether the self-calibration's motion is what acquisition flies.
    pub const fn flies(&self) -> bool {
        matches!(self.estimator, Estimator::SelfCalibrated(_))
    }

    /// Forgets an acquisition that did not identify σ (re-arming retries);
    /// the adaptive law starts again from the nominal σ.
    pub fn restart_unless_identified(&mut self) {
        if let Estimator::SelfCalibrated(sc) = &mut self.estimator {
            if sc.identified() {
                return;
            }
            sc.calibration = None;
            sc.excitation = None;
            sc.face_taken = false;
            sc.redesigned = false;
        }
        let nominal = self.nominal;
        self.set(nominal);
    }

    /// The law's twist through σ's estimator: the paper's adaptive law
    /// (eq. 38–42) solves (ω, σ̇) = N⁺ (−λ_r e − J_v v) with N = (J_ω, μ)
    /// and integrates σ̂ over `dt` within the plausible range; the other
    /// modes pass the law's twist through. `None` when μ cannot be formed.
    pub fn adapt(
        &mut self,
        out: &LawOutput,
        lines_n: &[ImageLine; MAX_SHEETS],
        (lambda_r, damping, dt): (f64, f64, f64),
    ) -> Option<(CameraTwist, f64)> {
        if !matches!(self.estimator, Estimator::Adaptive) {
            return Some((out.twist, out.cond));
        }
        let mut n = nalgebra::SMatrix::<f64, { 2 * MAX_SHEETS }, 7>::zeros();
        n.fixed_view_mut::<{ 2 * MAX_SHEETS }, 3>(0, 0)
            .copy_from(&out.j_w);
        for s in 0..self.sheet_count {
            let (_, _, mu) = pixel_line_jacobians(&self.intrinsics, &lines_n[s])?;
            n.fixed_view_mut::<2, 4>(2 * s, 3).copy_from(&mu);
        }
        let rhs = -out.error * lambda_r - out.j_v * out.twist.v;
        let (pinv, cond) = damped_pinv(&n, (2 * self.sheet_count).min(7), damping);
        let solution = pinv * rhs;
        let w = Vector3::new(solution[0], solution[1], solution[2]);
        let mut sigma = self.intrinsics.to_array();
        for i in 0..4 {
            sigma[i] += solution[3 + i] * dt;
        }
        self.set(Intrinsics::from_array(sigma));
        Some((CameraTwist { v: out.twist.v, w }, cond))
    }
}
