//! Pairing a stripe sample with the robot's pose at the sample's time.
//!
//! The emulator publishes the robot's state at each sample's instant, just
//! before the sample: the newest state *is* the pose at the sample's time
//! (`Pairing::Latest`, exact). A real robot's states come from TF at their
//! own rate (often 125–500 Hz) and phase, and a camera's sample is stamped
//! at its exposure's mid-time, which is in the past when it arrives. With
//! `Pairing::Interpolate` reachd keeps the last [`RING`] states and takes
//! the pose at the sample's stamp `t` from the two that bracket it,
//! `t_a ≤ t ≤ t_b`:
//!
//! - position and twist linearly, `x = x_a + s (x_b − x_a)` with
//!   `s = (t − t_a) / (t_b − t_a)` (0 when `t_a = t_b`);
//! - orientation by slerp, `q = q_a (q_a⁻¹ q_b)^s`, on the shorter arc;
//! - the paired state's header is `a`'s with the stamp `t`, so replay and
//!   the command's `robot_seq` name the earlier of the two.
//!
//! Rules (`[pairing]` in reachd's config):
//!
//! - the two states may be at most `max_gap_s` apart: across a longer gap
//!   (the robot's states stopped and resumed) the motion between them is
//!   unknown, and the sample is not paired;
//! - a sample newer than the newest state waits until a state at or after
//!   its stamp arrives, at most `max_wait_s` after the sample's stamp; one
//!   sample waits: a newer one that cannot be paired either takes its
//!   place; a sample older than the oldest state kept, or across a gap, is
//!   not paired. An unpaired sample is
//!   counted (`counters.unpaired_samples`) and not stepped on, so input
//!   that never pairs reads as stale and halts, as a missing sensor does;
//! - a state whose stamp does not advance on the newest is ignored (it
//!   cannot bracket anything the ring does not already bracket).
//!
//! Nothing here allocates: the ring is a fixed array in the loop's state.

use ipc_types::{Pose, RobotState, Twist};
use nalgebra::{Quaternion, UnitQuaternion};

/// States kept: 64 covers 128 ms of TF at 500 Hz, well beyond any wait.
pub const RING: usize = 64;

/// How reachd pairs a sample with the robot's pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PairingMode {
    /// The newest state (the emulator's exact pairing).
    #[default]
    Latest,
    /// The pose interpolated at the sample's stamp (a robot on TF).
    Interpolate,
}

/// `[pairing]`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PairingConfig {
    /// `latest` or `interpolate`.
    pub mode: PairingMode,
    /// Two states further apart than this do not bracket a sample, s.
    pub max_gap_s: f64,
    /// A sample waits for a state at or after its stamp at most this long
    /// after its stamp, s.
    pub max_wait_s: f64,
}

impl Default for PairingConfig {
    fn default() -> Self {
        Self {
            mode: PairingMode::Latest,
            max_gap_s: 0.02,
            max_wait_s: 0.02,
        }
    }
}

impl PairingConfig {
    /// Checks the keys (under `prefix`).
    pub fn validate(&self, prefix: &str) -> Result<(), reach_config::ConfigError> {
        reach_config::in_range_open_low(&format!("{prefix}.max_gap_s"), self.max_gap_s, 0.0, 1.0)?;
        reach_config::in_range(&format!("{prefix}.max_wait_s"), self.max_wait_s, 0.0, 1.0)
    }
}

/// Why a sample has no pose (yet).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Unpaired {
    /// No state at or after the stamp yet: the sample may wait.
    NotYet,
    /// Older than every state kept, across a gap longer than `max_gap_s`,
    /// or no state at all: never paired.
    Never,
}

/// The last [`RING`] robot states, oldest first, and the rule that pairs a
/// stamp with a pose.
#[derive(Debug, Clone)]
pub struct PoseRing {
    states: [RobotState; RING],
    /// Index of the oldest state.
    head: usize,
    len: usize,
    max_gap_ns: u64,
}

impl PoseRing {
    /// An empty ring whose brackets span at most `max_gap_s`.
    #[must_use]
    pub fn new(max_gap_s: f64) -> Self {
        Self {
            states: [RobotState::default(); RING],
            head: 0,
            len: 0,
            max_gap_ns: (max_gap_s * 1e9) as u64,
        }
    }

    fn at(&self, k: usize) -> &RobotState {
        &self.states[(self.head + k) % RING]
    }

    /// The newest state.
    #[must_use]
    pub fn newest(&self) -> Option<&RobotState> {
        (self.len > 0).then(|| self.at(self.len - 1))
    }

    /// Keeps `state` (the oldest falls out of a full ring); a state whose
    /// stamp does not advance on the newest is ignored (returns false).
    pub fn push(&mut self, state: &RobotState) -> bool {
        if self
            .newest()
            .is_some_and(|n| state.header.stamp_ns <= n.header.stamp_ns)
        {
            return false;
        }
        if self.len == RING {
            self.head = (self.head + 1) % RING;
            self.len -= 1;
        }
        self.states[(self.head + self.len) % RING] = *state;
        self.len += 1;
        true
    }

    /// The robot's state at `stamp_ns`, interpolated between the two
    /// states that bracket it.
    pub fn at_stamp(&self, stamp_ns: u64) -> Result<RobotState, Unpaired> {
        let newest = self.newest().ok_or(Unpaired::Never)?;
        if stamp_ns > newest.header.stamp_ns {
            return Err(Unpaired::NotYet);
        }
        // The first state at or after the stamp (the ring is short: a
        // backwards walk from the newest, where samples land).
        let mut b = self.len - 1;
        while b > 0 && self.at(b - 1).header.stamp_ns >= stamp_ns {
            b -= 1;
        }
        let later = self.at(b);
        if later.header.stamp_ns == stamp_ns {
            return Ok(*later);
        }
        if b == 0 {
            return Err(Unpaired::Never);
        }
        let earlier = self.at(b - 1);
        if later.header.stamp_ns - earlier.header.stamp_ns > self.max_gap_ns {
            return Err(Unpaired::Never);
        }
        Ok(between(earlier, later, stamp_ns))
    }
}

/// The state at `stamp_ns` between `a` and `b` (`a`'s stamp ≤ `stamp_ns` ≤
/// `b`'s), by the module's rule; `a` itself when their stamps are equal.
/// Replay pairs a recorded sample with the same function.
#[must_use]
pub fn between(a: &RobotState, b: &RobotState, stamp_ns: u64) -> RobotState {
    let span = b.header.stamp_ns.saturating_sub(a.header.stamp_ns);
    if span == 0 {
        return *a;
    }
    let s = (stamp_ns.saturating_sub(a.header.stamp_ns)) as f64 / span as f64;
    interpolate(a, b, s.clamp(0.0, 1.0), stamp_ns)
}

fn lerp3(a: [f64; 3], b: [f64; 3], s: f64) -> [f64; 3] {
    core::array::from_fn(|i| a[i] + s * (b[i] - a[i]))
}

fn unit(wxyz: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(wxyz[0], wxyz[1], wxyz[2], wxyz[3]))
}

/// `a` moved the fraction `s` of the way to `b`, stamped `stamp_ns`.
fn interpolate(a: &RobotState, b: &RobotState, s: f64, stamp_ns: u64) -> RobotState {
    let (qa, qb) = (
        unit(a.camera_in_world.orientation_wxyz),
        unit(b.camera_in_world.orientation_wxyz),
    );
    // The shorter arc: q and −q are the same rotation.
    let qb = if qa.coords.dot(&qb.coords) < 0.0 {
        UnitQuaternion::new_unchecked(-qb.into_inner())
    } else {
        qb
    };
    // Rotations a robot makes between two TF stamps are far from π, where
    // slerp is undefined; there the earlier orientation is kept.
    let q = qa.try_slerp(&qb, s, 1e-12).unwrap_or(qa);
    let sim_time_ns = a.header.sim_time_ns
        + ((b.header.sim_time_ns.saturating_sub(a.header.sim_time_ns)) as f64 * s) as u64;
    let mut header = a.header;
    header.stamp_ns = stamp_ns;
    header.sim_time_ns = sim_time_ns;
    RobotState {
        header,
        camera_in_world: Pose {
            orientation_wxyz: [q.w, q.i, q.j, q.k],
            position_m: lerp3(
                a.camera_in_world.position_m,
                b.camera_in_world.position_m,
                s,
            ),
        },
        twist_in_camera: Twist {
            linear_m_s: lerp3(
                a.twist_in_camera.linear_m_s,
                b.twist_in_camera.linear_m_s,
                s,
            ),
            angular_rad_s: lerp3(
                a.twist_in_camera.angular_rad_s,
                b.twist_in_camera.angular_rad_s,
                s,
            ),
        },
        applied_command_seq: a.applied_command_seq,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::Header;
    use nalgebra::Vector3;

    /// A camera moving on a helix and turning about an axis that itself
    /// nods (not a geodesic, so slerp is not exact): its pose at `t`
    /// seconds.
    fn truth(t: f64) -> (Vector3<f64>, UnitQuaternion<f64>) {
        let p = Vector3::new(0.2 * (1.5 * t).cos(), 0.2 * (1.5 * t).sin(), 0.1 * t);
        let q = UnitQuaternion::from_scaled_axis(Vector3::new(0.3, -0.5, 0.8) * t)
            * UnitQuaternion::from_scaled_axis(Vector3::new(0.4, 0.0, 0.0) * (3.0 * t).sin());
        (p, q)
    }

    fn state(seq: u64, t: f64) -> RobotState {
        let (p, q) = truth(t);
        let ns = (t * 1e9).round() as u64;
        RobotState {
            header: Header::new(seq, 1_000_000_000 + ns, ns),
            camera_in_world: Pose {
                orientation_wxyz: [q.w, q.i, q.j, q.k],
                position_m: p.into(),
            },
            ..RobotState::default()
        }
    }

    #[test]
    fn states_at_500_hz_give_the_pose_at_1_khz_samples_to_the_issue_target() {
        // TF at 500 Hz, offset by 0.3 ms from the camera's 1 kHz; the
        // helix moves at 0.3 m/s and turns at 1 rad/s, a fast robot.
        let mut ring = PoseRing::new(0.02);
        let (mut worst_mm, mut worst_deg, mut paired) = (0.0f64, 0.0f64, 0);
        let mut k = 0u64;
        for i in 0..2000u64 {
            let t_sample = i as f64 * 1e-3;
            while (k as f64) * 2e-3 + 3e-4 <= t_sample + 2e-3 {
                ring.push(&state(k + 1, k as f64 * 2e-3 + 3e-4));
                k += 1;
            }
            let stamp = 1_000_000_000 + (t_sample * 1e9).round() as u64;
            let Ok(got) = ring.at_stamp(stamp) else {
                continue;
            };
            paired += 1;
            let (p, q) = truth(t_sample);
            let dp = (Vector3::from(got.camera_in_world.position_m) - p).norm();
            let o = got.camera_in_world.orientation_wxyz;
            let dq = unit(o).angle_to(&q);
            worst_mm = worst_mm.max(dp * 1e3);
            worst_deg = worst_deg.max(dq.to_degrees());
            assert_eq!(got.header.stamp_ns, stamp);
        }
        eprintln!("{paired} of 2000 paired; worst {worst_mm:.6} mm, {worst_deg:.7}°");
        assert!(paired >= 1999, "{paired} of 2000 paired");
        assert!(
            worst_mm < 0.05 && worst_deg < 0.01,
            "worst {worst_mm:.4} mm, {worst_deg:.5}°"
        );
    }

    #[test]
    fn a_sample_beyond_the_newest_state_waits_and_one_across_a_gap_never_pairs() {
        let mut ring = PoseRing::new(0.01);
        assert_eq!(ring.at_stamp(5), Err(Unpaired::Never));
        ring.push(&state(1, 0.000));
        ring.push(&state(2, 0.004));
        let at = |t: f64| 1_000_000_000 + (t * 1e9).round() as u64;
        assert_eq!(ring.at_stamp(at(0.005)), Err(Unpaired::NotYet));
        assert!(ring.at_stamp(at(0.002)).is_ok());
        // Exactly on a state: that state.
        assert_eq!(ring.at_stamp(at(0.004)).unwrap(), state(2, 0.004));
        // Before the oldest kept: never.
        assert_eq!(ring.at_stamp(at(0.0) - 1), Err(Unpaired::Never));
        // The states stop for 50 ms and resume: between them, never.
        ring.push(&state(3, 0.054));
        assert_eq!(ring.at_stamp(at(0.030)), Err(Unpaired::Never));
        // A state that does not advance is ignored.
        assert!(!ring.push(&state(9, 0.054)));
        assert!(!ring.push(&state(9, 0.010)));
        assert_eq!(ring.newest().unwrap().header.seq, 3);
    }

    #[test]
    fn a_full_ring_keeps_the_newest_states() {
        let mut ring = PoseRing::new(0.02);
        for k in 0..(RING as u64 + 10) {
            ring.push(&state(k + 1, k as f64 * 1e-3));
        }
        let at = |t: f64| 1_000_000_000 + (t * 1e9).round() as u64;
        assert_eq!(ring.at_stamp(at(5e-3)), Err(Unpaired::Never));
        assert!(ring.at_stamp(at(10.5e-3)).is_ok());
        assert_eq!(ring.newest().unwrap().header.seq, RING as u64 + 10);
    }
}
