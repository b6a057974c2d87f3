//! The motion (docs/calibration.md, "Designing the motion"): which flange
//! poses to visit, chosen from a grid within the limits so that the
//! information on the unknowns grows fastest (greedy D-optimal design on the
//! nominal rig), keeping each stripe on the surface and in the image.

use crate::model::{Observation, State};
use nalgebra::{DMatrix, UnitQuaternion, Vector3};

/// The image and where a stripe must lie in it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Image {
    /// Width, pixels.
    pub width: f64,
    /// Height, pixels.
    pub height: f64,
    /// Half the segment length taken about the point of the line nearest
    /// the image centre, pixels.
    pub half_length_px: f64,
    /// Margin kept from the image's edges, pixels.
    pub margin_px: f64,
}

impl Image {
    /// The segment a stripe on `line` (homogeneous, pixels) would give:
    /// `half_length_px` either side of the foot of the image centre; `None`
    /// if either end falls outside the image less its margin.
    #[must_use]
    pub fn segment(&self, line: &Vector3<f64>) -> Option<[[f64; 2]; 2]> {
        let h = line.x.hypot(line.y);
        if h.is_nan() || h <= 0.0 {
            return None;
        }
        let (nx, ny, c) = (line.x / h, line.y / h, line.z / h);
        let (cx, cy) = (self.width / 2.0, self.height / 2.0);
        let dist = nx * cx + ny * cy + c;
        let (fx, fy) = (cx - dist * nx, cy - dist * ny);
        let mut ends = [[0.0; 2]; 2];
        for (k, t) in [-self.half_length_px, self.half_length_px]
            .iter()
            .enumerate()
        {
            let (u, v) = (fx - t * ny, fy + t * nx);
            let inside = (self.margin_px..self.width - self.margin_px).contains(&u)
                && (self.margin_px..self.height - self.margin_px).contains(&v);
            if !inside {
                return None;
            }
            ends[k] = [u, v];
        }
        Some(ends)
    }
}

/// How far the head may move from its start for calibration: the camera
/// tilted about its x and y axes, rolled about its optical axis, moved
/// along its optical axis and across it (in its own x and y).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reach {
    /// Tilts up to ± this, radians.
    pub tilt_rad: f64,
    /// Rolls up to ± this, radians.
    pub roll_rad: f64,
    /// Along the camera's optical axis, up to ± this, metres.
    pub depth_m: f64,
    /// Across it, up to ± this, metres.
    pub lateral_m: f64,
    /// Steps per axis of the candidate grid (odd: the start is on it).
    pub steps: usize,
}

/// A flange pose: orientation and origin in the base frame.
pub type Pose = (UnitQuaternion<f64>, Vector3<f64>);

/// How a candidate moves the camera from where it starts, in the camera's
/// own frame: tilts about x and y, the roll about z (radians), then the
/// offset along x, y and z (metres).
pub type Offset = [f64; 6];

/// The candidate flange poses: the camera moved from `start_camera` (its
/// pose in the base frame) over a grid of tilts, rolls and offsets in its
/// own frame, each mapped to the flange through `state`'s hand–eye.
#[must_use]
pub fn candidates(state: &State, start_camera: &Pose, reach: &Reach) -> Vec<Pose> {
    candidates_with_offsets(state, start_camera, reach)
        .into_iter()
        .map(|(p, _)| p)
        .collect()
}

/// [`candidates`], each with its [`Offset`] from the start.
#[must_use]
pub fn candidates_with_offsets(
    state: &State,
    start_camera: &Pose,
    reach: &Reach,
) -> Vec<(Pose, Offset)> {
    let steps = reach.steps.max(1);
    let grid = |half: f64| -> Vec<f64> {
        if steps == 1 {
            return vec![0.0];
        }
        (0..steps)
            .map(|k| half * (2.0 * k as f64 / (steps - 1) as f64 - 1.0))
            .collect()
    };
    let (tilts, rolls, depths, laterals) = (
        grid(reach.tilt_rad),
        grid(reach.roll_rad),
        grid(reach.depth_m),
        grid(reach.lateral_m),
    );
    let (rc0, tc0) = start_camera;
    let mut out = Vec::new();
    for &tx in &tilts {
        for &ty in &tilts {
            for &rz in &rolls {
                for &dz in &depths {
                    for &dx in &laterals {
                        for &dy in &laterals {
                            let turn = UnitQuaternion::from_scaled_axis(Vector3::new(tx, ty, rz));
                            let rc = rc0 * turn;
                            let tc = tc0 + rc0 * Vector3::new(dx, dy, dz);
                            let rf = rc * state.rig.hand_eye_rotation.inverse();
                            let tf = tc - rf * state.rig.hand_eye_translation_m;
                            out.push(((rf, tf), [tx, ty, rz, dx, dy, dz]));
                        }
                    }
                }
            }
        }
    }
    out
}

/// The observations the nominal rig predicts at a flange pose: one per
/// sheet whose stripe lies in the image; `None` unless every sheet's does.
#[must_use]
pub fn predicted(nominal: &State, pose: &Pose, image: &Image) -> Option<Vec<Observation>> {
    (0..nominal.rig.sheets.len())
        .map(|sheet| {
            let mut o = Observation {
                flange_rotation: pose.0,
                flange_translation_m: pose.1,
                sheet,
                ends_px: [[0.0; 2]; 2],
            };
            o.ends_px = image.segment(&nominal.predicted_line(&o)?)?;
            Some(o)
        })
        .collect()
}

/// How far off a nominal rig may be, per parameter, the scale [`design`]
/// weighs the information by: each sheet's `a` 0.5 /m, the hand–eye 3° and
/// 1 cm, the intrinsics 10 % of the nominal focal lengths, the surface 0.5.
#[must_use]
pub fn prior_std(nominal: &State) -> Vec<f64> {
    let lay = nominal.layout();
    let mut prior = vec![0.5; lay.len()];
    for c in 0..3 {
        prior[lay.rotation() + c] = 3f64.to_radians();
        prior[lay.translation() + c] = 0.01;
    }
    for c in 0..4 {
        prior[lay.intrinsics() + c] = 0.1 * nominal.rig.intrinsics[c.min(1)];
    }
    prior
}

/// Chooses `count` poses from `candidates` greedily, each the one that
/// adds most to the log-determinant of the information (on the nominal rig,
/// its parameters scaled to unit prior `prior_std`), among those whose
/// stripes all lie in the image. A pose may be chosen again (it then
/// counts as more samples there). Returns the poses in the order chosen.
#[must_use]
pub fn design(
    nominal: &State,
    candidates: &[Pose],
    image: &Image,
    count: usize,
    prior_std: &[f64],
) -> Vec<Pose> {
    design_after(nominal, candidates, image, count, prior_std, &[])
}

/// [`design`] continued after the poses already `taken`: their information
/// (predicted on `state`, as a designed pose's) is counted before the first
/// choice, so the new poses add what those lack.
#[must_use]
pub fn design_after(
    state: &State,
    candidates: &[Pose],
    image: &Image,
    count: usize,
    prior_std: &[f64],
    taken: &[Pose],
) -> Vec<Pose> {
    let n = state.layout().len();
    // A pose's rows, scaled by the prior; `None` where a stripe would leave
    // the image.
    let rows_at = |p: &Pose| -> Option<DMatrix<f64>> {
        let obs = predicted(state, p, image)?;
        let (_, j) = state.residuals(&obs, true)?;
        let mut j = j?;
        for c in 0..n {
            let s = prior_std.get(c).copied().unwrap_or(1.0);
            j.column_mut(c).scale_mut(s);
        }
        Some(j)
    };
    let rows: Vec<(usize, DMatrix<f64>)> = candidates
        .iter()
        .enumerate()
        .filter_map(|(k, p)| Some((k, rows_at(p)?)))
        .collect();
    let mut info = DMatrix::<f64>::identity(n, n);
    // The poses taken are where the stripes were seen: counted with the
    // image's margin waived.
    let seen = Image {
        margin_px: f64::NEG_INFINITY,
        ..*image
    };
    for p in taken {
        let Some(obs) = predicted(state, p, &seen) else {
            continue;
        };
        let Some((_, Some(mut j))) = state.residuals(&obs, true) else {
            continue;
        };
        for c in 0..n {
            let s = prior_std.get(c).copied().unwrap_or(1.0);
            j.column_mut(c).scale_mut(s);
        }
        info += j.transpose() * &j;
    }
    let mut chosen = Vec::with_capacity(count);
    for _ in 0..count {
        let Some(inv) = info.clone().try_inverse() else {
            break;
        };
        // log det(F + JᵀJ) − log det F = log det(I + J F⁻¹ Jᵀ).
        let best = rows
            .iter()
            .map(|(k, j)| {
                let m = DMatrix::<f64>::identity(j.nrows(), j.nrows()) + j * &inv * j.transpose();
                let gain = m.cholesky().map_or(f64::NEG_INFINITY, |c| {
                    2.0 * c.l().diagonal().iter().map(|d| d.ln()).sum::<f64>()
                });
                (*k, gain, j)
            })
            .max_by(|a, b| a.1.total_cmp(&b.1));
        let Some((k, _, j)) = best else {
            break;
        };
        info += j.transpose() * j;
        chosen.push(candidates[k]);
    }
    chosen
}
