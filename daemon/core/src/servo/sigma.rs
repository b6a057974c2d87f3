//! Stage 2b, the intrinsics σ = (α_u, α_v, u0, v0) in use (method.md §6):
//! known, integrated by the paper's adaptive law (§6.1), or self-calibrated
//! from keyframes of robot poses and pixel lines (§6.2). Owns what depends
//! on σ̂: the goal lines in normalised coordinates.

use super::config::IntrinsicsMode;
use crate::camera::Intrinsics;
use crate::control::{CameraTwist, LineFeatures, LineJacobian};
use crate::geometry::ImageLine;
use crate::intrinsics::excitation::{DesignInputs, Flight, design};
use crate::intrinsics::model::{Face, Pose};
use crate::intrinsics::{EkfConfig, SelfCalibration, Verdict, pixel_line_jacobians};
use crate::linalg::damped_pinv;
use crate::profile::LineFit;
use crate::sheet::LightSheet;
use ipc_types::{MAX_SHEETS, RobotState};
use nalgebra::{UnitQuaternion, Vector3};

/// σ̂ and its estimator.
#[derive(Debug, Clone)]
pub(super) struct Sigma {
    pub mode: IntrinsicsMode,
    /// σ̂ in use.
    pub intrinsics: Intrinsics,
    nominal: Intrinsics,
    bound: f64,
    pub calibration: Option<SelfCalibration>,
    /// The designed acquisition motion, as flown.
    pub excitation: Option<Flight>,
    /// The identified face has been handed to the normal estimator.
    face_taken: bool,
    /// When self-calibration started, seconds (its time limit counts from here).
    calibration_started_s: f64,
    /// The motion has been designed again on the settled estimate.
    redesigned: bool,
    pub ekf_config: EkfConfig,
    /// The goal lines as configured (pixels) and under σ̂ (normalised).
    goal_pixel_lines: [ImageLine; MAX_SHEETS],
    pub goal_lines_normalised: [ImageLine; MAX_SHEETS],
    sheet_count: usize,
    /// One-sigma of σ̂ (self-calibration).
    pub std: [f64; 4],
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
        Self {
            mode,
            intrinsics,
            nominal: intrinsics,
            bound,
            calibration: None,
            excitation: None,
            face_taken: false,
            calibration_started_s: 0.0,
            redesigned: false,
            ekf_config,
            goal_pixel_lines,
            goal_lines_normalised,
            sheet_count,
            std: [0.0; 4],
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
    pub fn set(&mut self, k: Intrinsics) {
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

    /// Self-calibration: adds the sample's pixel lines at the camera pose
    /// and runs one solver iteration while acquiring; σ̂ follows the best
    /// hypothesis. Nothing once the verdict is in.
    pub fn calibrate(
        &mut self,
        sheets: &[LightSheet],
        orientation: &UnitQuaternion<f64>,
        robot: &RobotState,
        fits: &[Option<LineFit>; MAX_SHEETS],
    ) {
        let Some(cal) = self.calibration.as_mut() else {
            return;
        };
        if cal.verdict() == Verdict::NotIdentifiable {
            return;
        }
        let pose = Pose {
            orientation: *orientation,
            centre: Vector3::from(robot.camera_in_world.position_m),
        };
        cal.add_sample(&pose, sheets, &fits[..sheets.len()]);
        cal.iterate();
        // While acquiring σ̂ in use follows the estimate (nothing servoes on
        // it yet); once identified it follows the refinement every 50
        // samples, a change of a few hundredths of a percent.
        let identified = cal.verdict() == Verdict::Identified;
        if !identified || cal.samples().0.is_multiple_of(50) {
            let k = cal.intrinsics();
            self.std = cal.bound_px();
            self.set(k);
        }
    }

    /// Seeds self-calibration with the face seen through the nominal σ and
    /// designs the acquisition motion from the pose it starts at.
    pub fn start_calibration(
        &mut self,
        face: Face,
        design_inputs: &DesignInputs<'_>,
        now_s: f64,
        inliers: [usize; MAX_SHEETS],
    ) {
        if self.calibration.is_none() {
            self.calibration = Some(SelfCalibration::new(self.ekf_config, &self.nominal, face));
            let e = design(&self.ekf_config.excitation, design_inputs);
            let start = design_inputs.start.orientation;
            self.excitation = Some(Flight::new(e, now_s, start, inliers));
            self.calibration_started_s = now_s;
            self.redesigned = false;
        }
    }

    /// Designs the motion again, once, from the settled estimate of σ and the
    /// face (the first design had only the nominal σ's view of the face).
    pub fn redesign(
        &mut self,
        design_inputs: &DesignInputs<'_>,
        now_s: f64,
        inliers: [usize; MAX_SHEETS],
    ) {
        let e = design(&self.ekf_config.excitation, design_inputs);
        let start = design_inputs.start.orientation;
        self.excitation = Some(Flight::new(e, now_s, start, inliers));
        self.redesigned = true;
    }

    /// Whether the motion should be designed again now: it has not been,
    /// and the estimate has settled, or two seconds of the first design have
    /// not settled it (then the best estimate so far beats the nominal σ's
    /// view of the face).
    pub fn wants_redesign(&self, now_s: f64) -> bool {
        let waited = now_s - self.calibration_started_s >= 2.0;
        !self.redesigned
            && self
                .calibration
                .as_ref()
                .is_some_and(|c| c.verdict() == Verdict::Collecting && (c.settled_once() || waited))
    }

    /// The nominal intrinsics.
    pub const fn nominal(&self) -> &Intrinsics {
        &self.nominal
    }

    /// The self-calibration's verdict at `now_s`; adopts σ̂ when Identified.
    pub fn judge(&mut self, now_s: f64) -> Verdict {
        let since = self.calibration_started_s;
        let Some(cal) = self.calibration.as_mut() else {
            return Verdict::Collecting;
        };
        let before = cal.verdict();
        let verdict = cal.judge(now_s - since);
        if verdict == Verdict::Identified && before != Verdict::Identified {
            let k = cal.intrinsics();
            self.std = cal.bound_px();
            self.set(k);
        }
        verdict
    }

    /// The identified face, once (the first call after Identified).
    pub fn take_face(&mut self) -> Option<Face> {
        let cal = self.calibration.as_ref()?;
        if cal.verdict() != Verdict::Identified || self.face_taken {
            return None;
        }
        self.face_taken = true;
        Some(cal.face())
    }

    /// Forgets an acquisition that did not identify σ (re-arming retries).
    pub fn restart_unless_identified(&mut self) {
        let identified = self
            .calibration
            .as_ref()
            .is_some_and(|c| c.verdict() == Verdict::Identified);
        if !identified {
            self.calibration = None;
            self.excitation = None;
            self.face_taken = false;
            self.redesigned = false;
            let nominal = self.nominal;
            self.set(nominal);
        }
    }

    /// The paper's adaptive law (eq. 38–42): (ω, σ̇) = N⁺ (−λ_r e − J_v v)
    /// with N = (J_ω, μ); integrates σ̂ over `dt` within the plausible range.
    pub fn adapt(
        &mut self,
        twist: &CameraTwist,
        error: &LineFeatures,
        j_v: &LineJacobian,
        j_w: &LineJacobian,
        lines_n: &[ImageLine; MAX_SHEETS],
        lambda_r: f64,
        damping: f64,
        dt: f64,
    ) -> Option<(CameraTwist, f64)> {
        let mut n = nalgebra::SMatrix::<f64, { 2 * MAX_SHEETS }, 7>::zeros();
        n.fixed_view_mut::<{ 2 * MAX_SHEETS }, 3>(0, 0)
            .copy_from(j_w);
        for s in 0..self.sheet_count {
            let (_, _, mu) = pixel_line_jacobians(&self.intrinsics, &lines_n[s])?;
            n.fixed_view_mut::<2, 4>(2 * s, 3).copy_from(&mu);
        }
        let rhs = -error * lambda_r - j_v * twist.v;
        let (pinv, cond) = damped_pinv(&n, (2 * self.sheet_count).min(7), damping);
        let solution = pinv * rhs;
        let w = Vector3::new(solution[0], solution[1], solution[2]);
        let mut sigma = self.intrinsics.to_array();
        for i in 0..4 {
            sigma[i] += solution[3 + i] * dt;
        }
        self.set(Intrinsics::from_array(sigma));
        Some((CameraTwist { v: twist.v, w }, cond))
    }
}
