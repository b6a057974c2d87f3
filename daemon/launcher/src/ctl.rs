//! `reach ctl`: an operator's requests to a running reachd over
//! `{ns}/control`. Exit codes: 0 accepted, 1 refused, 2 bad arguments,
//! 3 no daemon (or no answer).

use clap::Subcommand;
use ipc_types::{ControlKind, ControlResponse, Goal, MAX_FEATURES, ServoState};
use reach_launcher::control::{ControlClient, ControlError, response_json};
use std::process::ExitCode;
use std::time::Duration;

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

/// Waiting for an answer: the loop answers within a tick or two; this only
/// guards against a daemon that is gone.
const TIMEOUT: Duration = Duration::from_secs(2);

fn no_daemon(e: &ControlError) -> ExitCode {
    eprintln!("reach ctl: {e}");
    ExitCode::from(3)
}

/// Runs `reach ctl ACTION`.
pub fn run(action: &Action, namespace: &str, json: bool) -> ExitCode {
    let client = match ControlClient::connect(namespace) {
        Ok(c) => c,
        Err(e) => return no_daemon(&e),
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
                let current =
                    match client.request(&ControlClient::simple(ControlKind::GetStatus), TIMEOUT) {
                        Ok(r) => r.goal,
                        Err(e) => return no_daemon(&e),
                    };
                match goal_from(current, *distance, features.as_deref(), *tau) {
                    Ok(g) => ControlClient::arm(Some(g)),
                    Err(msg) => {
                        eprintln!("reach ctl: {msg}");
                        return ExitCode::from(2);
                    }
                }
            }
        }
    };
    let response = match client.request(&request, TIMEOUT) {
        Ok(r) => r,
        Err(e) => return no_daemon(&e),
    };
    if json {
        println!("{}", response_json(&response));
    } else {
        print_human(&response);
    }
    if response.accepted == 1 {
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

fn print_human(r: &ControlResponse) {
    let state = ServoState::from_u32(r.status.state).name();
    if r.accepted == 1 {
        println!("accepted");
    } else {
        println!("refused: {}", ipc_types::refusal::text(r.refusal));
    }
    println!(
        "  armed     {}\n  state     {state}",
        if r.armed == 1 { "yes" } else { "no" }
    );
    let n = 2 * r.goal.sheet_count as usize;
    println!(
        "  goal      r* {:.4} m, τ* {}, features {:?}",
        r.goal.distance_m,
        r.goal.tau,
        &r.goal.features[..n.min(MAX_FEATURES)]
    );
    let s = &r.status;
    let m = 2 * s.sheet_count as usize;
    println!(
        "  now       τ {:.4}, r {:.4} m, features {:?}",
        s.tau,
        s.distance_m,
        &s.features[..m.min(MAX_FEATURES)]
    );
    println!(
        "  counters  ticks {}, halts {}, rejected {}",
        s.counters.ticks,
        s.counters.halts,
        s.counters.rejected_samples()
    );
}
