//! The cell from images, as real processes (`reach-bench camera`, parts 3
//! and 4): reachd + `reach-sim --camera shm` + `reach-cam --source shm`,
//! each case flown again with `reach-sim --camera peaks` (the emulator's
//! own peaks) as the baseline, the way `tests/tests/cam_closed_loop.rs`
//! starts them (every process on its READY=1).
//!
//! Closed loop: lockstep (reach-sim waits for the command answering each
//! frame), reachd woken by each sample (`trigger = "sample"`, as `reach
//! demo` runs lockstep), armed from the first sample. Judged by the
//! emulator's truth with the rule `reach demo` and `reach-bench compare`
//! use (`reach_sim::metrics::evaluate`, `Limits::for_scenario`'s criteria);
//! the run stops once the truth has stayed inside the tolerance for the
//! settle time (as `reach demo` stops), or at the scenario's duration.
//! Stripe loss (the simulator's count of points on the grasping face) is
//! not visible from outside the processes; a lost stripe shows up as a
//! time-out or a divergence instead, as in `reach demo`.
//!
//! Latency: realtime, reachd on its shipped timer at 1 kHz (and on
//! `trigger = "sample"`); this process subscribes to `{ns}/command`, is
//! woken by `{ns}/command_ready` and stamps each command's arrival on
//! CLOCK_MONOTONIC; the command carries the stamp of the sample it answers,
//! which reach-cam sets to the frame's exposure mid-time (reach-sim sets it
//! to the sample's publish time on the peaks path). The peaks path also
//! runs reach-sim's own `--latency-log`, so the outside measurement is
//! checked against the robot side in the same run.

use crate::stats::Series;
use iceoryx2::port::update_connections::UpdateConnections;
use ipc_types::{ServoState, ServoStatus, SimTruth, TwistCommand, service as leaf};
use reach_bench::cell::{Launch, err, status_subscriber, stop};
use reach_rt::control_loop::Trigger;
use reach_rt::ipc::{event_service, monotonic_ns, node, service, wait_for_event};
use reach_sim::Simulator;
use reach_sim::metrics::{self, Evaluation};
use reach_sim::scenario::Scenario;
use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

/// Where the stripe comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// reach-sim's peaks on `{ns}/stripe`.
    Peaks,
    /// reach-sim's frames on `{ns}/frame`, reach-cam's peaks.
    Camera,
}

impl Mode {
    pub const fn name(self) -> &'static str {
        match self {
            Self::Peaks => "peaks",
            Self::Camera => "camera",
        }
    }
}

/// reach-cam's shipped config file.
fn cam_config_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/cam.toml")
}

/// A case: how reach-sim is told about it, and the scenario it loads.
#[derive(Debug, Clone)]
pub struct Case {
    pub name: String,
    /// `--scenario X [--seed N]`.
    pub sim_args: Vec<String>,
    pub scenario: Scenario,
}

/// `workcell`, then `n` random workcell cases from `seed` that the
/// simulator accepts (the filter `reach-bench compare` applies).
pub fn cases(n: usize, seed: u64) -> Result<Vec<Case>, String> {
    let mut out = vec![Case {
        name: "workcell".into(),
        sim_args: vec!["--scenario".into(), "workcell".into()],
        scenario: Scenario::load("workcell", None).map_err(|e| e.to_string())?,
    }];
    for s in (seed..)
        .filter_map(|k| {
            let s = Scenario::load("random", Some(k)).ok()?;
            Simulator::new(s.clone()).is_ok().then_some((k, s))
        })
        .take(n)
    {
        out.push(Case {
            name: s.1.name.clone(),
            sim_args: vec![
                "--scenario".into(),
                "random".into(),
                "--seed".into(),
                s.0.to_string(),
            ],
            scenario: s.1,
        });
    }
    Ok(out)
}

/// reachd's config for `scenario` on `ns` with `trigger`, into `dir`.
pub fn daemon_config(
    dir: &Path,
    scenario: &Scenario,
    ns: &str,
    trigger: Trigger,
) -> Result<PathBuf, String> {
    let mut config = reach_launcher::daemon_config::daemon_config(
        scenario,
        reach_core::control::ControllerKind::Quaternion,
        reach_core::servo::IntrinsicsMode::Known,
        ns,
    )
    .map_err(|e| e.to_string())?;
    config.trigger = trigger;
    let path = dir.join("reachd.toml");
    std::fs::write(&path, reach_rt::config::to_toml(&config)).map_err(|e| err("config", e))?;
    Ok(path)
}

/// The processes of one run, stopped (SIGTERM) in reverse order on drop.
pub struct Cell {
    pub children: Vec<Child>,
}

impl Drop for Cell {
    fn drop(&mut self) {
        while let Some(mut c) = self.children.pop() {
            stop(&mut c);
        }
    }
}

/// Starts reachd, reach-cam (camera mode) and reach-sim with `sim_extra`.
fn start_cell(
    dir: &Path,
    ns: &str,
    mode: Mode,
    daemon: &Path,
    sim_args: &[String],
    sim_extra: &[&str],
) -> Result<Cell, String> {
    let launch = Launch { dir };
    let mut cell = Cell {
        children: Vec::new(),
    };
    let daemon = daemon.to_str().unwrap_or_default();
    cell.children.push(launch.start(
        "reachd",
        "reachd",
        &["--config", daemon, "--namespace", ns],
    )?);
    if mode == Mode::Camera {
        let cam = cam_config_path();
        cell.children.push(launch.start(
            "reach-cam",
            "reach-cam",
            &[
                "--source",
                "shm",
                "--namespace",
                ns,
                "--config",
                cam.to_str().unwrap_or_default(),
            ],
        )?);
    }
    let mut args: Vec<&str> = sim_args.iter().map(String::as_str).collect();
    let camera = match mode {
        Mode::Peaks => "peaks",
        Mode::Camera => "shm",
    };
    args.extend_from_slice(&["--namespace", ns, "--camera", camera]);
    args.extend_from_slice(sim_extra);
    cell.children
        .push(launch.start("reach-sim", "reach-sim", &args)?);
    Ok(cell)
}

/// One lockstep run, judged.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Flight {
    pub case: String,
    pub mode: Mode,
    pub evaluation: Option<Evaluation>,
    /// RMS errors by truth over the last `STEADY_WINDOW_S` before the final
    /// error's instant (the run's steady state, at rest on the goal).
    pub steady: Option<Steady>,
    /// Ground-truth samples this process missed (its buffer overflowed).
    pub truth_gaps: u64,
    pub sim_time_s: f64,
    pub wall_s: f64,
    pub error: Option<String>,
}

/// The steady-state window: the last second before the final error's
/// instant (5/λ_t after convergence), 1000 truth samples in lockstep.
pub const STEADY_WINDOW_S: f64 = 1.0;

/// RMS of the truth's errors over a window.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Steady {
    pub samples: usize,
    pub position_m: f64,
    pub normal_angle_rad: f64,
}

/// The RMS of the final errors (`metrics::final_error`, by truth) over the
/// `STEADY_WINDOW_S` that end at `e.final_at_s`.
pub fn steady(
    truth: &[SimTruth],
    e: &Evaluation,
    n_goal: &nalgebra::Vector3<f64>,
) -> Option<Steady> {
    let end = (e.final_at_s * 1e9) as u64;
    let start = end.saturating_sub((STEADY_WINDOW_S * 1e9) as u64);
    let (mut n, mut p2, mut a2) = (0usize, 0.0, 0.0);
    for t in truth
        .iter()
        .filter(|t| t.header.sim_time_ns > start && t.header.sim_time_ns <= end)
    {
        let f = metrics::final_error(t, n_goal);
        n += 1;
        p2 += f.position_m * f.position_m;
        a2 += f.normal_angle_rad * f.normal_angle_rad;
    }
    (n > 0).then(|| Steady {
        samples: n,
        position_m: (p2 / n as f64).sqrt(),
        normal_angle_rad: (a2 / n as f64).sqrt(),
    })
}

/// Flies `case` in lockstep in `mode`; logs under `dir`.
pub fn fly(case: &Case, mode: Mode, dir: &Path) -> Flight {
    let started = Instant::now();
    let mut flight = Flight {
        case: case.name.clone(),
        mode,
        evaluation: None,
        steady: None,
        truth_gaps: 0,
        sim_time_s: 0.0,
        wall_s: 0.0,
        error: None,
    };
    match fly_inner(case, mode, dir) {
        Ok((truth, status)) => {
            let limits = reach_launcher::lockstep::Limits::for_scenario(&case.scenario);
            let n_goal = nalgebra::Vector3::from(case.scenario.goal.normal_in_goal).normalize();
            let servo_start_ns = status
                .iter()
                .find(|s| {
                    matches!(
                        ServoState::from_u32(s.state),
                        ServoState::Servoing | ServoState::Converged
                    )
                })
                .map(|s| s.header.sim_time_ns);
            flight.evaluation = metrics::evaluate(
                &truth,
                servo_start_ns,
                None,
                &n_goal,
                &limits.criteria(&case.scenario),
            );
            flight.steady = flight
                .evaluation
                .as_ref()
                .and_then(|e| steady(&truth, e, &n_goal));
            flight.truth_gaps = truth
                .windows(2)
                .map(|w| w[1].header.seq.saturating_sub(w[0].header.seq + 1))
                .sum::<u64>()
                + truth.first().map_or(0, |t| t.header.seq.saturating_sub(1));
            flight.sim_time_s = truth
                .last()
                .map_or(0.0, |t| t.header.sim_time_ns as f64 * 1e-9);
            if flight.evaluation.is_none() {
                flight.error = Some("no ground truth received".into());
            }
        }
        Err(e) => flight.error = Some(e),
    }
    flight.wall_s = started.elapsed().as_secs_f64();
    flight
}

fn fly_inner(
    case: &Case,
    mode: Mode,
    dir: &Path,
) -> Result<(Vec<SimTruth>, Vec<ServoStatus>), String> {
    let dir = dir.join(format!("{}-{}", case.name, mode.name()));
    std::fs::create_dir_all(&dir).map_err(|e| err("run dir", e))?;
    let ns = format!(
        "cam{}{}{}",
        std::process::id(),
        mode.name(),
        case.name.replace('-', "")
    );
    let config = daemon_config(&dir, &case.scenario, &ns, Trigger::Sample)?;
    let node = node("bench-cam-probe").map_err(|e| e.to_string())?;
    let status = status_subscriber(&node, &ns)?;
    let truth_sub = service::<SimTruth>(&node, &ns, leaf::TRUTH)
        .map_err(|e| e.to_string())?
        .subscriber_builder()
        .buffer_size(reach_rt::ipc::SUBSCRIBER_MAX_BUFFER)
        .create()
        .map_err(|e| err("truth subscriber", format!("{e:?}")))?;
    let mut cell = start_cell(&dir, &ns, mode, &config, &case.sim_args, &[])?;
    let limits = reach_launcher::lockstep::Limits::for_scenario(&case.scenario);
    let criteria = limits.criteria(&case.scenario);
    let settle_ns = (limits.settle_s * 1e9) as u64;
    let (mut truth, mut statuses): (Vec<SimTruth>, Vec<ServoStatus>) = (Vec::new(), Vec::new());
    let (mut servoing, mut inside_since) = (false, None::<u64>);
    let watchdog = Instant::now();
    // Lockstep at ≥ 100 frames/s of wall time is slower than any case seen;
    // past that, something is stuck.
    let give_up = Duration::from_secs_f64(case.scenario.duration_s * 10.0 + 60.0);
    loop {
        let mut any = false;
        let _ = truth_sub.update_connections();
        while let Ok(Some(t)) = truth_sub.receive() {
            let t = *t.payload();
            let tau0 = truth.first().map_or(t.tau, |f: &SimTruth| f.tau);
            if servoing && metrics::inside(&t, tau0, &criteria.tolerance) {
                inside_since.get_or_insert(t.header.sim_time_ns);
            } else {
                inside_since = None;
            }
            truth.push(t);
            any = true;
        }
        while let Ok(Some(s)) = status.receive() {
            let s = *s.payload();
            servoing |= matches!(
                ServoState::from_u32(s.state),
                ServoState::Servoing | ServoState::Converged
            );
            statuses.push(s);
            any = true;
        }
        let now = truth.last().map_or(0, |t| t.header.sim_time_ns);
        if inside_since.is_some_and(|c| now.saturating_sub(c) > settle_ns) {
            break;
        }
        let sim = cell.children.last_mut().ok_or("no reach-sim")?;
        if let Ok(Some(s)) = sim.try_wait() {
            if !s.success() {
                return Err(format!(
                    "reach-sim exited with {s}; logs in {}",
                    dir.display()
                ));
            }
            break;
        }
        let mut ended = false;
        for k in 0..cell.children.len() {
            if let Ok(Some(s)) = cell.children[k].try_wait() {
                // reach-cam stops cleanly when reach-sim's frames end: at the
                // scenario's duration it can be seen gone before reach-sim,
                // which is then the end of the run, not a fault.
                if s.success() && sim_ends_cleanly(&mut cell.children, Duration::from_secs(10)) {
                    ended = true;
                    break;
                }
                return Err(format!(
                    "a child exited with {s}; logs in {}",
                    dir.display()
                ));
            }
        }
        if ended {
            break;
        }
        if watchdog.elapsed() > give_up {
            return Err(format!(
                "no end after {give_up:?}; logs in {}",
                dir.display()
            ));
        }
        if !any {
            std::thread::sleep(Duration::from_micros(200));
        }
    }
    drop(cell);
    while let Ok(Some(t)) = truth_sub.receive() {
        truth.push(*t.payload());
    }
    Ok((truth, statuses))
}

/// One realtime latency phase.
#[derive(Debug, Clone)]
pub struct LatencyPhase {
    pub mode: Mode,
    pub trigger: &'static str,
    /// Sample stamp (exposure mid-time) → command received by this process.
    pub outside: Series,
    /// Peaks path only: sample stamp → command at reach-sim (its log).
    pub at_robot: Option<Series>,
    pub commands: u64,
    /// reachd's counters at the end: deadline misses, rejected samples.
    pub deadline_misses: u64,
    pub rejected_samples: u64,
    pub converged: bool,
}

/// The workcell in realtime for `seconds` in `mode` with `trigger`.
pub fn latency(
    mode: Mode,
    trigger: Trigger,
    seconds: f64,
    dir: &Path,
) -> Result<LatencyPhase, String> {
    let trigger_name = match trigger {
        Trigger::Timer => "timer",
        Trigger::Sample => "sample",
        Trigger::Spin => "spin",
    };
    let dir = dir.join(format!("latency-{}-{trigger_name}", mode.name()));
    std::fs::create_dir_all(&dir).map_err(|e| err("run dir", e))?;
    let ns = format!("camlat{}{}{trigger_name}", std::process::id(), mode.name());
    let scenario = Scenario::load("workcell", None).map_err(|e| e.to_string())?;
    let config = daemon_config(&dir, &scenario, &ns, trigger)?;
    let node = node("bench-cam-latency").map_err(|e| e.to_string())?;
    let status = status_subscriber(&node, &ns)?;
    let commands = service::<TwistCommand>(&node, &ns, leaf::COMMAND)
        .map_err(|e| e.to_string())?
        .subscriber_builder()
        .buffer_size(reach_rt::ipc::SUBSCRIBER_MAX_BUFFER)
        .create()
        .map_err(|e| err("command subscriber", format!("{e:?}")))?;
    let ready = event_service(&node, &ns, leaf::COMMAND_READY)
        .map_err(|e| e.to_string())?
        .listener_builder()
        .create()
        .map_err(|e| err("command_ready listener", format!("{e:?}")))?;
    let log = dir.join("latency.csv");
    let duration = seconds.to_string();
    let log_arg = log.to_str().unwrap_or_default().to_string();
    let mut extra = vec!["--realtime", "--duration", duration.as_str()];
    if mode == Mode::Peaks {
        extra.extend_from_slice(&["--latency-log", log_arg.as_str()]);
    } else {
        // A machine-vision camera's rate (reach-sim's default for frames).
        extra.extend_from_slice(&["--rate", "100"]);
    }
    let sim_args = vec!["--scenario".to_string(), "workcell".to_string()];
    let mut cell = start_cell(&dir, &ns, mode, &config, &sim_args, &extra)?;
    let mut phase = LatencyPhase {
        mode,
        trigger: trigger_name,
        outside: Series::new(&format!(
            "{}, {trigger_name}: sample stamp → command received (outside)",
            mode.name()
        )),
        at_robot: None,
        commands: 0,
        deadline_misses: 0,
        rejected_samples: 0,
        converged: false,
    };
    let mut answered = std::collections::HashSet::new();
    let mut last = None::<ServoStatus>;
    let watchdog = Instant::now();
    loop {
        let _ = wait_for_event(&ready, Duration::from_millis(20));
        let now = monotonic_ns();
        let _ = commands.update_connections();
        while let Ok(Some(c)) = commands.receive() {
            phase.commands += 1;
            let c = c.payload();
            // The first command carrying a sample's seq is the one that answers it.
            if c.source_seq != 0 && answered.insert(c.source_seq) {
                phase.outside.push(now as i64 - c.source_stamp_ns as i64);
            }
        }
        while let Ok(Some(s)) = status.receive() {
            last = Some(*s.payload());
        }
        let sim = cell.children.last_mut().ok_or("no reach-sim")?;
        if let Ok(Some(_)) = sim.try_wait() {
            break;
        }
        if watchdog.elapsed().as_secs_f64() > seconds * 3.0 + 60.0 {
            return Err("reach-sim did not finish".into());
        }
    }
    drop(cell);
    if let Some(s) = last {
        phase.deadline_misses = s.counters.deadline_misses;
        phase.rejected_samples = s.counters.rejected_samples();
        phase.converged = ServoState::from_u32(s.state) == ServoState::Converged;
    }
    if mode == Mode::Peaks {
        let csv = std::fs::read_to_string(&log).map_err(|e| err("latency log", e))?;
        let mut s = Series::new(&format!(
            "peaks, {trigger_name}: sample stamp → command at reach-sim (its log)"
        ));
        let mut seen = std::collections::HashSet::new();
        for line in csv.lines().skip(1) {
            let f: Vec<u64> = line.split(',').filter_map(|x| x.parse().ok()).collect();
            if let [_, source_seq, source_stamp, _, received] = f[..]
                && source_seq != 0
                && seen.insert(source_seq)
            {
                s.push(received as i64 - source_stamp as i64);
            }
        }
        phase.at_robot = Some(s);
    }
    Ok(phase)
}

/// Whether reach-sim (the last child) exits with success within `within`.
fn sim_ends_cleanly(children: &mut [Child], within: Duration) -> bool {
    let Some(sim) = children.last_mut() else {
        return false;
    };
    let started = Instant::now();
    loop {
        match sim.try_wait() {
            Ok(Some(s)) => return s.success(),
            Ok(None) if started.elapsed() < within => std::thread::sleep(Duration::from_millis(5)),
            _ => return false,
        }
    }
}
