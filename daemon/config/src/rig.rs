//! The rig's mount as a configuration gives it: reachd's `[rig.hand_eye]`,
//! a scenario's `[rig.hand_eye]` and `calibration.toml`'s use the same
//! keys, defined here once. What the transform does stays with each side:
//! reach-core maps the robot's flange to the camera, the emulator's robot
//! reports its flange.

use crate::ConfigError;

/// The camera in the flange frame (tool0 → camera): `rotation_wxyz` takes
/// camera-frame vectors into the flange frame, `translation_m` is the
/// camera centre in the flange frame. The identity (the default) makes the
/// flange the camera: the robot reports the camera's pose itself.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HandEyeSpec {
    /// Rotation, scalar first; unit length within 1e-6 (normalised on use).
    #[serde(default = "identity_rotation")]
    pub rotation_wxyz: [f64; 4],
    /// Camera centre in the flange frame, metres.
    #[serde(default)]
    pub translation_m: [f64; 3],
}

const fn identity_rotation() -> [f64; 4] {
    [1.0, 0.0, 0.0, 0.0]
}

impl Default for HandEyeSpec {
    fn default() -> Self {
        Self {
            rotation_wxyz: identity_rotation(),
            translation_m: [0.0; 3],
        }
    }
}

impl HandEyeSpec {
    /// Whether this is the identity (the flange is the camera).
    #[must_use]
    pub fn is_identity(&self) -> bool {
        *self == Self::default()
    }

    /// Checks the entry; `key` is its dotted key (`rig.hand_eye`).
    pub fn validate(&self, key: &str) -> Result<(), ConfigError> {
        let q = self.rotation_wxyz;
        let norm2: f64 = q.iter().map(|c| c * c).sum();
        if !(q.iter().all(|c| c.is_finite()) && (norm2.sqrt() - 1.0).abs() <= 1e-6) {
            return Err(ConfigError::new(
                format!("{key}.rotation_wxyz"),
                "a unit quaternion [w, x, y, z] (length 1 within 1e-6)",
            ));
        }
        for (i, t) in self.translation_m.iter().enumerate() {
            if !(t.is_finite() && t.abs() <= 2.0) {
                return Err(ConfigError::new(
                    format!("{key}.translation_m[{i}]"),
                    "finite, within ±2 m of the flange",
                ));
            }
        }
        Ok(())
    }
}

/// `[rig]`: how the camera rides on the robot.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigSpec {
    /// The camera in the flange frame.
    #[serde(default, skip_serializing_if = "HandEyeSpec::is_identity")]
    pub hand_eye: HandEyeSpec,
}

impl RigSpec {
    /// Whether the table says nothing (serialised only when it does).
    #[must_use]
    pub fn is_default(&self) -> bool {
        self.hand_eye.is_identity()
    }

    /// Checks every key under `key` (`rig`).
    pub fn validate(&self, key: &str) -> Result<(), ConfigError> {
        self.hand_eye.validate(&format!("{key}.hand_eye"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rotation_that_is_not_unit_is_named() {
        let mut h = HandEyeSpec::default();
        assert!(h.validate("rig.hand_eye").is_ok());
        h.rotation_wxyz = [1.0, 0.1, 0.0, 0.0];
        assert_eq!(
            h.validate("rig.hand_eye").unwrap_err().key,
            "rig.hand_eye.rotation_wxyz"
        );
        h = HandEyeSpec {
            translation_m: [0.0, f64::NAN, 0.0],
            ..HandEyeSpec::default()
        };
        assert_eq!(
            h.validate("rig.hand_eye").unwrap_err().key,
            "rig.hand_eye.translation_m[1]"
        );
    }
}
