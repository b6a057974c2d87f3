//! The remote control wire format (architecture.md, "Beyond one machine"):
//! the keys of a cell on Zenoh, the request document the bridge's
//! `reach/{cell}/control` queryable takes, reachd's answer as a document
//! (what `reach ctl --json` prints) and the reply error document.
//!
//! A request is `{"kind": "status" | "arm" | "teach" | "disarm", "goal":
//! {...}?}` (the goal only for arm: `distance_m`, `tau`, `features` [θ, ρ
//! per sheet]; absent: the goal the daemon holds). A request that reached
//! reachd is answered with [`Response`]; one that did not (remote control
//! disabled, no daemon, a bad request) with a reply error [`Failure`]
//! `{"error": "...", "exit": 1 | 2 | 3}`, the exit code `reach ctl` gives.

use ipc_types::{ControlKind, ControlRequest, ControlResponse, Goal, LAYOUT_VERSION, MAX_FEATURES};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::Value;

/// The key of a cell's control queryable.
#[must_use]
pub fn control_key(cell: &str) -> String {
    format!("reach/{cell}/control")
}

/// The key of one of a cell's telemetry streams.
#[must_use]
pub fn telemetry_key(cell: &str, stream: &str) -> String {
    format!("reach/{cell}/{stream}")
}

/// What a request asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    /// The daemon's status and goal.
    Status,
    /// Arm with a goal (or the one the daemon holds).
    Arm,
    /// Take the current features as the goal.
    Teach,
    /// Stop servoing.
    Disarm,
    /// Move the camera to a pose (`reach calibrate`; shown in records,
    /// not taken from the wire).
    #[serde(rename = "move_to")]
    MoveTo,
}

impl Kind {
    const NAMES: &str = "status, arm, teach or disarm";

    fn of(kind: ControlKind) -> Self {
        match kind {
            ControlKind::Arm => Self::Arm,
            ControlKind::Disarm => Self::Disarm,
            ControlKind::Teach => Self::Teach,
            ControlKind::GetStatus => Self::Status,
            ControlKind::MoveTo => Self::MoveTo,
        }
    }

    const fn control(self) -> ControlKind {
        match self {
            Self::Status => ControlKind::GetStatus,
            Self::Arm => ControlKind::Arm,
            Self::Teach => ControlKind::Teach,
            Self::Disarm => ControlKind::Disarm,
            Self::MoveTo => ControlKind::MoveTo,
        }
    }
}

/// A goal on the wire.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct GoalDoc {
    /// Goal face distance r*, m.
    pub distance_m: f64,
    /// τ*.
    pub tau: f64,
    /// (θ*, ρ*) per sheet.
    pub features: Vec<f64>,
}

impl From<&Goal> for GoalDoc {
    fn from(g: &Goal) -> Self {
        let n = (2 * g.sheet_count as usize).min(MAX_FEATURES);
        Self {
            distance_m: g.distance_m,
            tau: g.tau,
            features: g.features[..n].to_vec(),
        }
    }
}

impl GoalDoc {
    /// The goal, when its features are θ, ρ pairs for at most
    /// [`ipc_types::MAX_SHEETS`] sheets.
    ///
    /// # Errors
    /// What is wrong with the features.
    pub fn to_goal(&self) -> Result<Goal, RequestError> {
        let n = self.features.len();
        if n == 0 || !n.is_multiple_of(2) || n > MAX_FEATURES {
            return Err(RequestError::Features(n));
        }
        let mut g = Goal {
            distance_m: self.distance_m,
            tau: self.tau,
            sheet_count: (n / 2) as u32,
            ..Goal::default()
        };
        g.features[..n].copy_from_slice(&self.features);
        Ok(g)
    }
}

/// A control request on the wire.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Request {
    /// What is asked.
    pub kind: Kind,
    /// Arm only: the goal (absent or null: the goal the daemon holds).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal: Option<GoalDoc>,
}

/// Why a request document cannot be a control request.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RequestError {
    /// Not a request document (missing or ill-typed fields, an unknown kind).
    #[error("{0}")]
    Malformed(String),
    /// A goal on a request other than arm.
    #[error("only arm takes a goal")]
    GoalWithoutArm,
    /// Features that are not θ, ρ pairs of at most the sheets a head has.
    #[error("goal.features: {0} values; give θ, ρ for each sheet (at most {MAX_FEATURES})")]
    Features(usize),
    /// A kind only a local client may send (move_to: robot motion by pose).
    #[error("{0} is not taken from the wire")]
    LocalOnly(&'static str),
}

/// The control request `kind` with `goal` (for arm: `None` is the goal the
/// daemon holds).
#[must_use]
pub fn control_request(kind: ControlKind, goal: Option<Goal>) -> ControlRequest {
    ControlRequest {
        layout_version: LAYOUT_VERSION,
        kind: kind as u32,
        use_current_goal: u32::from(goal.is_none()),
        reserved: 0,
        goal: goal.unwrap_or_default(),
    }
}

impl Request {
    /// The document of a control request.
    #[must_use]
    pub fn of(request: &ControlRequest) -> Self {
        let kind = ControlKind::from_u32(request.kind).map_or(Kind::Status, Kind::of);
        let goal = (kind == Kind::Arm && request.use_current_goal == 0)
            .then(|| GoalDoc::from(&request.goal));
        Self { kind, goal }
    }

    /// The control request this document asks for. Range checks are the
    /// daemon's (it refuses a goal out of range).
    ///
    /// # Errors
    /// A goal on another kind than arm, or features that are not pairs.
    pub fn to_request(&self) -> Result<ControlRequest, RequestError> {
        match (&self.goal, self.kind) {
            (_, Kind::MoveTo) => Err(RequestError::LocalOnly("move_to")),
            (None, kind) => Ok(control_request(kind.control(), None)),
            (Some(g), Kind::Arm) => Ok(control_request(ControlKind::Arm, Some(g.to_goal()?))),
            (Some(_), _) => Err(RequestError::GoalWithoutArm),
        }
    }
}

/// A request as the bridge's queryable takes it.
#[must_use]
pub fn request_json(request: &ControlRequest) -> Value {
    serde_json::to_value(Request::of(request)).unwrap_or(Value::Null)
}

/// The request a JSON document asks for; the error says what is wrong.
///
/// # Errors
/// [`RequestError`] naming the field.
pub fn request_from_json(v: &Value) -> Result<ControlRequest, RequestError> {
    if v.get("kind").and_then(Value::as_str).is_none() {
        return Err(RequestError::Malformed(format!(
            "the request needs a string `kind`: {}",
            Kind::NAMES
        )));
    }
    let doc: Request = serde_json::from_value(v.clone()).map_err(|e| {
        let text = e.to_string();
        RequestError::Malformed(if text.starts_with("unknown variant") {
            format!("unknown kind ({text}): {}", Kind::NAMES)
        } else {
            text
        })
    })?;
    doc.to_request()
}

/// The status part of an answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ResponseStatus {
    /// Sim time of the latest status, s.
    pub sim_time_s: f64,
    /// Measured τ.
    pub tau: Option<f64>,
    /// Estimated face distance, m.
    pub distance_m: Option<f64>,
    /// Measured (θ, ρ) per sheet.
    pub features: Vec<Option<f64>>,
    /// The counters an operator reads.
    pub counters: ResponseCounters,
}

/// The counters of an answer.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct ResponseCounters {
    /// Loop iterations.
    pub ticks: u64,
    /// Transitions into Halted.
    pub halts: u64,
    /// All rejected stripe samples.
    pub rejected_samples: u64,
    /// Ticks woken later than the period.
    pub deadline_misses: u64,
}

/// reachd's answer as a document (`reach ctl --json`, the demo's log, the
/// bridge's reply).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Response {
    /// The request was applied.
    pub accepted: bool,
    /// Why not (null when accepted).
    pub refusal: Option<String>,
    /// Armed after the request.
    pub armed: bool,
    /// The daemon's state by name.
    pub state: String,
    /// The goal the daemon holds after the request.
    pub goal: GoalDoc,
    /// The latest status.
    pub status: ResponseStatus,
}

impl From<&ControlResponse> for Response {
    fn from(r: &ControlResponse) -> Self {
        let s = &r.status;
        let m = (2 * s.sheet_count as usize).min(s.features.len());
        let finite = |x: f64| x.is_finite().then_some(x);
        Self {
            accepted: r.accepted == 1,
            refusal: (r.accepted != 1).then(|| ipc_types::refusal::text(r.refusal).to_string()),
            armed: r.armed == 1,
            state: ipc_types::ServoState::from_u32(s.state).name().to_string(),
            goal: GoalDoc::from(&r.goal),
            status: ResponseStatus {
                sim_time_s: s.header.sim_time_ns as f64 * 1e-9,
                tau: finite(s.tau),
                distance_m: finite(s.distance_m),
                features: s.features[..m].iter().copied().map(finite).collect(),
                counters: ResponseCounters {
                    ticks: s.counters.ticks,
                    halts: s.counters.halts,
                    rejected_samples: s.counters.rejected_samples(),
                    deadline_misses: s.counters.deadline_misses,
                },
            },
        }
    }
}

/// A response as JSON.
#[must_use]
pub fn response_json(r: &ControlResponse) -> Value {
    serde_json::to_value(Response::from(r)).unwrap_or(Value::Null)
}

/// The goal an answer's JSON carries.
#[must_use]
pub fn goal_from_answer(v: &Value) -> Option<Goal> {
    let doc: GoalDoc = serde_json::from_value(v.get("goal")?.clone()).ok()?;
    let mut goal = Goal {
        distance_m: doc.distance_m,
        tau: doc.tau,
        sheet_count: (doc.features.len() / 2) as u32,
        ..Goal::default()
    };
    let n = doc.features.len().min(MAX_FEATURES);
    goal.features[..n].copy_from_slice(&doc.features[..n]);
    Some(goal)
}

/// A reply error: why a request got no answer from the daemon.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct Failure {
    /// What happened.
    pub error: String,
    /// The exit code `reach ctl` gives: 1 refused, 2 bad request, 3 no
    /// daemon, bridge or answer.
    pub exit: u8,
}

/// A reply error document: `{"error": message, "exit": code}`.
#[must_use]
pub fn failure_json(exit: u8, message: &str) -> Value {
    serde_json::to_value(Failure {
        error: message.to_string(),
        exit,
    })
    .unwrap_or(Value::Null)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn a_request_survives_its_json() {
        let mut g = Goal {
            distance_m: 0.25,
            tau: 1.0,
            sheet_count: 2,
            ..Goal::default()
        };
        g.features[..4].copy_from_slice(&[0.1, 2.0, -0.3, 4.5]);
        for r in [
            control_request(ControlKind::Arm, Some(g)),
            control_request(ControlKind::Arm, None),
            control_request(ControlKind::Disarm, None),
            control_request(ControlKind::Teach, None),
            control_request(ControlKind::GetStatus, None),
        ] {
            let back = request_from_json(&request_json(&r)).unwrap();
            assert_eq!(back.kind, r.kind);
            assert_eq!(back.use_current_goal, r.use_current_goal);
            assert_eq!(back.goal, r.goal);
        }
    }

    #[test]
    fn the_documented_request_is_read() {
        // architecture.md's example, typed by hand.
        let r = request_from_json(&json!({
            "kind": "arm",
            "goal": {"distance_m": 0.3, "tau": 1.0, "features": [0.5, 12.0]}
        }))
        .unwrap();
        assert_eq!(r.kind, ControlKind::Arm as u32);
        assert_eq!(r.use_current_goal, 0);
        assert_eq!(
            (r.goal.distance_m, r.goal.sheet_count, r.goal.features[1]),
            (0.3, 1, 12.0)
        );
        let r = request_from_json(&json!({"kind": "status", "goal": null})).unwrap();
        assert_eq!(r.kind, ControlKind::GetStatus as u32);
    }

    #[test]
    fn bad_requests_say_what_is_wrong() {
        for (doc, says) in [
            (json!({}), "kind"),
            (json!({"kind": 3}), "kind"),
            (json!({"kind": "fly"}), "unknown kind"),
            (
                json!({"kind": "disarm", "goal": {"distance_m": 1, "tau": 1, "features": [1, 2]}}),
                "only arm",
            ),
            (
                json!({"kind": "arm", "goal": {"distance_m": 1, "tau": 1, "features": [1]}}),
                "features",
            ),
            (
                json!({"kind": "arm", "goal": {"tau": 1, "features": [1, 2]}}),
                "distance_m",
            ),
            (
                json!({"kind": "arm", "goal": {"distance_m": 1, "tau": 1, "features": ["x", 2]}}),
                "invalid type",
            ),
            (json!({"kind": "arm", "speed": 2}), "speed"),
            // Robot motion by pose is for a local client only.
            (json!({"kind": "move_to"}), "not taken from the wire"),
            (
                json!({"kind": "move_to", "goal": {"distance_m": 0, "tau": 0, "features": [0, 0, 0, 0]}}),
                "not taken from the wire",
            ),
        ] {
            let e = request_from_json(&doc).unwrap_err().to_string();
            assert!(e.contains(says), "{doc}: {e}");
        }
    }

    #[test]
    fn an_answer_reads_as_documented() {
        let mut r = ControlResponse {
            accepted: 0,
            refusal: 1,
            ..ControlResponse::default()
        };
        r.goal.sheet_count = 1;
        r.goal.distance_m = 0.4;
        r.goal.features[..2].copy_from_slice(&[0.1, 9.0]);
        r.status.sheet_count = 1;
        r.status.tau = f64::NAN;
        r.status.counters.halts = 3;
        let v = response_json(&r);
        assert_eq!(v["accepted"], false);
        assert_eq!(v["refusal"], ipc_types::refusal::text(1));
        assert_eq!(v["status"]["tau"], Value::Null);
        assert_eq!(v["status"]["counters"]["halts"], 3);
        assert_eq!(v["goal"]["features"], json!([0.1, 9.0]));
        let g = goal_from_answer(&v).unwrap();
        assert_eq!((g.distance_m, g.sheet_count, g.features[1]), (0.4, 1, 9.0));
        r.accepted = 1;
        assert_eq!(response_json(&r)["refusal"], Value::Null);
    }

    #[test]
    fn a_failure_is_error_and_exit() {
        assert_eq!(
            failure_json(3, "no daemon"),
            json!({"error": "no daemon", "exit": 3})
        );
    }
}
