//! `/reach/status`: reachd's status as `diagnostic_msgs/DiagnosticStatus`,
//! which `ros2 topic echo` shows on any ROS 2 install.
//!
//! - `level`: OK; WARN when Halted or NotIdentifiable; ERROR on Fault;
//!   STALE when reachd has published no status for a second (or none yet).
//! - `name`: the node's fully qualified name; `hardware_id`: the iceoryx2
//!   namespace; `message`: reachd's state name.
//! - `values`: `state`, `tau`, `tau_goal`, `features` and `features_goal`
//!   (θ, ρ per sheet, comma-separated), `distance_m`, `twist_in_camera`
//!   (v then ω), reachd's `ticks`, `halts`, `rejected_samples`,
//!   `deadline_misses`, then every reach-ros counter ([`Counters::NAMES`]).

use crate::counters::Counters;
use crate::msg::{DiagnosticStatus, KeyValue, level};
use ipc_types::{ServoState, ServoStatus};

fn list(values: &[f64]) -> String {
    values
        .iter()
        .map(|v| format!("{v}"))
        .collect::<Vec<_>>()
        .join(",")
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
