//! Rigid transforms and the camera mount's lever arm (issue 25).
//!
//! Quaternions are (w, x, y, z), scalar first, as ipc_types' `Pose` holds
//! them; ROS's `geometry_msgs/Quaternion` orders them x, y, z, w, and
//! the conversion happens once, where TF messages are read.

/// A rigid transform: `child_in_parent`, a unit quaternion (w, x, y, z) and a
/// translation (metres), so that `p_parent = R p_child + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rigid {
    /// Rotation, scalar first.
    pub rotation_wxyz: [f64; 4],
    /// Translation, metres.
    pub translation_m: [f64; 3],
}

impl Rigid {
    /// The identity.
    pub const IDENTITY: Self = Self {
        rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
        translation_m: [0.0; 3],
    };

    /// `self ∘ other`: with self = a_in_b and other = c_in_a, c_in_b.
    #[must_use]
    pub fn then(&self, other: &Self) -> Self {
        let t = add(
            self.translation_m,
            rotate(self.rotation_wxyz, other.translation_m),
        );
        Self {
            rotation_wxyz: normalized(mul(self.rotation_wxyz, other.rotation_wxyz)),
            translation_m: t,
        }
    }

    /// The inverse: with self = a_in_b, b_in_a.
    #[must_use]
    pub fn inverse(&self) -> Self {
        let q = conjugate(self.rotation_wxyz);
        let t = rotate(q, self.translation_m);
        Self {
            rotation_wxyz: q,
            translation_m: [-t[0], -t[1], -t[2]],
        }
    }
}

/// Hamilton product a b.
#[must_use]
pub fn mul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    let [aw, ax, ay, az] = a;
    let [bw, bx, by, bz] = b;
    [
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ]
}

/// The conjugate (the inverse of a unit quaternion).
#[must_use]
pub fn conjugate(q: [f64; 4]) -> [f64; 4] {
    [q[0], -q[1], -q[2], -q[3]]
}

/// q scaled to unit norm (the identity for a zero quaternion).
#[must_use]
pub fn normalized(q: [f64; 4]) -> [f64; 4] {
    let n = norm4(q);
    if n > 0.0 {
        [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
    } else {
        [1.0, 0.0, 0.0, 0.0]
    }
}

/// ‖q‖.
#[must_use]
pub fn norm4(q: [f64; 4]) -> f64 {
    (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt()
}

/// R(q) v for a unit quaternion q.
#[must_use]
pub fn rotate(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
    let u = [q[1], q[2], q[3]];
    // v' = v + 2w (u × v) + 2 u × (u × v)
    let uv = cross(u, v);
    let uuv = cross(u, uv);
    [
        v[0] + 2.0 * (q[0] * uv[0] + uuv[0]),
        v[1] + 2.0 * (q[0] * uv[1] + uuv[1]),
        v[2] + 2.0 * (q[0] * uv[2] + uuv[2]),
    ]
}

/// a × b.
#[must_use]
pub fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// a + b.
#[must_use]
pub fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

/// a − b.
#[must_use]
pub fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// The end-effector twist that moves the camera with `v_cam`, `w_cam`
/// (both in the camera frame), through the mount `camera_in_ee`, expressed
/// in the end-effector frame.
///
/// The camera and the end effector are one rigid body, so they share ω, and
/// the camera origin's velocity is v_cam = v_ee + ω × r with r the camera
/// origin in the end-effector frame (the mount's lever arm). MoveIt Servo
/// moves the end-effector origin, so it must be sent v_ee = v_cam − ω × r;
/// sending v_cam as is would add ω × r to the camera's path.
#[must_use]
pub fn ee_twist_for_camera(
    camera_in_ee: &Rigid,
    v_cam: [f64; 3],
    w_cam: [f64; 3],
) -> ([f64; 3], [f64; 3]) {
    let w = rotate(camera_in_ee.rotation_wxyz, w_cam);
    let v = rotate(camera_in_ee.rotation_wxyz, v_cam);
    (sub(v, cross(w, camera_in_ee.translation_m)), w)
}

/// The camera twist in its own frame from two poses `dt_s` apart (finite
/// differences; the rotation by its axis-angle).
#[must_use]
pub fn body_twist(before: &Rigid, after: &Rigid, dt_s: f64) -> ([f64; 3], [f64; 3]) {
    if dt_s <= 0.0 || !dt_s.is_finite() {
        return ([0.0; 3], [0.0; 3]);
    }
    let q_inv = conjugate(before.rotation_wxyz);
    let dp = sub(after.translation_m, before.translation_m);
    let v = rotate(q_inv, dp);
    let mut dq = mul(q_inv, after.rotation_wxyz);
    if dq[0] < 0.0 {
        dq = [-dq[0], -dq[1], -dq[2], -dq[3]];
    }
    let s = (dq[1] * dq[1] + dq[2] * dq[2] + dq[3] * dq[3]).sqrt();
    let angle = 2.0 * s.atan2(dq[0]);
    let w = if s > 1e-12 {
        let k = angle / s / dt_s;
        [dq[1] * k, dq[2] * k, dq[3] * k]
    } else {
        [2.0 * dq[1] / dt_s, 2.0 * dq[2] / dt_s, 2.0 * dq[3] / dt_s]
    };
    ([v[0] / dt_s, v[1] / dt_s, v[2] / dt_s], w)
}
