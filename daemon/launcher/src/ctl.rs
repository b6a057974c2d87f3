//! `reach ctl`: an operator's requests to a running reachd over
//! `{ns}/control`, or from elsewhere through a cell's reach-bridge over
//! Zenoh (`--remote ENDPOINT --cell NAME`). Exit codes, the same both ways:
//! 0 accepted, 1 refused, 2 bad arguments, 3 no daemon (or no bridge, or no
//! answer).

use clap::Subcommand;
use ipc_types::{ControlKind, Goal, MAX_FEATURES};
use reach_launcher::control::{ControlClient, ControlError, response_json};
use reach_launcher::remote::{self, RemoteFailure, ZenohSettings};
use serde_json::Value;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

/// Where the requests go.
#[derive(Debug)]
pub enum Target {
    /// The reachd on this namespace of this machine.
    Local(String),
    /// A cell's reach-bridge over Zenoh.
    Remote {
        /// A Zenoh endpoint of the bridge or of a router, e.g. `tcp/10.0.0.5:7447`.
        endpoint: String,
        /// The cell's name (`cell` in its bridge.toml).
        cell: String,
        /// A Zenoh JSON5 config (TLS, user/password), read first.
        zenoh_config: Option<PathBuf>,
    },
}

/// What to ask.
#[derive(Debug, Subcommand)]
pub enum Action {
    /// The daemon's state, goal and latest status.
    Status,
    /// Arm: servo toward the goal. Without options, the goal the daemon
    /// holds (configured or taught); options replace parts of it.
    Arm {
        /// Goal face distance r*, metres.
        #[arg(long)]
        distance: Option<f64>,
        /// Goal features θ,ρ per sheet (radians, pixels), comma separated.
        #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
        features: Option<Vec<f64>>,
        /// τ* (default 1).
        #[arg(long)]
        tau: Option<f64>,
    },
    /// Take the current stripe features and face distance as the goal.
    Teach,
    /// Disarm: halt at once.
    Disarm,
}

/// Waiting for an answer, unless `--timeout` says otherwise: the loop
/// answers within a tick or two; this only guards against a daemon that is
/// gone.
const TIMEOUT: Duration = Duration::from_secs(2);

/// One request and its answer (as `response_json` writes it), or why there
/// is none with its exit code.
trait Transport {
    fn request(&self, request: &ipc_types::ControlRequest) -> Result<Value, (u8, String)>;
}

struct Local {
    client: ControlClient,
    timeout: Duration,
}

impl Transport for Local {
    fn request(&self, request: &ipc_types::ControlRequest) -> Result<Value, (u8, String)> {
        self.client
            .request(request, self.timeout)
            .map(|r| response_json(&r))
            .map_err(|e| (3, e.to_string()))
    }
}

struct Remote {
    session: zenoh::Session,
    cell: String,
    timeout: Duration,
}

/// The default with `--remote`: the bridge waits up to its own timeout for
/// reachd; this one also covers the network.
const REMOTE_TIMEOUT: Duration = Duration::from_secs(5);

impl Transport for Remote {
    fn request(&self, request: &ipc_types::ControlRequest) -> Result<Value, (u8, String)> {
        remote::query(
            &self.session,
            &self.cell,
            &remote::request_json(request),
            self.timeout,
        )
        .map_err(|RemoteFailure { exit, message }| (exit, message))
    }
}

fn connect(target: &Target, timeout: Option<Duration>) -> Result<Box<dyn Transport>, (u8, String)> {
    match target {
        Target::Local(namespace) => ControlClient::connect(namespace)
            .map(|client| {
                Box::new(Local {
                    client,
                    timeout: timeout.unwrap_or(TIMEOUT),
                }) as Box<dyn Transport>
            })
            .map_err(|e: ControlError| (3, e.to_string())),
        Target::Remote {
            endpoint,
            cell,
            zenoh_config,
        } => {
            let settings = ZenohSettings {
                mode: "client".into(),
                connect: vec![endpoint.clone()],
                config_file: zenoh_config.clone().unwrap_or_default(),
                ..ZenohSettings::default()
            };
            settings
                .validate("--remote")
                .map_err(|e| (2, format!("{}: {}", e.key, e.reason)))?;
            let session = settings.open().map_err(|e| (3, e.to_string()))?;
            Ok(Box::new(Remote {
                session,
                cell: cell.clone(),
                timeout: timeout.unwrap_or(REMOTE_TIMEOUT),
            }))
        }
    }
}

fn failed((code, message): (u8, String)) -> ExitCode {
    eprintln!("reach ctl: {message}");
    ExitCode::from(code)
}

/// Runs `reach ctl ACTION` against `target`, waiting up to `timeout` for
/// each answer (default [`TIMEOUT`], with `--remote` [`REMOTE_TIMEOUT`]).
pub fn run(action: &Action, target: &Target, json: bool, timeout: Option<Duration>) -> ExitCode {
    let client = match connect(target, timeout) {
        Ok(c) => c,
        Err(e) => return failed(e),
    };
    let request = match action {
        Action::Status => ControlClient::simple(ControlKind::GetStatus),
        Action::Teach => ControlClient::simple(ControlKind::Teach),
        Action::Disarm => ControlClient::simple(ControlKind::Disarm),
        Action::Arm {
            distance,
            features,
            tau,
        } => {
            if distance.is_none() && features.is_none() && tau.is_none() {
                ControlClient::arm(None)
            } else {
                // Parts of the goal the daemon holds, replaced.
                let current = match client.request(&ControlClient::simple(ControlKind::GetStatus)) {
                    Ok(answer) => match remote::goal_from_answer(&answer) {
                        Some(g) => g,
                        None => {
                            return failed((3, format!("the answer carries no goal: {answer}")));
                        }
                    },
                    Err(e) => return failed(e),
                };
                match goal_from(current, *distance, features.as_deref(), *tau) {
                    Ok(g) => ControlClient::arm(Some(g)),
                    Err(msg) => return failed((2, msg)),
                }
            }
        }
    };
    let answer = match client.request(&request) {
        Ok(a) => a,
        Err(e) => return failed(e),
    };
    if json {
        println!("{answer}");
    } else {
        print_human(&answer);
    }
    if answer["accepted"] == true {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    }
}

/// `current` with the given parts replaced; the features must be θ,ρ for
/// every sheet the daemon has.
fn goal_from(
    current: Goal,
    distance: Option<f64>,
    features: Option<&[f64]>,
    tau: Option<f64>,
) -> Result<Goal, String> {
    let mut goal = current;
    if let Some(d) = distance {
        if !(d.is_finite() && d > 0.0) {
            return Err(format!(
                "--distance {d}: must be a positive distance in metres"
            ));
        }
        goal.distance_m = d;
    }
    if let Some(t) = tau {
        if !(t.is_finite() && t > 0.0) {
            return Err(format!("--tau {t}: must be positive"));
        }
        goal.tau = t;
    }
    if let Some(f) = features {
        let n = 2 * goal.sheet_count as usize;
        if f.len() != n || n > MAX_FEATURES {
            return Err(format!(
                "--features: {} values given, the daemon has {} sheet(s): give θ,ρ for each ({n} values)",
                f.len(),
                goal.sheet_count
            ));
        }
        if let Some(bad) = f.iter().find(|v| !v.is_finite()) {
            return Err(format!("--features: {bad} is not a number"));
        }
        goal.features[..n].copy_from_slice(f);
    }
    Ok(goal)
}

fn print_human(a: &Value) {
    if a["accepted"] == true {
        println!("accepted");
    } else {
        println!("refused: {}", a["refusal"].as_str().unwrap_or("?"));
    }
    println!(
        "  armed     {}\n  state     {}",
        if a["armed"] == true { "yes" } else { "no" },
        a["state"].as_str().unwrap_or("?")
    );
    let g = &a["goal"];
    println!(
        "  goal      r* {:.4} m, τ* {}, features {}",
        g["distance_m"].as_f64().unwrap_or(f64::NAN),
        g["tau"],
        g["features"]
    );
    let s = &a["status"];
    println!(
        "  now       τ {:.4}, r {:.4} m, features {}",
        s["tau"].as_f64().unwrap_or(f64::NAN),
        s["distance_m"].as_f64().unwrap_or(f64::NAN),
        s["features"]
    );
    let c = &s["counters"];
    println!(
        "  counters  ticks {}, halts {}, rejected {}",
        c["ticks"], c["halts"], c["rejected_samples"]
    );
}
