//! `/reach/status`: reachd's status as `diagnostic_msgs/DiagnosticStatus`,
//! which `ros2 topic echo` shows on any ROS 2 install.
//!
//! - `level`: OK; WARN when Halted, NotIdentifiable or Unreachable; ERROR on Fault;
//!   STALE when reachd has published no status for a second (or none yet).
//! - `name`: the node's fully qualified name; `hardware_id`: the iceoryx2
//!   namespace; `message`: reachd's state name.
//! - `values`: `state`, `tau`, `tau_goal`, `features` and `features_goal`
//!   (θ, ρ per sheet, comma-separated), `distance_m`, `twist_in_camera`
//!   (v then ω), reachd's `ticks`, `halts`, `rejected_samples`,
//!   `deadline_misses`; the face's motion (docs/moving.md):
//!   `face_motion_settled` (0/1), `face_normal_velocity_m_s`,
//!   `face_angular_velocity_rad_s` (world frame), `face_sliding_observable`
//!   (bit per sheet), `face_sliding_rate_m_s` and `face_centre_offset_m`
//!   (per sheet), `feedforward_in_camera` (v then ω), `centring_v_m_s`,
//!   `face_motion_rejected`, `face_motion_resets`, `unreachable_steps`;
//!   then every reach-ros counter ([`Counters::NAMES`]).

use crate::counters::Counters;
use crate::msg::{DiagnosticStatus, KeyValue, level};
use ipc_types::{FaceMotionStatus, ServoState, ServoStatus};

fn list(values: &[f64]) -> String {
    values
        .iter()
        .map(|v| format!("{v}"))
        .collect::<Vec<_>>()
        .join(",")
}

/// The face's motion as reachd estimated it (docs/moving.md, "Status"),
/// per sheet where a value is one per sheet.
fn face_motion(kv: &mut impl FnMut(&str, String), m: &FaceMotionStatus, sheets: usize) {
    kv("face_motion_settled", m.settled.to_string());
    kv(
        "face_normal_velocity_m_s",
        format!("{}", m.normal_velocity_m_s),
    );
    kv(
        "face_angular_velocity_rad_s",
        list(&m.angular_velocity_rad_s),
    );
    kv("face_spin_rad_s", format!("{}", m.spin_rad_s));
    kv("face_sliding_observable", m.sliding_observable.to_string());
    kv("face_sliding_rate_m_s", list(&m.sliding_rate_m_s[..sheets]));
    kv("face_centre_offset_m", list(&m.centre_offset_m[..sheets]));
    let mut ff = [0.0; 6];
    ff[..3].copy_from_slice(&m.feedforward_v_m_s);
    ff[3..].copy_from_slice(&m.feedforward_w_rad_s);
    kv("feedforward_in_camera", list(&ff));
    kv("centring_v_m_s", list(&m.centring_v_m_s));
    kv("face_motion_rejected", m.rejected.to_string());
    kv("face_motion_resets", m.resets.to_string());
    kv("unreachable_steps", m.unreachable_steps.to_string());
}

/// The status message from reachd's latest status (`None`: none, or too old).
#[must_use]
pub fn diagnostic(
    node: &str,
    namespace: &str,
    status: Option<&ServoStatus>,
    counters: &Counters,
) -> DiagnosticStatus {
    let mut values = Vec::new();
    let mut kv = |key: &str, value: String| {
        values.push(KeyValue {
            key: key.to_string(),
            value,
        });
    };
    let (lvl, message) = match status {
        None => (level::STALE, "no status from reachd".to_string()),
        Some(s) => {
            let state = ServoState::from_u32(s.state);
            let n = 2 * (s.sheet_count as usize).min(ipc_types::MAX_SHEETS);
            kv("state", state.name().to_string());
            kv("tau", format!("{}", s.tau));
            kv("tau_goal", format!("{}", s.tau_goal));
            kv("features", list(&s.features[..n]));
            kv("features_goal", list(&s.features_goal[..n]));
            kv("distance_m", format!("{}", s.distance_m));
            kv("twist_in_camera", list(&s.twist_in_camera.to_array()));
            kv("ticks", s.counters.ticks.to_string());
            kv("halts", s.counters.halts.to_string());
            kv(
                "rejected_samples",
                s.counters.rejected_samples().to_string(),
            );
            kv("deadline_misses", s.counters.deadline_misses.to_string());
            face_motion(&mut kv, &s.face_motion, n / 2);
            let lvl = match state {
                ServoState::Fault => level::ERROR,
                ServoState::Halted | ServoState::NotIdentifiable | ServoState::Unreachable => {
                    level::WARN
                }
                _ => level::OK,
            };
            (lvl, state.name().to_string())
        }
    };
    for (name, n) in counters.snapshot() {
        kv(name, n.to_string());
    }
    DiagnosticStatus {
        level: lvl,
        name: node.to_string(),
        message,
        hardware_id: namespace.to_string(),
        values,
    }
}
