//! Reaching a cell from elsewhere over Zenoh (architecture.md, "Beyond one
//! machine"): the session settings reach-bridge and `reach ctl --remote`
//! share, the control request as the JSON document the bridge's
//! `reach/{cell}/control` queryable takes, and one query with its answer.
//!
//! Wire format of `reach/{cell}/control`: the query's payload is
//! `{"kind": "status" | "arm" | "teach" | "disarm", "goal": {...}?}` (the goal
//! only for arm: `distance_m`, `tau`, `features` [θ, ρ per sheet]; absent:
//! the goal the daemon holds). A request that reached reachd is answered with
//! reachd's answer as `reach ctl --json` prints it; one that did not (remote
//! control disabled, no daemon, a bad request) with a reply error
//! `{"error": "...", "exit": 1 | 2 | 3}`, the exit code `reach ctl` gives.

use crate::control::ControlClient;
use ipc_types::{ControlKind, ControlRequest, Goal, MAX_FEATURES};
use serde_json::{Value, json};
use std::path::PathBuf;
use std::time::Duration;
use zenoh::Wait;

/// How a process joins the Zenoh network (`[zenoh]` of bridge.toml).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ZenohSettings {
    /// `peer`, `client` or `router`.
    pub mode: String,
    /// Endpoints to listen on, e.g. `tcp/0.0.0.0:7447`.
    pub listen: Vec<String>,
    /// Endpoints to connect to, e.g. `tcp/10.0.0.2:7447`.
    pub connect: Vec<String>,
    /// Multicast scouting (finding peers on the LAN by themselves).
    pub multicast_scouting: bool,
    /// A full Zenoh JSON5 config read first (TLS certificates and anything
    /// else of Zenoh's); the keys here override it. Empty: none.
    pub config_file: PathBuf,
    /// Zenoh's user/password authentication.
    pub auth: AuthSettings,
}

impl Default for ZenohSettings {
    fn default() -> Self {
        Self {
            mode: "peer".into(),
            listen: Vec::new(),
            connect: Vec::new(),
            multicast_scouting: false,
            config_file: PathBuf::new(),
            auth: AuthSettings::default(),
        }
    }
}

/// `[zenoh.auth]`: Zenoh's user/password authentication. Both ends of a
/// link must agree: a listener with a dictionary refuses peers that do not
/// present one of its pairs.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AuthSettings {
    /// The user this process presents. Empty: none.
    pub user: String,
    /// A file holding this process's password (one line; keep it 0600).
    pub password_file: PathBuf,
    /// `user:password` lines this process accepts from others. Empty: none.
    pub dictionary_file: PathBuf,
}

impl ZenohSettings {
    /// Checks the values; the error names the key under `prefix`.
    pub fn validate(&self, prefix: &str) -> Result<(), reach_config::ConfigError> {
        use reach_config::ConfigError;
        if !matches!(self.mode.as_str(), "peer" | "client" | "router") {
            return Err(ConfigError::new(
                format!("{prefix}.mode"),
                format!("`{}` is not one of: peer, client, router", self.mode),
            ));
        }
        for (key, list) in [("listen", &self.listen), ("connect", &self.connect)] {
            for e in list {
                if e.parse::<zenoh::config::EndPoint>().is_err() {
                    return Err(ConfigError::new(
                        format!("{prefix}.{key}"),
                        format!("`{e}` is not a Zenoh endpoint (e.g. tcp/127.0.0.1:7447)"),
                    ));
                }
            }
        }
        if self.mode == "client" && self.connect.is_empty() {
            return Err(ConfigError::new(
                format!("{prefix}.connect"),
                "a client must connect to at least one endpoint",
            ));
        }
        for (key, path) in [
            ("config_file", &self.config_file),
            ("auth.password_file", &self.auth.password_file),
            ("auth.dictionary_file", &self.auth.dictionary_file),
        ] {
            if !path.as_os_str().is_empty() && !path.is_file() {
                return Err(ConfigError::new(
                    format!("{prefix}.{key}"),
                    format!("`{}` is not a readable file", path.display()),
                ));
            }
        }
        if self.auth.user.is_empty() != self.auth.password_file.as_os_str().is_empty() {
            return Err(ConfigError::new(
                format!("{prefix}.auth.user"),
                "user and password_file go together: give both or neither",
            ));
        }
        Ok(())
    }

    /// The Zenoh config these settings describe.
    pub fn zenoh_config(&self) -> Result<zenoh::Config, String> {
        let mut c = if self.config_file.as_os_str().is_empty() {
            zenoh::Config::default()
        } else {
            zenoh::Config::from_file(&self.config_file)
                .map_err(|e| format!("zenoh config {}: {e}", self.config_file.display()))?
        };
        let mut set = |key: &str, value: String| {
            c.insert_json5(key, &value)
                .map_err(|e| format!("zenoh config {key}: {e}"))
        };
        set("mode", json!(self.mode).to_string())?;
        set(
            "scouting/multicast/enabled",
            json!(self.multicast_scouting).to_string(),
        )?;
        // Without endpoints of its own a peer would listen on a random port
        // of every interface; reach never opens a port it was not told to.
        set("listen/endpoints", json!(self.listen).to_string())?;
        set("connect/endpoints", json!(self.connect).to_string())?;
        if !self.auth.user.is_empty() {
            let password = std::fs::read_to_string(&self.auth.password_file)
                .map_err(|e| format!("{}: {e}", self.auth.password_file.display()))?;
            set(
                "transport/auth/usrpwd/user",
                json!(self.auth.user).to_string(),
            )?;
            set(
                "transport/auth/usrpwd/password",
                json!(password.trim_end()).to_string(),
            )?;
        }
        if !self.auth.dictionary_file.as_os_str().is_empty() {
            set(
                "transport/auth/usrpwd/dictionary_file",
                json!(self.auth.dictionary_file).to_string(),
            )?;
        }
        Ok(c)
    }

    /// Opens a Zenoh session with these settings.
    pub fn open(&self) -> Result<zenoh::Session, String> {
        zenoh::open(self.zenoh_config()?)
            .wait()
            .map_err(|e| format!("zenoh session: {e}"))
    }
}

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

/// A request as the bridge's queryable takes it.
#[must_use]
pub fn request_json(request: &ControlRequest) -> Value {
    let kind = match ControlKind::from_u32(request.kind) {
        Some(ControlKind::Arm) => "arm",
        Some(ControlKind::Disarm) => "disarm",
        Some(ControlKind::Teach) => "teach",
        Some(ControlKind::GetStatus) | None => "status",
    };
    let mut v = json!({ "kind": kind });
    if kind == "arm" && request.use_current_goal == 0 {
        let g = &request.goal;
        let n = (2 * g.sheet_count as usize).min(MAX_FEATURES);
        v["goal"] = json!({
            "distance_m": g.distance_m,
            "tau": g.tau,
            "features": &g.features[..n],
        });
    }
    v
}

/// The request a JSON document asks for; the error says what is wrong.
pub fn request_from_json(v: &Value) -> Result<ControlRequest, String> {
    let kind = v
        .get("kind")
        .and_then(Value::as_str)
        .ok_or("the request needs a string `kind`: status, arm, teach or disarm")?;
    let kind = match kind {
        "status" => ControlKind::GetStatus,
        "arm" => ControlKind::Arm,
        "teach" => ControlKind::Teach,
        "disarm" => ControlKind::Disarm,
        other => {
            return Err(format!(
                "unknown kind `{other}`: status, arm, teach or disarm"
            ));
        }
    };
    let Some(goal) = v.get("goal").filter(|g| !g.is_null()) else {
        return Ok(if kind == ControlKind::Arm {
            ControlClient::arm(None)
        } else {
            ControlClient::simple(kind)
        });
    };
    if kind != ControlKind::Arm {
        return Err("only arm takes a goal".into());
    }
    let number = |key: &str| {
        goal.get(key)
            .and_then(Value::as_f64)
            .ok_or_else(|| format!("goal.{key} must be a number"))
    };
    let features: Vec<f64> = goal
        .get("features")
        .and_then(Value::as_array)
        .ok_or("goal.features must be an array of θ, ρ per sheet")?
        .iter()
        .map(|x| {
            x.as_f64()
                .ok_or("goal.features holds a value that is not a number")
        })
        .collect::<Result<_, _>>()?;
    if features.is_empty() || !features.len().is_multiple_of(2) || features.len() > MAX_FEATURES {
        return Err(format!(
            "goal.features: {} values; give θ, ρ for each sheet (at most {MAX_FEATURES})",
            features.len()
        ));
    }
    let mut g = Goal {
        distance_m: number("distance_m")?,
        tau: number("tau")?,
        sheet_count: (features.len() / 2) as u32,
        ..Goal::default()
    };
    g.features[..features.len()].copy_from_slice(&features);
    // Range checks are the daemon's (it refuses a goal out of range).
    Ok(ControlClient::arm(Some(g)))
}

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
            let v: Value = serde_json::from_slice(&bytes).unwrap_or(Value::Null);
            Err(RemoteFailure {
                exit: v
                    .get("exit")
                    .and_then(Value::as_u64)
                    .and_then(|x| u8::try_from(x).ok())
                    .unwrap_or(3),
                message: v.get("error").and_then(Value::as_str).map_or_else(
                    || String::from_utf8_lossy(&bytes).into_owned(),
                    str::to_owned,
                ),
            })
        }
    }
}

/// A reply error document: `{"error": message, "exit": code}`.
#[must_use]
pub fn failure_json(exit: u8, message: &str) -> Value {
    json!({ "error": message, "exit": exit })
}

/// The goal an answer's JSON carries (as `response_json` writes it).
pub fn goal_from_answer(v: &Value) -> Option<Goal> {
    let g = v.get("goal")?;
    let features: Vec<f64> = g
        .get("features")?
        .as_array()?
        .iter()
        .filter_map(Value::as_f64)
        .collect();
    let mut goal = Goal {
        distance_m: g.get("distance_m")?.as_f64()?,
        tau: g.get("tau")?.as_f64()?,
        sheet_count: (features.len() / 2) as u32,
        ..Goal::default()
    };
    let n = features.len().min(MAX_FEATURES);
    goal.features[..n].copy_from_slice(&features[..n]);
    Some(goal)
}

#[cfg(test)]
mod tests {
    use super::*;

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
            ControlClient::arm(Some(g)),
            ControlClient::arm(None),
            ControlClient::simple(ControlKind::Disarm),
            ControlClient::simple(ControlKind::Teach),
            ControlClient::simple(ControlKind::GetStatus),
        ] {
            let back = request_from_json(&request_json(&r)).unwrap();
            assert_eq!(back.kind, r.kind);
            assert_eq!(back.use_current_goal, r.use_current_goal);
            assert_eq!(back.goal, r.goal);
        }
    }

    #[test]
    fn bad_requests_say_what_is_wrong() {
        for (doc, says) in [
            (json!({}), "kind"),
            (json!({"kind": "fly"}), "unknown kind"),
            (json!({"kind": "disarm", "goal": {}}), "only arm"),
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
                "not a number",
            ),
        ] {
            let e = request_from_json(&doc).unwrap_err();
            assert!(e.contains(says), "{doc}: {e}");
        }
    }
}
