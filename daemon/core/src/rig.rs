//! The camera's mount on the robot (`[rig] hand_eye`, issue 27): the robot
//! reports its flange and takes flange twists; the method works in the
//! camera. With `X = (R_X, p_X)` the camera in the flange frame:
//!
//! - pose: `R_WC = R_WF R_X`, `c = p_WF + R_WF p_X`;
//! - twist, flange → camera: `ω_c = R_Xᵀ ω_f`, `v_c = R_Xᵀ (v_f + ω_f × p_X)`;
//! - twist, camera → flange: `ω_f = R_X ω_c`, `v_f = R_X v_c − ω_f × p_X`
//!   (the flange's origin moves so that the camera's moves as commanded).
//!
//! Twists are each frame's own (body) twist: the velocity of its origin and
//! its angular velocity, in its own axes. Allocation-free.

use crate::geometry::quaternion_from_wxyz;
use ipc_types::{Pose, RobotState, Twist};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use reach_config::HandEyeSpec;

/// The flange → camera transform.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandEye {
    /// R_X: camera axes into flange axes.
    pub rotation: UnitQuaternion<f64>,
    /// p_X: the camera centre in the flange frame, metres.
    pub translation_m: Vector3<f64>,
}

impl Default for HandEye {
    fn default() -> Self {
        Self {
            rotation: UnitQuaternion::identity(),
            translation_m: Vector3::zeros(),
        }
    }
}

fn quat(wxyz: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(wxyz[0], wxyz[1], wxyz[2], wxyz[3]))
}

impl HandEye {
    /// From its config entry (validated there).
    #[must_use]
    pub fn from_spec(spec: &HandEyeSpec) -> Self {
        Self {
            rotation: quat(spec.rotation_wxyz),
            translation_m: Vector3::from(spec.translation_m),
        }
    }

    /// The config entry of this transform.
    #[must_use]
    pub fn spec(&self) -> HandEyeSpec {
        let q = self.rotation.quaternion();
        HandEyeSpec {
            rotation_wxyz: [q.w, q.i, q.j, q.k],
            translation_m: self.translation_m.into(),
        }
    }

    /// The flange's body twist as the camera's.
    #[must_use]
    pub fn camera_twist(&self, flange: &Twist) -> Twist {
        let w_f = Vector3::from(flange.angular_rad_s);
        let v_f = Vector3::from(flange.linear_m_s);
        let inv = self.rotation.inverse();
        Twist {
            linear_m_s: (inv * (v_f + w_f.cross(&self.translation_m))).into(),
            angular_rad_s: (inv * w_f).into(),
        }
    }

    /// The flange's body twist that moves the camera by `camera`.
    #[must_use]
    pub fn flange_twist(&self, camera: &Twist) -> Twist {
        let w_f = self.rotation * Vector3::from(camera.angular_rad_s);
        let v_f = self.rotation * Vector3::from(camera.linear_m_s) - w_f.cross(&self.translation_m);
        Twist {
            linear_m_s: v_f.into(),
            angular_rad_s: w_f.into(),
        }
    }

    /// The camera's pose from the flange's. A flange rotation that is not
    /// a finite unit quaternion (within 1e-6) is passed on as it came, so
    /// the servo's own check rejects the state as it would without a mount.
    #[must_use]
    pub fn camera_pose(&self, flange: &Pose) -> Pose {
        let Some(r_wf) = quaternion_from_wxyz(&flange.orientation_wxyz) else {
            return *flange;
        };
        let r_wc = r_wf * self.rotation;
        let c = Vector3::from(flange.position_m) + r_wf * self.translation_m;
        let q = r_wc.quaternion();
        Pose {
            orientation_wxyz: [q.w, q.i, q.j, q.k],
            position_m: c.into(),
        }
    }

    /// A robot's report of its flange as the camera's (header and applied
    /// command unchanged).
    #[must_use]
    pub fn camera_state(&self, flange: &RobotState) -> RobotState {
        RobotState {
            camera_in_world: self.camera_pose(&flange.camera_in_world),
            twist_in_camera: self.camera_twist(&flange.twist_in_camera),
            ..*flange
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mount() -> HandEye {
        HandEye {
            rotation: UnitQuaternion::from_scaled_axis(Vector3::new(0.3, -1.2, 0.4)),
            translation_m: Vector3::new(0.04, -0.02, 0.15),
        }
    }

    /// A broken report stays broken: the servo rejects it as without a mount.
    #[test]
    fn a_flange_rotation_that_is_not_unit_is_passed_on_unchanged() {
        let bad = Pose {
            orientation_wxyz: [1.0, 0.3, 0.0, 0.0],
            position_m: [0.1, 0.2, 0.3],
        };
        assert_eq!(mount().camera_pose(&bad), bad);
        assert!(crate::geometry::quaternion_from_wxyz(&bad.orientation_wxyz).is_none());
    }

    #[test]
    fn the_two_twist_maps_invert_each_other() {
        let x = mount();
        let t = Twist {
            linear_m_s: [0.1, -0.05, 0.2],
            angular_rad_s: [0.3, 0.1, -0.4],
        };
        let back = x.camera_twist(&x.flange_twist(&t));
        for k in 0..3 {
            assert!((back.linear_m_s[k] - t.linear_m_s[k]).abs() < 1e-15);
            assert!((back.angular_rad_s[k] - t.angular_rad_s[k]).abs() < 1e-15);
        }
    }

    /// The flange moved by its twist for a short time carries the camera
    /// where the camera's twist, integrated alone, puts it.
    #[test]
    fn a_flange_twist_moves_the_camera_as_the_camera_twist_does() {
        let x = mount();
        let cam = Twist {
            linear_m_s: [0.1, -0.05, 0.2],
            angular_rad_s: [0.3, 0.1, -0.4],
        };
        let f = x.flange_twist(&cam);
        let dt = 1e-6;
        let flange0 = Pose {
            // [0.9, 0.1, -0.3, 0.2] normalised: a robot reports unit rotations.
            orientation_wxyz: {
                let n = (0.9f64 * 0.9 + 0.1 * 0.1 + 0.3 * 0.3 + 0.2 * 0.2).sqrt();
                [0.9 / n, 0.1 / n, -0.3 / n, 0.2 / n]
            },
            position_m: [0.5, 0.2, 0.1],
        };
        let mut q0 = quat(flange0.orientation_wxyz);
        q0.renormalize();
        let step = |q: UnitQuaternion<f64>, p: Vector3<f64>, t: &Twist| {
            (
                q * UnitQuaternion::from_scaled_axis(Vector3::from(t.angular_rad_s) * dt),
                p + q * Vector3::from(t.linear_m_s) * dt,
            )
        };
        let (qf, pf) = step(q0, Vector3::from(flange0.position_m), &f);
        let q = qf.quaternion();
        let moved = x.camera_pose(&Pose {
            orientation_wxyz: [q.w, q.i, q.j, q.k],
            position_m: pf.into(),
        });
        let c0 = x.camera_pose(&flange0);
        let (qc, pc) = step(
            quat(c0.orientation_wxyz),
            Vector3::from(c0.position_m),
            &cam,
        );
        let dp = (Vector3::from(moved.position_m) - pc).norm();
        let dq = quat(moved.orientation_wxyz).angle_to(&qc);
        // First order in dt: the difference is O(dt²).
        assert!(dp < 1e-11, "{dp}");
        assert!(dq < 1e-11, "{dq}");
    }
}
