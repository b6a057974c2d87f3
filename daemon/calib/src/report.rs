//! What a calibration writes (issue 27's file contract): `calibration.toml`,
//! the config fragment with `servo.sheets`, `servo.intrinsics` and
//! `rig.hand_eye` in the config's own forms, and `report.json`, every
//! parameter with its bound or marked not determined. A block with any
//! parameter the data did not determine is not written: never a file with
//! a made-up value.

use crate::model::State;
use crate::solve::Solution;
use std::fmt::Write as _;

/// Why no `calibration.toml`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum WriteError {
    /// These parameters were not determined by the motion.
    Undetermined(Vec<String>),
    /// A sheet's plane does not face the camera's optical axis (`a_z ≤ 0`):
    /// it has no `(normal, z0)` with z0 > 0 in the config's form.
    SheetBehind(usize),
}

impl std::fmt::Display for WriteError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Undetermined(names) => write!(
                f,
                "not determined by the motion, so not written: {}",
                names.join(", ")
            ),
            Self::SheetBehind(j) => write!(
                f,
                "sheet {j}'s plane does not cross the optical axis in front of the camera"
            ),
        }
    }
}

impl std::error::Error for WriteError {}

/// A sheet in the config's form `normal ᵀ P = z0_m` with the normal's z
/// component 1 (`a = n_s / z0`, so `n_s = a / a_z`, `z0 = 1 / a_z`).
///
/// # Errors
/// The plane does not cross the optical axis in front of the camera.
pub fn sheet_config(state: &State, j: usize) -> Result<([f64; 3], f64), WriteError> {
    let a = state.rig.sheets[j];
    if a.z <= 0.0 || !a.iter().all(|v| v.is_finite()) {
        return Err(WriteError::SheetBehind(j));
    }
    Ok(([a.x / a.z, a.y / a.z, 1.0], 1.0 / a.z))
}

/// `calibration.toml`: the rig as reachd's config writes it.
///
/// # Errors
/// A parameter of the rig was not determined, or a sheet is behind.
pub fn calibration_toml(solution: &Solution) -> Result<String, WriteError> {
    let lay = solution.state.layout();
    let rig_end = lay.plane_normal();
    let missing: Vec<String> = (0..rig_end)
        .filter(|&k| solution.std[k].is_none())
        .map(|k| solution.names[k].clone())
        .collect();
    if !missing.is_empty() {
        return Err(WriteError::Undetermined(missing));
    }
    let s = &solution.state;
    let mut out = String::from(
        "# Written by reach calibrate: the rig's light sheets, intrinsics and hand–eye\n\
         # as estimated; each value's Cramér–Rao bound is in report.json.\n\n[servo]\n",
    );
    let k = s.rig.intrinsics;
    let _ = writeln!(
        out,
        "intrinsics = [{:?}, {:?}, {:?}, {:?}]",
        k[0], k[1], k[2], k[3]
    );
    for j in 0..lay.sheets {
        let (n, z0) = sheet_config(s, j)?;
        let _ = writeln!(
            out,
            "\n[[servo.sheets]]\nnormal = [{:?}, {:?}, {:?}]\nz0_m = {z0:?}",
            n[0], n[1], n[2]
        );
    }
    let q = s.rig.hand_eye_rotation.quaternion();
    let t = s.rig.hand_eye_translation_m;
    let _ = writeln!(
        out,
        "\n# The camera in the flange frame (tool0 → camera).\n[rig.hand_eye]\n\
         rotation_wxyz = [{:?}, {:?}, {:?}, {:?}]\ntranslation_m = [{:?}, {:?}, {:?}]",
        q.w, q.i, q.j, q.k, t.x, t.y, t.z
    );
    Ok(out)
}

/// `report.json`: every parameter's estimate and bound (both `null` where
/// not determined), the residuals' RMS and count, the surface found.
#[must_use]
pub fn report_json(solution: &Solution) -> serde_json::Value {
    let s = &solution.state;
    let lay = s.layout();
    let value = |k: usize| -> f64 {
        let sheets_end = lay.rotation();
        if k < sheets_end {
            s.rig.sheets[k / 3][k % 3]
        } else if k < lay.translation() {
            s.rig.hand_eye_rotation.scaled_axis()[k - lay.rotation()]
        } else if k < lay.intrinsics() {
            s.rig.hand_eye_translation_m[k - lay.translation()]
        } else if k < lay.plane_normal() {
            s.rig.intrinsics[k - lay.intrinsics()]
        } else if k < lay.plane_distance() {
            // The tangent increments are zero at the estimate; the normal
            // itself is under "surface".
            0.0
        } else {
            s.plane.distance_m
        }
    };
    let parameters: Vec<serde_json::Value> = (0..lay.len())
        .map(|k| {
            let determined = solution.std[k].is_some();
            serde_json::json!({
                "name": solution.names[k],
                "value": determined.then(|| value(k)),
                "bound": solution.std[k],
                "determined": determined,
            })
        })
        .collect();
    serde_json::json!({
        "parameters": parameters,
        "undetermined": solution.undetermined(),
        "residuals": { "count": solution.residuals.len(), "rms_px": solution.rms_px },
        "surface": {
            "normal": s.plane.normal.as_slice(),
            "distance_m": s.plane.distance_m,
        },
        "units": "sheets a (1/m, aᵀP = 1 in the camera frame); hand_eye.rotation as a rotation \
                  vector (rad); hand_eye.translation (m, flange frame); intrinsics (px); bounds \
                  one sigma in the same units (the rotation's about the estimate's own axes)",
    })
}
