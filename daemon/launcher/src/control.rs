//! The operator's side of `{ns}/control` (architecture.md, "Services"):
//! one request, one answer. `reach ctl` and `reach demo` use it, so the
//! demo arms the daemon exactly as an operator does.

use iceoryx2::prelude::*;
use ipc_types::{ControlKind, ControlRequest, ControlResponse, Goal, LAYOUT_VERSION};
use std::time::{Duration, Instant};

/// Why a request got no answer.
#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    /// No reachd serves the namespace.
    #[error("no reachd on namespace `{0}` (no `{0}/control` service): is it running?")]
    NoDaemon(String),
    /// The daemon did not answer in time.
    #[error("reachd on namespace `{namespace}` did not answer within {timeout:?}")]
    NoAnswer {
        /// The namespace.
        namespace: String,
        /// How long we waited.
        timeout: Duration,
    },
    /// Any other iceoryx2 failure.
    #[error("iceoryx2: {0}")]
    Ipc(String),
}

/// A client of `{ns}/control`.
pub struct ControlClient {
    namespace: String,
    // The client port borrows nothing from the node, but the node must live
    // as long as the port.
    client: iceoryx2::port::client::Client<ipc::Service, ControlRequest, (), ControlResponse, ()>,
    _node: Node<ipc::Service>,
}

impl std::fmt::Debug for ControlClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ControlClient")
            .field("namespace", &self.namespace)
            .finish_non_exhaustive()
    }
}

impl ControlClient {
    /// Connects to the daemon on `namespace`.
    ///
    /// # Errors
    /// [`ControlError::NoDaemon`] when nothing serves the namespace.
    pub fn connect(namespace: &str) -> Result<Self, ControlError> {
        let node =
            reach_rt::ipc::node("reach-ctl").map_err(|e| ControlError::Ipc(e.to_string()))?;
        let service = reach_rt::ipc::control_service(&node, namespace, false)
            .map_err(|_| ControlError::NoDaemon(namespace.to_string()))?;
        let client = service
            .client_builder()
            .create()
            .map_err(|e| ControlError::Ipc(format!("control client: {e:?}")))?;
        Ok(Self {
            namespace: namespace.to_string(),
            client,
            _node: node,
        })
    }

    /// Sends `request` and waits up to `timeout` for its answer.
    ///
    /// # Errors
    /// When the daemon cannot be reached or does not answer.
    pub fn request(
        &self,
        request: &ControlRequest,
        timeout: Duration,
    ) -> Result<ControlResponse, ControlError> {
        let pending = self
            .client
            .send_copy(*request)
            .map_err(|e| ControlError::Ipc(format!("send: {e:?}")))?;
        let start = Instant::now();
        loop {
            match pending.receive() {
                Ok(Some(r)) => return Ok(*r.payload()),
                Ok(None) => {}
                Err(e) => return Err(ControlError::Ipc(format!("receive: {e:?}"))),
            }
            if start.elapsed() >= timeout {
                return Err(ControlError::NoAnswer {
                    namespace: self.namespace.clone(),
                    timeout,
                });
            }
            std::thread::sleep(Duration::from_micros(500));
        }
    }

    /// A request of `kind` with no goal.
    #[must_use]
    pub fn simple(kind: ControlKind) -> ControlRequest {
        ControlRequest {
            layout_version: LAYOUT_VERSION,
            kind: kind as u32,
            use_current_goal: 1,
            reserved: 0,
            goal: Goal::default(),
        }
    }

    /// Arm with `goal` (`None`: the goal the daemon holds).
    #[must_use]
    pub fn arm(goal: Option<Goal>) -> ControlRequest {
        ControlRequest {
            use_current_goal: u32::from(goal.is_none()),
            goal: goal.unwrap_or_default(),
            ..Self::simple(ControlKind::Arm)
        }
    }
}

/// A response as JSON (`reach ctl --json`, the demo's log).
#[must_use]
pub fn response_json(r: &ControlResponse) -> serde_json::Value {
    let n = 2 * r.goal.sheet_count as usize;
    let s = &r.status;
    let m = 2 * s.sheet_count as usize;
    serde_json::json!({
        "accepted": r.accepted == 1,
        "refusal": if r.accepted == 1 { serde_json::Value::Null } else {
            serde_json::Value::String(ipc_types::refusal::text(r.refusal).into())
        },
        "armed": r.armed == 1,
        "state": ipc_types::ServoState::from_u32(s.state).name(),
        "goal": {
            "distance_m": r.goal.distance_m,
            "tau": r.goal.tau,
            "features": r.goal.features[..n.min(r.goal.features.len())],
        },
        "status": {
            "sim_time_s": s.header.sim_time_ns as f64 * 1e-9,
            "tau": s.tau,
            "distance_m": s.distance_m,
            "features": s.features[..m.min(s.features.len())],
            "counters": {
                "ticks": s.counters.ticks,
                "halts": s.counters.halts,
                "rejected_samples": s.counters.rejected_samples(),
                "deadline_misses": s.counters.deadline_misses,
            },
        },
    })
}
