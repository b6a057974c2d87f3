//! Reaching a cell from elsewhere over Zenoh (architecture.md, "Beyond one
//! machine"): one query to a cell's `reach/{cell}/control` and its answer.
//! The documents (request, answer, reply error), the keys and the session
//! settings are reach-wire's; they are re-exported here for the launcher's
//! users.

pub use reach_wire::control::{
    control_key, failure_json, goal_from_answer, request_from_json, request_json, telemetry_key,
};
pub use reach_wire::zenoh::{AuthSettings, ZenohError, ZenohSettings};
use serde_json::Value;
use std::time::Duration;
use zenoh::Wait;

/// Why a remote request got no answer from the daemon.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RemoteFailure {
    /// The exit code `reach ctl` gives: 1 refused, 2 bad request, 3 no
    /// daemon, bridge or answer.
    pub exit: u8,
    /// What happened.
    pub message: String,
}

/// Sends `request` to the cell's control queryable and waits up to
/// `timeout` for the answer: reachd's answer as JSON, or why there is none.
pub fn query(
    session: &zenoh::Session,
    cell: &str,
    request: &Value,
    timeout: Duration,
) -> Result<Value, RemoteFailure> {
    let key = control_key(cell);
    let no_answer = |what: String| RemoteFailure {
        exit: 3,
        message: what,
    };
    let replies = session
        .get(&key)
        .payload(request.to_string())
        .timeout(timeout)
        .wait()
        .map_err(|e| no_answer(format!("query {key}: {e}")))?;
    let Ok(reply) = replies.recv() else {
        return Err(no_answer(format!(
            "no bridge answered on `{key}` within {timeout:?}: is reach-bridge running for cell `{cell}`, and is the endpoint right?"
        )));
    };
    match reply.result() {
        Ok(sample) => {
            let bytes = sample.payload().to_bytes();
            serde_json::from_slice(&bytes)
                .map_err(|e| no_answer(format!("the bridge's answer is not JSON: {e}")))
        }
        Err(err) => {
            let bytes = err.payload().to_bytes();
            Err(
                match serde_json::from_slice::<reach_wire::control::Failure>(&bytes) {
                    Ok(f) => RemoteFailure {
                        exit: f.exit,
                        message: f.error,
                    },
                    Err(_) => RemoteFailure {
                        exit: 3,
                        message: String::from_utf8_lossy(&bytes).into_owned(),
                    },
                },
            )
        }
    }
}
