//! The operator's side of `{ns}/control` (architecture.md, "Services"):
//! one request, one answer. `reach ctl`, `reach demo` and reach-bridge use
//! it, so every operator arms the daemon the same way.

use crate::ipc::{IpcError, control_service, node};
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
    #[error(transparent)]
    Ipc(#[from] IpcError),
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
    /// [`ControlError::NoDaemon`] when nothing serves the namespace; the
    /// iceoryx2 failure otherwise (a foreign layout, a service in use).
    pub fn connect(namespace: &str) -> Result<Self, ControlError> {
        let node = node("reach-ctl")?;
        let service = control_service(&node, namespace, false).map_err(|e| match e {
            IpcError::DoesNotExist { .. } => ControlError::NoDaemon(namespace.to_string()),
            other => ControlError::Ipc(other),
        })?;
        let client = service
            .client_builder()
            .create()
            .map_err(|e| IpcError::new("control client", e))?;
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
            .map_err(|e| IpcError::new("send a control request", e))?;
        let start = Instant::now();
        loop {
            match pending.receive() {
                Ok(Some(r)) => return Ok(*r.payload()),
                Ok(None) => {}
                Err(e) => return Err(IpcError::new("receive a control response", e).into()),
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
