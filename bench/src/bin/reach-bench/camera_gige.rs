//! The cell through a GigE Vision camera (`reach-bench camera`, part 5):
//! `reach-sim --camera gige` serves its rendered frames as a GigE Vision
//! device (Aravis's fake camera), `reach-cam --source gige:127.0.0.1`
//! discovers it over GVCP, configures it through its GenICam features and
//! streams it over GVSP; reachd runs on its shipped 1 kHz timer. Both GigE
//! ends run inside one private network namespace with only loopback
//! (`unshare -n`, joined with `nsenter`), since GigE Vision discovery
//! broadcasts; iceoryx2 (shared memory) crosses the boundary, so reachd and
//! this process stay outside. Real time: the frames come at the device's
//! pace. Judged by the emulator's truth with the rule of part 3; the frame
//! rate is the one the camera reports (`AcquisitionFrameRate` read back,
//! from reach-cam's log) beside the one measured from the samples' stamps.

use crate::camera_cell::{Cell, Steady, daemon_config, steady};
use crate::stats::Series;
use iceoryx2::port::update_connections::UpdateConnections;
use ipc_types::frame::{CAM_STATUS_SERVICE, CamCounters, CamStatus};
use ipc_types::{ServoState, ServoStatus, SimTruth, StripeSample, service as leaf};
use reach_bench::cell::{Launch, Netns, err, sibling, status_subscriber};
use reach_rt::control_loop::Trigger;
use reach_rt::ipc::{node, service};
use reach_sim::metrics::{self, Evaluation};
use reach_sim::scenario::Scenario;
use std::path::Path;
use std::time::{Duration, Instant};

/// The GigE run, judged.
#[derive(Debug, Clone, serde::Serialize)]
pub struct GigeRun {
    pub evaluation: Option<Evaluation>,
    pub steady: Option<Steady>,
    /// `AcquisitionFrameRate` as the camera reported it after reach-cam set it.
    pub reported_rate_hz: Option<f64>,
    /// `camera.frame_rate_hz` of the shipped `config/cam.toml`.
    pub configured_rate_hz: f64,
    /// Samples per second of their exposure stamps, first to last.
    pub measured_rate_hz: f64,
    /// Exposure stamp to exposure stamp of consecutive samples, µs.
    #[serde(skip)]
    pub interval: Series,
    pub interval_p50_us: f64,
    pub interval_p99_us: f64,
    /// reach-cam's counters at the end.
    pub frames: u64,
    pub samples_published: u64,
    pub incomplete_frames: u64,
    pub dropped_frames: u64,
    pub feature_refused: u64,
    pub loop_heap_allocations: u64,
    /// reachd's deadline misses over the run.
    pub deadline_misses: u64,
    pub sim_time_s: f64,
    /// The scenario's time limit, s.
    pub time_limit_s: f64,
    pub wall_s: f64,
    /// Why the run could not be made here (no `unshare -n`, no `gige` build).
    pub skipped: Option<String>,
    pub error: Option<String>,
}

/// reach-cam's shipped config with the GigE source.
fn gige_cam_config(dir: &Path) -> Result<(std::path::PathBuf, f64), String> {
    let shipped = include_str!("../../../../config/cam.toml");
    let config = reach_cam::config::CamConfig::from_toml(shipped)
        .map_err(|e| format!("config/cam.toml: {e}"))?;
    let text = shipped.replace("source = \"shm\"", "source = \"gige:127.0.0.1\"");
    if text == shipped {
        return Err("config/cam.toml has no `source = \"shm\"` to point at the camera".into());
    }
    let path = dir.join("cam-gige.toml");
    std::fs::write(&path, text).map_err(|e| err("cam config", e))?;
    Ok((path, config.camera.frame_rate_hz))
}

/// `frame_rate_hz=R` of reach-cam's "the camera is streaming" line.
fn reported_rate(log: &Path) -> Option<f64> {
    let text = std::fs::read_to_string(log).ok()?;
    text.lines()
        .filter(|l| l.contains("the camera is streaming"))
        .find_map(|l| {
            let at = l.find("frame_rate_hz=")? + "frame_rate_hz=".len();
            l[at..].split_whitespace().next()?.parse().ok()
        })
}

/// The workcell through the GigE Vision path, in real time.
pub fn run(dir: &Path) -> GigeRun {
    let started = Instant::now();
    let mut out = GigeRun {
        evaluation: None,
        steady: None,
        reported_rate_hz: None,
        configured_rate_hz: f64::NAN,
        measured_rate_hz: f64::NAN,
        interval: Series::new("gige: exposure stamp to exposure stamp"),
        interval_p50_us: f64::NAN,
        interval_p99_us: f64::NAN,
        frames: 0,
        samples_published: 0,
        incomplete_frames: 0,
        dropped_frames: 0,
        feature_refused: 0,
        loop_heap_allocations: 0,
        deadline_misses: 0,
        sim_time_s: 0.0,
        time_limit_s: f64::NAN,
        wall_s: 0.0,
        skipped: None,
        error: None,
    };
    let dir = dir.join("gige");
    if let Err(e) = std::fs::create_dir_all(&dir) {
        out.error = Some(err("run dir", e));
        return out;
    }
    let net = match Netns::new(false) {
        Ok(n) => n,
        Err(e) => {
            out.skipped = Some(e);
            return out;
        }
    };
    if let Err(e) = run_inner(&dir, &net, &mut out) {
        let log = |name: &str| std::fs::read_to_string(dir.join(name)).unwrap_or_default();
        let (sim, cam) = (log("reach-sim.log"), log("reach-cam.log"));
        if sim.contains("this build does not have") || cam.contains("not in this build") {
            // reach-sim and reach-cam built without `--features gige`.
            out.skipped = Some(format!("{}{}", sim.trim(), cam.trim()));
        } else {
            out.error = Some(format!("{e}; logs in {}", dir.display()));
        }
    }
    out.reported_rate_hz = reported_rate(&dir.join("reach-cam.log"));
    out.wall_s = started.elapsed().as_secs_f64();
    out
}

fn run_inner(dir: &Path, net: &Netns, out: &mut GigeRun) -> Result<(), String> {
    let ns = format!("camgige{}", std::process::id());
    let scenario = Scenario::load("workcell", None).map_err(|e| e.to_string())?;
    let daemon = daemon_config(dir, &scenario, &ns, Trigger::Timer)?;
    let (cam_config, configured) = gige_cam_config(dir)?;
    out.configured_rate_hz = configured;
    let node = node("bench-cam-gige").map_err(|e| e.to_string())?;
    let status = status_subscriber(&node, &ns)?;
    let truth_sub = service::<SimTruth>(&node, &ns, leaf::TRUTH)
        .map_err(|e| e.to_string())?
        .subscriber_builder()
        .buffer_size(reach_rt::ipc::SUBSCRIBER_MAX_BUFFER)
        .create()
        .map_err(|e| err("truth subscriber", format!("{e:?}")))?;
    let stripe = service::<StripeSample>(&node, &ns, leaf::STRIPE)
        .map_err(|e| e.to_string())?
        .subscriber_builder()
        .buffer_size(reach_rt::ipc::SUBSCRIBER_MAX_BUFFER)
        .create()
        .map_err(|e| err("stripe subscriber", format!("{e:?}")))?;
    let cam_status = service::<CamStatus>(&node, &ns, CAM_STATUS_SERVICE)
        .map_err(|e| e.to_string())?
        .subscriber_builder()
        .buffer_size(reach_rt::ipc::SUBSCRIBER_MAX_BUFFER)
        .create()
        .map_err(|e| err("cam status subscriber", format!("{e:?}")))?;
    let launch = Launch { dir };
    let mut cell = Cell {
        children: Vec::new(),
    };
    let daemon = daemon.to_str().unwrap_or_default();
    cell.children.push(launch.start(
        "reachd",
        "reachd",
        &["--config", daemon, "--namespace", &ns],
    )?);
    // The device first: reach-cam opens it at start.
    let limits = reach_launcher::lockstep::Limits::for_scenario(&scenario);
    // Past the time limit by the settle time: a run converging at the limit
    // is still seen settled.
    let duration = format!("{}", scenario.duration_s + limits.settle_s + 1.0);
    let mut sim = net.command(&sibling("reach-sim")?);
    sim.args([
        "--scenario",
        "workcell",
        "--namespace",
        &ns,
        "--camera",
        "gige",
        "--gige-address",
        "127.0.0.1",
        "--duration",
        &duration,
    ]);
    cell.children
        .push(launch.start_command(sim, "reach-sim", "reach-sim")?);
    let mut cam = net.command(&sibling("reach-cam")?);
    cam.args([
        "--namespace",
        &ns,
        "--config",
        cam_config.to_str().unwrap_or_default(),
    ]);
    cell.children
        .push(launch.start_command(cam, "reach-cam", "reach-cam")?);

    let criteria = limits.criteria(&scenario);
    out.time_limit_s = criteria.time_limit_s;
    let settle_ns = (limits.settle_s * 1e9) as u64;
    let (mut truth, mut statuses): (Vec<SimTruth>, Vec<ServoStatus>) = (Vec::new(), Vec::new());
    let mut stamps: Vec<u64> = Vec::new();
    let mut last_cam: Option<CamCounters> = None;
    let (mut servoing, mut inside_since) = (false, None::<u64>);
    let give_up = Duration::from_secs_f64(scenario.duration_s * 3.0 + 60.0);
    let watchdog = Instant::now();
    loop {
        let mut any = false;
        let _ = truth_sub.update_connections();
        let _ = stripe.update_connections();
        let _ = cam_status.update_connections();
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
        while let Ok(Some(s)) = stripe.receive() {
            stamps.push(s.payload().header.stamp_ns);
            any = true;
        }
        while let Ok(Some(s)) = cam_status.receive() {
            last_cam = Some(s.payload().counters);
            any = true;
        }
        let now = truth.last().map_or(0, |t| t.header.sim_time_ns);
        if inside_since.is_some_and(|c| now.saturating_sub(c) > settle_ns) {
            break;
        }
        // reach-sim (started second) ends at its duration: the run ends.
        if let Ok(Some(s)) = cell.children[1].try_wait() {
            if !s.success() {
                return Err(format!("reach-sim exited with {s}"));
            }
            break;
        }
        for c in &mut cell.children {
            if let Ok(Some(s)) = c.try_wait() {
                return Err(format!("a process of the cell exited with {s}"));
            }
        }
        if watchdog.elapsed() > give_up {
            return Err(format!("no end after {give_up:?}"));
        }
        if !any {
            std::thread::sleep(Duration::from_micros(500));
        }
    }
    // reach-cam's last status before it stops.
    std::thread::sleep(Duration::from_millis(100));
    while let Ok(Some(s)) = cam_status.receive() {
        last_cam = Some(s.payload().counters);
    }
    drop(cell);
    let servo_start_ns = statuses
        .iter()
        .find(|s| {
            matches!(
                ServoState::from_u32(s.state),
                ServoState::Servoing | ServoState::Converged
            )
        })
        .map(|s| s.header.sim_time_ns);
    let n_goal = nalgebra::Vector3::from(scenario.goal.normal_in_goal).normalize();
    out.evaluation = metrics::evaluate(&truth, servo_start_ns, None, &n_goal, &criteria);
    out.steady = out
        .evaluation
        .as_ref()
        .and_then(|e| steady(&truth, e, &n_goal));
    out.sim_time_s = truth
        .last()
        .map_or(0.0, |t| t.header.sim_time_ns as f64 * 1e-9);
    out.deadline_misses = statuses.last().map_or(0, |s| s.counters.deadline_misses);
    if let [first, .., last] = stamps[..] {
        out.measured_rate_hz = (stamps.len() - 1) as f64 / ((last - first) as f64 * 1e-9);
    }
    for w in stamps.windows(2) {
        out.interval.push(w[1] as i64 - w[0] as i64);
    }
    let s = out.interval.summary();
    (out.interval_p50_us, out.interval_p99_us) = (s.p50, s.p99);
    if let Some(c) = last_cam {
        out.frames = c.frames;
        out.samples_published = c.samples_published;
        out.incomplete_frames = c.incomplete_frames;
        out.dropped_frames = c.dropped_frames;
        out.feature_refused = c.feature_refused;
        out.loop_heap_allocations = c.loop_heap_allocations;
    }
    Ok(())
}
