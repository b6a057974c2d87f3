//! `reach calibrate` (issue 27; docs/calibration.md, "The procedure"): the
//! robot moves the head over a flat surface through designed poses, the
//! stripes' segments and the flange poses are collected there, and
//! reach-calib solves for the light sheets, the hand–eye, the intrinsics
//! and the surface, writing `calibration.toml` (only when every rig
//! parameter is determined) and `report.json`.
//!
//! The motion goes through reachd's control service: each designed pose is
//! a goal (the stripe features and face distance the nominal rig predicts
//! there), armed, reached (`Converged`), held while samples are taken, and
//! disarmed. A pose the daemon refuses, does not reach, or where a stripe
//! is missing or bent (not on one plane) is dropped and counted by cause.

use crate::{sibling, spawn, terminate};
use ipc_types::{ControlKind, RobotState, ServoState, ServoStatus, StripeSample, service as leaf};
use nalgebra::{Quaternion, Unit, UnitQuaternion, Vector3};
use reach_calib::design::{
    Image, Offset, Pose, Reach, candidates_with_offsets, design_after, prior_std,
};
use reach_calib::model::{Observation, Plane, Rig, State};
use reach_calib::segment::{on_surface, segment};
use reach_calib::solve::{Options, Solution, solve};
use reach_launcher::control::ControlClient;
use reach_launcher::daemon_config::{self, nominal_rig};
use reach_rt::config::DaemonConfig;
use reach_rt::ipc::service;
use reach_sim::scenario::Scenario;
use std::collections::VecDeque;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, ExitCode};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Exit code when the data leave a rig parameter undetermined (no
/// `calibration.toml` is written) or too few poses were usable.
pub const EXIT_NOT_CALIBRATED: u8 = 5;

/// What `reach calibrate` was asked.
#[derive(Debug, Clone)]
pub struct Request {
    /// `--scenario`: run the emulated cell; `None` with `--live`.
    pub scenario: Option<String>,
    /// `--seed`.
    pub seed: Option<u64>,
    /// `--namespace` (live).
    pub namespace: Option<String>,
    /// `--config` (live): the nominal rig, as reachd is configured.
    pub config: Option<PathBuf>,
    /// `--image` (live): the camera's image size, pixels.
    pub image: (u32, u32),
    /// `--out`.
    pub out: PathBuf,
    /// `--poses`: designed poses to visit.
    pub poses: usize,
    /// `--hold-samples`: samples taken at each pose.
    pub hold_samples: usize,
}

/// How the motion may move the head about where it starts (the reached
/// working pose), and how long a pose may take.
#[derive(Debug, Clone, Copy)]
struct Motion {
    reach: Reach,
    image: Image,
    /// A pose not converged this long after its arm is dropped, seconds
    /// (the daemon's own time: sim time in the emulator).
    reach_timeout_s: f64,
    /// A segment with a larger RMS distance from its line is not on one
    /// plane, pixels.
    max_segment_rms_px: f64,
    /// The head is still below these speeds (m/s, rad/s).
    still_m_s: f64,
    still_rad_s: f64,
    /// Samples waited for it to settle (or for a sample's robot state)
    /// before the pose is dropped.
    settle_samples: u32,
}

/// Why poses were dropped.
#[derive(Debug, Default, Clone, serde::Serialize)]
struct Dropped {
    refused: u32,
    not_reached: u32,
    stripe_missing: u32,
    not_flat: u32,
    robot_moving: u32,
    /// Straight stripes that the solved rig put off the surface (another
    /// face, seen whole): their poses' residuals many times the others'.
    off_surface: u32,
}

/// What the motion collected.
struct Collected {
    observations: Vec<Observation>,
    /// The flange pose of each pose used (its first sample's).
    poses: Vec<Pose>,
    /// Which of `poses` each observation was taken at.
    pose_of: Vec<usize>,
    visited: usize,
    used: usize,
    /// Designs flown (the first, and redesigns while too few were usable).
    rounds: usize,
    dropped: Dropped,
    /// Segments cut to their part on the surface.
    trimmed: usize,
    duration_s: f64,
    /// reachd's own counters at the end (its last status).
    daemon: serde_json::Value,
}

/// Children of an emulated run, watched while the motion runs.
struct Cell {
    children: Vec<(&'static str, Child)>,
}

impl Cell {
    fn check(&mut self) -> Result<(), String> {
        for (name, c) in &mut self.children {
            if let Ok(Some(s)) = c.try_wait() {
                return Err(format!("{name} exited with {s}"));
            }
        }
        Ok(())
    }

    fn stop(&mut self) {
        while let Some((_, mut c)) = self.children.pop() {
            let _ = terminate(&mut c);
        }
    }
}

fn quat(wxyz: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(wxyz[0], wxyz[1], wxyz[2], wxyz[3]))
}

/// The ports the procedure reads and the control client it drives with.
struct Link {
    status:
        iceoryx2::port::subscriber::Subscriber<iceoryx2::service::ipc::Service, ServoStatus, ()>,
    stripe:
        iceoryx2::port::subscriber::Subscriber<iceoryx2::service::ipc::Service, StripeSample, ()>,
    robot: iceoryx2::port::subscriber::Subscriber<iceoryx2::service::ipc::Service, RobotState, ()>,
    control: ControlClient,
    last: Option<ServoStatus>,
    robots: VecDeque<RobotState>,
    /// Segments cut to the part on the surface (a stripe over an edge).
    trimmed: usize,
    stop: Arc<AtomicBool>,
    _node: iceoryx2::node::Node<iceoryx2::service::ipc::Service>,
}

impl Link {
    fn open(ns: &str) -> Result<Self, String> {
        let node = reach_rt::ipc::node("reach-calibrate").map_err(|e| e.to_string())?;
        let status = service::<ServoStatus>(&node, ns, leaf::STATUS)
            .map_err(|e| e.to_string())?
            .subscriber_builder()
            .buffer_size(128)
            .create()
            .map_err(|e| format!("{e:?}"))?;
        let stripe = service::<StripeSample>(&node, ns, leaf::STRIPE)
            .map_err(|e| e.to_string())?
            .subscriber_builder()
            .buffer_size(128)
            .create()
            .map_err(|e| format!("{e:?}"))?;
        let robot = service::<RobotState>(&node, ns, leaf::ROBOT_STATE)
            .map_err(|e| e.to_string())?
            .subscriber_builder()
            .buffer_size(128)
            .create()
            .map_err(|e| format!("{e:?}"))?;
        let control = ControlClient::connect(ns).map_err(|e| e.to_string())?;
        let stop = Arc::new(AtomicBool::new(false));
        let _ = signal_hook::flag::register(signal_hook::consts::SIGINT, Arc::clone(&stop));
        let _ = signal_hook::flag::register(signal_hook::consts::SIGTERM, Arc::clone(&stop));
        Ok(Self {
            status,
            stripe,
            robot,
            control,
            last: None,
            robots: VecDeque::with_capacity(512),
            trimmed: 0,
            stop,
            _node: node,
        })
    }

    /// Drains status and robot states; the newest status.
    fn poll(&mut self) -> Option<ServoStatus> {
        while let Ok(Some(s)) = self.status.receive() {
            self.last = Some(*s.payload());
        }
        while let Ok(Some(r)) = self.robot.receive() {
            if self.robots.len() == 512 {
                self.robots.pop_front();
            }
            self.robots.push_back(*r.payload());
        }
        self.last
    }

    /// The robot state nearest `stamp_ns` (within 2 ms).
    fn robot_at(&self, stamp_ns: u64) -> Option<RobotState> {
        self.robots
            .iter()
            .min_by_key(|r| r.header.stamp_ns.abs_diff(stamp_ns))
            .filter(|r| r.header.stamp_ns.abs_diff(stamp_ns) <= 2_000_000)
            .copied()
    }

    fn request(
        &self,
        request: &ipc_types::ControlRequest,
    ) -> Result<ipc_types::ControlResponse, String> {
        self.control
            .request(request, Duration::from_secs(5))
            .map_err(|e| e.to_string())
    }

    /// Waits until `done(status)` or `timeout_s` of the daemon's time, with
    /// the cell checked; `Ok(false)` on the timeout.
    fn wait(
        &mut self,
        cell: &mut Option<&mut Cell>,
        timeout_s: f64,
        done: impl Fn(&ServoStatus) -> bool,
    ) -> Result<bool, String> {
        let mut since: Option<u64> = None;
        let wall = Instant::now();
        loop {
            if self.stop.load(Ordering::Acquire) {
                return Err("interrupted".into());
            }
            if let Some(c) = cell.as_deref_mut() {
                c.check()?;
            }
            // A guard against a cell that stops publishing, not a deadline
            // the procedure is judged by.
            if wall.elapsed() > Duration::from_secs(300) {
                return Err("no status from reachd for 300 s".into());
            }
            // Stripe samples taken while waiting are not wanted.
            while let Ok(Some(_)) = self.stripe.receive() {}
            if let Some(s) = self.poll() {
                if done(&s) {
                    return Ok(true);
                }
                let t = s.header.sim_time_ns;
                let start = *since.get_or_insert(t);
                if t.saturating_sub(start) as f64 * 1e-9 > timeout_s {
                    return Ok(false);
                }
            }
            std::thread::sleep(Duration::from_micros(200));
        }
    }

    /// Moves the camera to `target` (base frame) with MoveTo and waits for
    /// it to arrive; `Ok(false)` when it has not within `timeout_s`;
    /// `Err("refused: …")` when reachd refuses.
    fn move_to(
        &mut self,
        cell: &mut Option<&mut Cell>,
        target: &Pose,
        timeout_s: f64,
    ) -> Result<bool, String> {
        let request = ipc_types::MoveTarget {
            position_m: target.1.into(),
            rotation_vector_rad: target.0.scaled_axis().into(),
        }
        .request();
        let answer = self.request(&request)?;
        if answer.accepted != 1 {
            return Err(format!(
                "refused: {}",
                ipc_types::refusal::text(answer.refusal)
            ));
        }
        // A status from before the request may still say Converged.
        let after = answer.status.header.seq;
        self.wait(cell, timeout_s, |s| {
            s.header.seq > after + 1 && converged(s)
        })
    }

    /// The camera pose now (the newest robot state through the nominal
    /// hand–eye) and the surface the daemon's estimate puts in the base
    /// frame.
    fn surface(&mut self, rig: &Rig) -> Result<(Pose, Plane), String> {
        let s = self.poll().ok_or("no status from reachd")?;
        let robot = *self.robots.back().ok_or("no robot state")?;
        let flange = (
            quat(robot.camera_in_world.orientation_wxyz),
            Vector3::from(robot.camera_in_world.position_m),
        );
        let camera = (
            flange.0 * rig.hand_eye_rotation,
            flange.0 * rig.hand_eye_translation_m + flange.1,
        );
        let n_c = Vector3::from(s.normal_in_camera);
        if !(n_c.norm() > 0.5 && s.distance_m > 0.0) {
            return Err("the daemon has no surface estimate: is the stripe on it?".into());
        }
        let normal = Unit::new_normalize(camera.0 * n_c);
        let distance_m = s.distance_m + normal.dot(&camera.1);
        Ok((camera, Plane { normal, distance_m }))
    }

    /// Disarms and waits for the daemon to say so.
    fn disarm(&mut self, cell: &mut Option<&mut Cell>) -> Result<(), String> {
        self.request(&ControlClient::simple(ControlKind::Disarm))?;
        self.wait(cell, 5.0, |s| {
            ServoState::from_u32(s.state) == ServoState::Disarmed
        })?;
        Ok(())
    }

    /// Takes `count` samples at a held pose: each sheet's segment with the
    /// flange pose of the sample's time. `Err(cause)` when a sheet's stripe
    /// is missing, bent or the robot moves.
    fn hold(
        &mut self,
        cell: &mut Option<&mut Cell>,
        count: usize,
        motion: &Motion,
        sheets: usize,
        expect: Option<&State>,
    ) -> Result<Result<Vec<Observation>, &'static str>, String> {
        let mut out = Vec::new();
        let mut taken = 0;
        let mut waited = 0u32;
        let wall = Instant::now();
        while taken < count {
            if let Some(c) = cell.as_deref_mut() {
                c.check()?;
            }
            if wall.elapsed() > Duration::from_secs(300) {
                return Err("no stripe samples for 300 s".into());
            }
            if self.stop.load(Ordering::Acquire) {
                return Err("interrupted".into());
            }
            self.poll();
            let Ok(Some(sample)) = self.stripe.receive() else {
                std::thread::sleep(Duration::from_micros(200));
                continue;
            };
            let sample: &StripeSample = sample.payload();
            self.poll();
            let Some(robot) = self.robot_at(sample.header.stamp_ns) else {
                // Its robot state has not come yet, or was passed over.
                waited += 1;
                if waited > motion.settle_samples {
                    return Ok(Err("robot_moving"));
                }
                continue;
            };
            // Converged is within the servo's tolerance, not at rest: the
            // samples are taken once the head has settled.
            let v = Vector3::from(robot.twist_in_camera.linear_m_s).norm();
            let w = Vector3::from(robot.twist_in_camera.angular_rad_s).norm();
            if v > motion.still_m_s || w > motion.still_rad_s {
                waited += 1;
                if waited > motion.settle_samples {
                    return Ok(Err("robot_moving"));
                }
                continue;
            }
            let flange = (
                quat(robot.camera_in_world.orientation_wxyz),
                Vector3::from(robot.camera_in_world.position_m),
            );
            for s in 0..sheets {
                let Some(points) = sample.sheets.get(s).and_then(|p| p.points()) else {
                    return Ok(Err("stripe_missing"));
                };
                let pts: Vec<[f64; 2]> = points
                    .iter()
                    .filter(|p| p.intensity > 0.0)
                    .map(|p| [f64::from(p.u), f64::from(p.v)])
                    .collect();
                let Some(whole) = segment(&pts) else {
                    return Ok(Err("stripe_missing"));
                };
                // Over an edge onto another face: the piece on the surface,
                // where the rig as known puts it.
                let seg = if whole.rms_px <= motion.max_segment_rms_px {
                    whole
                } else {
                    let on = expect.and_then(|state| {
                        let line = state.predicted_line(&Observation {
                            flange_rotation: flange.0,
                            flange_translation_m: flange.1,
                            sheet: sample.sheets[s].sheet_id as usize,
                            ends_px: [[0.0; 2]; 2],
                        })?;
                        on_surface(&pts, &line, motion.max_segment_rms_px)
                    });
                    let Some(piece) = on else {
                        return Ok(Err("not_flat"));
                    };
                    self.trimmed += 1;
                    piece
                };
                out.push(Observation {
                    flange_rotation: flange.0,
                    flange_translation_m: flange.1,
                    sheet: sample.sheets[s].sheet_id as usize,
                    ends_px: seg.ends_px,
                });
            }
            taken += 1;
        }
        Ok(Ok(out))
    }
}

fn converged(s: &ServoStatus) -> bool {
    ServoState::from_u32(s.state) == ServoState::Converged
}

/// The camera pose that looks squarely at the middle of the stripes
/// collected (their segments' ends triangulated by `state`'s rig: the
/// surface they showed) from `distance_m`, in the base frame; `None`
/// without a point.
fn working_pose(state: &State, collected: &Collected, distance_m: f64) -> Option<Pose> {
    let k = state.rig.intrinsics;
    let (mut sum, mut count) = (Vector3::zeros(), 0usize);
    for o in &collected.observations {
        let a = state.rig.sheets.get(o.sheet)?;
        let rc = o.flange_rotation * state.rig.hand_eye_rotation;
        let tc = o.flange_rotation * state.rig.hand_eye_translation_m + o.flange_translation_m;
        for e in &o.ends_px {
            let ray = Vector3::new((e[0] - k[2]) / k[0], (e[1] - k[3]) / k[1], 1.0);
            let along = a.dot(&ray);
            if along > 1e-9 {
                sum += rc * (ray / along) + tc;
                count += 1;
            }
        }
    }
    if count == 0 {
        return None;
    }
    let middle = sum / count as f64;
    let n = state.plane.normal.into_inner();
    // The surface's foot of the middle, and the turn that brings the
    // optical axis of the first pose along the normal.
    let middle = middle - n * (n.dot(&middle) - state.plane.distance_m);
    let first = collected.observations.first()?;
    let r0 = first.flange_rotation * state.rig.hand_eye_rotation;
    let turn = UnitQuaternion::rotation_between(&(r0 * Vector3::z()), &n)?;
    let pose = (turn * r0, middle - n * distance_m);
    pose.1.iter().all(|c| c.is_finite()).then_some(pose)
}

/// Flies the camera from `from` to `to` by steps of at most 20° and 10 cm,
/// looking after each that the stripes are still there (by `state`);
/// a step that loses them is undone and ends it. The pose it ends at.
fn fly_to(
    link: &mut Link,
    cell: &mut Option<&mut Cell>,
    from: &Pose,
    to: &Pose,
    motion: &Motion,
    sheets: usize,
    state: &State,
) -> Result<Pose, String> {
    let angle = (from.0.inverse() * to.0).angle();
    let dist = (to.1 - from.1).norm();
    let steps = ((angle / 0.35).max(dist / 0.1).ceil() as usize).max(1);
    let mut at = *from;
    for k in 1..=steps {
        let f = k as f64 / steps as f64;
        let next = (from.0.slerp(&to.0, f), from.1 + (to.1 - from.1) * f);
        if !link.move_to(cell, &next, motion.reach_timeout_s)? {
            return Err("the move to the working pose did not converge".into());
        }
        link.disarm(cell)?;
        if let Err(why) = link.hold(cell, 1, motion, sheets, Some(state))? {
            eprintln!("reach calibrate: to the working pose: {why}; stepped back");
            if !link.move_to(cell, &at, motion.reach_timeout_s)? {
                return Err("could not step back".into());
            }
            link.disarm(cell)?;
            return Ok(at);
        }
        at = next;
    }
    Ok(at)
}

/// Flies the motion: the working pose first (the configured goal), then
/// the designed poses; returns what was collected and the nominal state
/// the design used.
fn fly(
    link: &mut Link,
    mut cell: Option<&mut Cell>,
    config: &DaemonConfig,
    motion: &Motion,
    request: &Request,
) -> Result<(Collected, State), String> {
    let rig = nominal_rig(config)?;
    let sheets = rig.sheets.len();
    // The daemon's first samples: refused to arm until it has one.
    let first = link.wait(&mut cell, 30.0, |s| {
        !matches!(
            ServoState::from_u32(s.state),
            ServoState::Starting | ServoState::WaitingForSensor
        )
    })?;
    if !first {
        return Err("reachd has no usable stripe: is the stripe on the surface?".into());
    }
    let start_sim = link.last.map_or(0, |s| s.header.sim_time_ns);
    // Refused when a stripe where the head starts is not on one plane (a
    // stripe too short to measure there may still grow on the approach).
    if let Err("not_flat") = link.hold(&mut cell, 1, motion, sheets, None)? {
        return Err(
            "refusing to start: at the start a stripe is not on one plane (point the head \
             at a flat surface, every stripe on it)"
                .into(),
        );
    }
    // The working pose: the head stepped along its optical axis toward
    // the surface (orientation kept, so the stripes stay where they are on
    // it) until the nominal rig puts it near the configured goal distance;
    // a step after which a stripe is missing or bent is undone and ends
    // the approach. The nominal rig's depths may be off by tens of per
    // cent (a sheet a few degrees off): the approach goes by steps and
    // looks after each one.
    let r_goal = config.servo.goal.distance_m;
    for _ in 0..8 {
        let (camera, plane) = link.surface(&rig)?;
        let n = plane.normal.into_inner();
        let r_now = plane.distance_m - n.dot(&camera.1);
        if r_now <= 1.1 * r_goal {
            break;
        }
        let axis = camera.0 * Vector3::z();
        let along = n.dot(&axis);
        if along < 0.3 {
            break;
        }
        let step = (r_now - r_goal).min(0.1) / along;
        let next = (camera.0, camera.1 + axis * step);
        if !link.move_to(&mut cell, &next, motion.reach_timeout_s)? {
            return Err("the approach to the surface did not converge".into());
        }
        link.disarm(&mut cell)?;
        if link.hold(&mut cell, 1, motion, sheets, None)?.is_err() {
            // The stripe left the surface: back to where it was on it.
            if !link.move_to(&mut cell, &camera, motion.reach_timeout_s)? {
                return Err("the approach could not step back".into());
            }
            link.disarm(&mut cell)?;
            break;
        }
        let after = link.last.map_or(0, |s| s.header.seq);
        link.wait(&mut cell, 1.0, |s| {
            s.header.seq > after + 10 && s.distance_m > 0.0
        })?;
    }
    let (camera, plane) = link.surface(&rig)?;
    let nominal = State { rig, plane };
    link.disarm(&mut cell)?;
    let prior = prior_std(&nominal);
    // Tilts move the stripes by about r·tilt on the surface: kept within
    // 5 cm at the working distance.
    let reach_at = |state: &State, camera: &Pose| -> Reach {
        let r = state.plane.distance_m - state.plane.normal.dot(&camera.1);
        Reach {
            tilt_rad: motion.reach.tilt_rad.min(0.05 / r.max(1e-3)),
            steps: 5,
            ..motion.reach
        }
    };
    let mut camera = camera;
    let mut reach = reach_at(&nominal, &camera);
    let mut collected = Collected {
        observations: Vec::new(),
        poses: Vec::new(),
        pose_of: Vec::new(),
        visited: 0,
        used: 0,
        rounds: 0,
        dropped: Dropped::default(),
        trimmed: 0,
        duration_s: 0.0,
        daemon: serde_json::Value::Null,
    };
    // The motion is flown in rounds. The first is designed on the nominal
    // rig, whose predictions may be tens of pixels off: half the reach,
    // the stripes kept well inside the image. After each round the rig is
    // solved from what was taken (poses whose residuals say their stripes
    // were on another face dropped), the head is moved to the working pose
    // that rig gives (at most twice), and the next round is designed on
    // that estimate about it, counting the information of the poses
    // already used. A pose whose stripe went missing or off the surface
    // rules out the candidates that go at least as far its way. It ends
    // when enough poses were used, four times `--poses` were visited, or
    // no candidate is left.
    let norm = motion.reach;
    let scale = |o: &Offset| -> [f64; 6] {
        let s = [
            norm.tilt_rad,
            norm.tilt_rad,
            norm.roll_rad,
            norm.lateral_m,
            norm.lateral_m,
            norm.depth_m,
        ];
        std::array::from_fn(|k| o[k] / s[k].max(1e-9))
    };
    let beyond = |g: &[f64; 6], f: &[f64; 6]| {
        let ff: f64 = f.iter().map(|x| x * x).sum();
        let gf: f64 = g.iter().zip(f).map(|(x, y)| x * y).sum();
        ff > 1e-9 && gf >= 0.8 * ff
    };
    let mut estimate = nominal.clone();
    let mut tried: Vec<[f64; 6]> = Vec::new();
    let mut failed: Vec<[f64; 6]> = Vec::new();
    let mut taken: Vec<Pose> = Vec::new();
    let batch = (request.poses / 3).max(6);
    let mut relocations = 0;
    // Poses to use: `--poses`, and after a move to a new working pose two
    // thirds as many again about it (at most twice `--poses` in all).
    let mut to_use = request.poses;
    while collected.used < to_use && collected.visited < 4 * request.poses {
        collected.rounds += 1;
        let first = collected.rounds == 1;
        eprintln!(
            "reach calibrate: round {}: tilts to {:.3} rad, rolls to {:.3} rad",
            collected.rounds, reach.tilt_rad, reach.roll_rad
        );
        let (round_reach, image) = if first {
            (
                Reach {
                    tilt_rad: reach.tilt_rad / 2.0,
                    roll_rad: reach.roll_rad / 2.0,
                    depth_m: reach.depth_m / 2.0,
                    lateral_m: reach.lateral_m / 2.0,
                    steps: reach.steps,
                },
                Image {
                    margin_px: 4.0 * motion.image.margin_px,
                    ..motion.image
                },
            )
        } else {
            (reach, motion.image)
        };
        let mut offsets = Vec::new();
        let fresh: Vec<Pose> = candidates_with_offsets(&estimate, &camera, &round_reach)
            .into_iter()
            .filter_map(|(p, o)| {
                let g = scale(&o);
                let new = !tried
                    .iter()
                    .any(|t| t.iter().zip(&g).all(|(a, b)| (a - b).abs() < 1e-6));
                (new && !failed.iter().any(|f| beyond(&g, f))).then(|| {
                    offsets.push(g);
                    p
                })
            })
            .collect();
        let poses = design_after(
            &estimate,
            &fresh,
            &image,
            batch.min(to_use - collected.used),
            &prior,
            &taken,
        );
        if poses.is_empty() {
            break;
        }
        // A pose chosen again counts as more samples there.
        let mut visits: Vec<(Pose, usize)> = Vec::new();
        for p in poses {
            match visits.iter_mut().find(|(q, _)| q.0 == p.0 && q.1 == p.1) {
                Some((_, k)) => *k += 1,
                None => visits.push((p, 1)),
            }
        }
        for (k, (pose, times)) in visits.iter().enumerate() {
            let g = fresh
                .iter()
                .position(|q| q.0 == pose.0 && q.1 == pose.1)
                .map_or([0.0; 6], |i| offsets[i]);
            tried.push(g);
            collected.visited += 1;
            eprintln!(
                "reach calibrate: round {}, pose {}/{} (used {}, dropped {}): tilt {:+.2} {:+.2}, \
                 roll {:+.2} of its reach, across {:+.2} {:+.2}, along {:+.2}",
                collected.rounds,
                k + 1,
                visits.len(),
                collected.used,
                collected.visited - 1 - collected.used,
                g[0],
                g[1],
                g[2],
                g[3],
                g[4],
                g[5]
            );
            let target = (
                pose.0 * estimate.rig.hand_eye_rotation,
                pose.0 * estimate.rig.hand_eye_translation_m + pose.1,
            );
            match link.move_to(&mut cell, &target, motion.reach_timeout_s) {
                Ok(true) => {}
                Ok(false) => {
                    collected.dropped.not_reached += 1;
                    link.disarm(&mut cell)?;
                    continue;
                }
                Err(e) if e.starts_with("refused") => {
                    collected.dropped.refused += 1;
                    continue;
                }
                Err(e) => return Err(e),
            }
            match link.hold(
                &mut cell,
                request.hold_samples * times,
                motion,
                sheets,
                Some(&estimate),
            )? {
                Ok(obs) if !obs.is_empty() => {
                    collected.used += 1;
                    collected
                        .poses
                        .push((obs[0].flange_rotation, obs[0].flange_translation_m));
                    collected
                        .pose_of
                        .extend(std::iter::repeat_n(collected.poses.len() - 1, obs.len()));
                    collected.observations.extend(obs);
                    taken.push(*pose);
                }
                Err("not_flat") => {
                    collected.dropped.not_flat += 1;
                    failed.push(g);
                }
                Err("robot_moving") => collected.dropped.robot_moving += 1,
                Ok(_) | Err(_) => {
                    collected.dropped.stripe_missing += 1;
                    failed.push(g);
                }
            }
            link.disarm(&mut cell)?;
        }
        // The next round's design: the rig as solved so far, when the
        // data fit it.
        if let Some(sol) = solve_clean(&estimate, &mut collected, &mut taken)
            && sol.rms_px < motion.max_segment_rms_px
        {
            estimate = sol.state;
            // The working pose again, by the rig as solved (the nominal
            // one's depths and tilts may be far off): looking squarely at
            // the middle of what the stripes showed of the surface, from
            // the goal distance. The next rounds are designed about it.
            if relocations < 2
                && let Some(work) =
                    working_pose(&estimate, &collected, config.servo.goal.distance_m)
            {
                let (da, dp) = (
                    (camera.0.inverse() * work.0).angle(),
                    (work.1 - camera.1).norm(),
                );
                if da > 3f64.to_radians() || dp > 0.02 {
                    relocations += 1;
                    eprintln!(
                        "reach calibrate: to the working pose by the rig as solved: {:.1}°, {:.1} mm",
                        da.to_degrees(),
                        dp * 1e3
                    );
                    let at = fly_to(link, &mut cell, &camera, &work, motion, sheets, &estimate)?;
                    if at != camera {
                        camera = at;
                        to_use = (collected.used + 2 * request.poses / 3)
                            .clamp(to_use, 2 * request.poses);
                        reach = reach_at(&estimate, &camera);
                        tried.clear();
                        failed.clear();
                    }
                }
            }
        }
    }
    if let Some(sol) = solve_clean(&estimate, &mut collected, &mut taken) {
        estimate = sol.state;
    }
    let end_sim = link.last.map_or(start_sim, |s| s.header.sim_time_ns);
    collected.duration_s = end_sim.saturating_sub(start_sim) as f64 * 1e-9;
    collected.trimmed = link.trimmed;
    if let Some(c) = link.last.map(|s| s.counters) {
        collected.daemon = serde_json::json!({
            "ticks": c.ticks,
            "samples_used": c.samples_used,
            "rejected_profile": c.rejected_profile,
            "stale_ticks": c.stale_ticks,
            "halts": c.halts,
            "loop_heap_allocations": c.loop_heap_allocations,
        });
    }
    // The last estimate starts the final solve.
    Ok((collected, estimate))
}

/// Solves from `start` with the poses whose residuals are many times the
/// others' (a straight stripe on another face than the surface) dropped,
/// counted as `off_surface`, and solved again; `None` with fewer than 6
/// poses or no solution. `taken` (the designed poses used, one per pose)
/// loses the same poses.
fn solve_clean(
    start: &State,
    collected: &mut Collected,
    taken: &mut Vec<Pose>,
) -> Option<Solution> {
    for _ in 0..3 {
        if collected.used < 6 {
            return None;
        }
        let sol = solve_all(start, &collected.observations).ok()?;
        let poses = collected.poses.len();
        let mut ss = vec![0.0; poses];
        let mut rows = vec![0usize; poses];
        for (i, &p) in collected.pose_of.iter().enumerate() {
            for k in 0..reach_calib::model::ROWS_PER_OBSERVATION {
                let e = sol.residuals[reach_calib::model::ROWS_PER_OBSERVATION * i + k];
                ss[p] += e * e;
                rows[p] += 1;
            }
        }
        let rms: Vec<f64> = ss
            .iter()
            .zip(&rows)
            .map(|(s, &n)| (s / n.max(1) as f64).sqrt())
            .collect();
        let mut sorted = rms.clone();
        sorted.sort_by(f64::total_cmp);
        let limit = (10.0 * sorted[sorted.len() / 2]).max(0.2);
        let off: Vec<bool> = rms.iter().map(|&r| r > limit).collect();
        let dropped = off.iter().filter(|&&o| o).count();
        if dropped == 0 {
            return Some(sol);
        }
        // Renumbered without the poses dropped.
        let mut new_index = vec![usize::MAX; poses];
        let mut next = 0;
        for p in 0..poses {
            if !off[p] {
                new_index[p] = next;
                next += 1;
            }
        }
        let mut observations = Vec::new();
        let mut pose_of = Vec::new();
        for (o, &p) in collected.observations.iter().zip(&collected.pose_of) {
            if !off[p] {
                observations.push(*o);
                pose_of.push(new_index[p]);
            }
        }
        let keep = |v: &mut Vec<Pose>| {
            let mut k = 0;
            v.retain(|_| {
                k += 1;
                !off.get(k - 1).copied().unwrap_or(false)
            });
        };
        keep(&mut collected.poses);
        keep(taken);
        collected.observations = observations;
        collected.pose_of = pose_of;
        collected.used -= dropped;
        collected.dropped.off_surface += u32::try_from(dropped).unwrap_or(u32::MAX);
    }
    None
}

/// Solves from the nominal state and perturbed starts: first for the
/// estimate and the residuals' size, then again at that noise for the
/// bounds.
fn solve_all(nominal: &State, obs: &[Observation]) -> Result<Solution, String> {
    let mut starts = vec![nominal.clone()];
    for k in 0..4 {
        let mut s = nominal.clone();
        let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
        for c in 0..4 {
            s.rig.intrinsics[c] *= 1.0 + sign * 0.05 * if c < 2 { 1.0 } else { 0.0 };
        }
        let axis = [Vector3::x(), Vector3::y(), Vector3::z(), Vector3::x()][k];
        s.rig.hand_eye_rotation *= UnitQuaternion::from_scaled_axis(axis * (sign * 0.03));
        starts.push(s);
    }
    let first = solve(&starts, obs, &Options::default()).map_err(|e| format!("{e:?}"))?;
    let options = Options {
        noise_px: first.rms_px.max(1e-3),
        ..Options::default()
    };
    solve(&[first.state], obs, &options).map_err(|e| format!("{e:?}"))
}

/// The errors against the emulator's true rig, each in units of its bound.
fn against_truth(scenario: &Scenario, sol: &Solution) -> serde_json::Value {
    let sheets = scenario.true_sheets();
    let mut rows = Vec::new();
    let e = &sol.state;
    let lay = e.layout();
    for (j, spec) in sheets.iter().enumerate() {
        let Ok(t) = reach_core::sheet::LightSheet::from_spec(spec, "sheet") else {
            continue;
        };
        let a_true = t.normal / t.z0;
        let a = e.rig.sheets[j];
        let angle = a.angle(&a_true).to_degrees();
        let z0 = ((1.0 / a.norm()) / (1.0 / a_true.norm()) - 1.0) * 100.0;
        let sigmas: Vec<Option<f64>> = (0..3)
            .map(|c| sol.std[3 * j + c].map(|s| (a[c] - a_true[c]).abs() / s))
            .collect();
        rows.push(serde_json::json!({
            "name": format!("sheet[{j}]"), "normal_error_deg": angle,
            "z0_error_percent": z0, "errors_in_bounds": sigmas,
        }));
    }
    let he = scenario.true_hand_eye();
    let (r_t, p_t) = (quat(he.rotation_wxyz), Vector3::from(he.translation_m));
    let d_rot = (r_t.inverse() * e.rig.hand_eye_rotation).scaled_axis();
    let d_p = e.rig.hand_eye_translation_m - p_t;
    let k_t = scenario.camera.intrinsics;
    let k_err: Vec<f64> = (0..4)
        .map(|c| (e.rig.intrinsics[c] - k_t[c]) / k_t[c] * 100.0)
        .collect();
    let in_bounds = |k: usize, err: f64| sol.std[k].map(|s| err.abs() / s);
    let worst = (0..lay.plane_normal())
        .filter_map(|k| {
            let err = if k < lay.rotation() {
                let j = k / 3;
                let spec = &sheets[j];
                let t = reach_core::sheet::LightSheet::from_spec(spec, "sheet").ok()?;
                e.rig.sheets[j][k % 3] - (t.normal / t.z0)[k % 3]
            } else if k < lay.translation() {
                d_rot[k - lay.rotation()]
            } else if k < lay.intrinsics() {
                d_p[k - lay.translation()]
            } else {
                e.rig.intrinsics[k - lay.intrinsics()] - k_t[k - lay.intrinsics()]
            };
            in_bounds(k, err)
        })
        .fold(0.0_f64, f64::max);
    serde_json::json!({
        "sheets": rows,
        "hand_eye_rotation_error_deg": d_rot.norm().to_degrees(),
        "hand_eye_translation_error_mm": d_p.norm() * 1e3,
        "intrinsics_error_percent": k_err,
        "worst_error_in_bounds": worst,
    })
}

/// The residual histogram, for people.
fn residual_png(path: &Path, sol: &Solution) -> Result<(), String> {
    use plotters::prelude::*;
    if !reach_launcher::fonts::register_plot_font() {
        return Err("no TrueType font for the labels".into());
    }
    let r: Vec<f64> = sol.residuals.iter().copied().collect();
    let lim = r.iter().fold(0.0_f64, |m, x| m.max(x.abs())).max(1e-3);
    let bins = 60usize;
    let mut counts = vec![0u32; bins];
    for x in &r {
        let k = (((x + lim) / (2.0 * lim)) * bins as f64).floor() as usize;
        counts[k.min(bins - 1)] += 1;
    }
    let top = f64::from(counts.iter().copied().max().unwrap_or(1));
    let root = BitMapBackend::new(path, (800, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "segment-end residuals: {} rows, RMS {:.4} px",
                r.len(),
                sol.rms_px
            ),
            ("sans-serif", 20),
        )
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(-lim..lim, 0.0..top * 1.05)
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc("residual, px")
        .y_desc("count")
        .draw()
        .map_err(|e| e.to_string())?;
    let w = 2.0 * lim / bins as f64;
    chart
        .draw_series(counts.iter().enumerate().map(|(k, c)| {
            let x0 = -lim + k as f64 * w;
            Rectangle::new([(x0, 0.0), (x0 + w, f64::from(*c))], BLUE.filled())
        }))
        .map_err(|e| e.to_string())?;
    root.present().map_err(|e| e.to_string())
}

/// Solves and writes the outputs; the exit code.
fn finish(
    request: &Request,
    collected: &Collected,
    nominal: &State,
    scenario: Option<&Scenario>,
    wall_s: f64,
) -> Result<ExitCode, (u8, String)> {
    let out = &request.out;
    let procedure = serde_json::json!({
        "poses_designed": request.poses,
        "poses_visited": collected.visited,
        "poses_used": collected.used,
        "design_rounds": collected.rounds,
        "dropped": collected.dropped,
        "segments": collected.observations.len(),
        "segments_trimmed_at_edges": collected.trimmed,
        "duration_s": collected.duration_s,
        "wall_s": wall_s,
        "reachd": collected.daemon,
    });
    let write = |name: &str, text: &str| {
        std::fs::write(out.join(name), text)
            .map_err(|e| (3, format!("{}: {e}", out.join(name).display())))
    };
    let solved = if collected.used < 6 {
        Err(format!(
            "only {} of {} poses were usable (dropped: {:?}); too few to calibrate",
            collected.used, collected.visited, collected.dropped
        ))
    } else {
        solve_all(nominal, &collected.observations)
    };
    let sol = match solved {
        Ok(s) => s,
        Err(why) => {
            let report = serde_json::json!({ "procedure": procedure, "error": why });
            write(
                "report.json",
                &serde_json::to_string_pretty(&report).unwrap_or_default(),
            )?;
            eprintln!("reach calibrate: {why}; no calibration.toml written");
            return Ok(ExitCode::from(EXIT_NOT_CALIBRATED));
        }
    };
    let mut report = reach_calib::report::report_json(&sol);
    report["procedure"] = procedure;
    report["poses"] = collected
        .poses
        .iter()
        .map(|(r, t)| {
            let q = r.quaternion();
            serde_json::json!({
                "flange_rotation_wxyz": [q.w, q.i, q.j, q.k],
                "flange_translation_m": [t.x, t.y, t.z],
            })
        })
        .collect();
    if let Some(s) = scenario {
        report["emulator_truth"] = against_truth(s, &sol);
    }
    let toml = reach_calib::report::calibration_toml(&sol);
    report["calibration_toml"] = serde_json::Value::Bool(toml.is_ok());
    write(
        "report.json",
        &serde_json::to_string_pretty(&report).unwrap_or_default(),
    )?;
    if let Err(e) = residual_png(&out.join("residuals.png"), &sol) {
        eprintln!("reach calibrate: residuals.png not written: {e}");
    }
    let mut text = format!(
        "reach calibrate: {} poses used of {} visited, {} segments, residual RMS {:.4} px, {:.1} s\n",
        collected.used,
        collected.visited,
        collected.observations.len(),
        sol.rms_px,
        collected.duration_s
    );
    for (k, name) in sol.names.iter().enumerate() {
        match sol.std[k] {
            Some(s) => {
                let _ = writeln!(text, "  {name:<28} bound {s:.3e}");
            }
            None => {
                let _ = writeln!(text, "  {name:<28} NOT DETERMINED");
            }
        }
    }
    match &toml {
        Ok(t) => {
            write("calibration.toml", t)?;
            let _ = writeln!(text, "written: {}", out.join("calibration.toml").display());
        }
        Err(e) => {
            let _ = writeln!(text, "no calibration.toml: {e}");
        }
    }
    write("report.txt", &text)?;
    print!("{text}");
    Ok(if toml.is_ok() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(EXIT_NOT_CALIBRATED)
    })
}

fn motion_for(width: u32, height: u32) -> Motion {
    Motion {
        reach: Reach {
            tilt_rad: 0.2,
            roll_rad: 0.4,
            depth_m: 0.04,
            lateral_m: 0.03,
            steps: 3,
        },
        image: Image {
            width: f64::from(width),
            height: f64::from(height),
            half_length_px: 120.0,
            margin_px: 20.0,
        },
        reach_timeout_s: 8.0,
        max_segment_rms_px: 1.0,
        still_m_s: 0.5e-3,
        still_rad_s: 2e-3,
        settle_samples: 5000,
    }
}

/// `--image WIDTHxHEIGHT`: both from 16 to 65536 pixels.
pub fn parse_image(text: &str) -> Result<(u32, u32), String> {
    let bad = || format!("--image: `{text}` is not WIDTHxHEIGHT in pixels (e.g. 1280x1024)");
    let (w, h) = text.split_once(['x', 'X']).ok_or_else(bad)?;
    let (w, h): (u32, u32) = (
        w.trim().parse().map_err(|_| bad())?,
        h.trim().parse().map_err(|_| bad())?,
    );
    if !(16..=65536).contains(&w) || !(16..=65536).contains(&h) {
        return Err(bad());
    }
    Ok((w, h))
}

/// `reach calibrate`.
pub fn run(request: &Request) -> Result<ExitCode, (u8, String)> {
    std::fs::create_dir_all(&request.out)
        .map_err(|e| (3, format!("{}: {e}", request.out.display())))?;
    if request.poses < 6 || request.poses > 200 {
        return Err((2, "--poses: between 6 and 200".into()));
    }
    if request.hold_samples == 0 || request.hold_samples > 1000 {
        return Err((2, "--hold-samples: between 1 and 1000".into()));
    }
    let wall = Instant::now();
    match &request.scenario {
        Some(name) => emulated(request, name, wall),
        None => live(request, wall),
    }
}

/// On a running cell: the nominal rig from reachd's config, the motion
/// through its control service.
fn live(request: &Request, wall: Instant) -> Result<ExitCode, (u8, String)> {
    let (config, _) =
        DaemonConfig::load(request.config.as_deref()).map_err(|e| (2, e.to_string()))?;
    let ns = reach_rt::ipc::resolve_namespace(request.namespace.as_deref(), &config.namespace);
    let mut link = Link::open(&ns).map_err(|e| (3, e))?;
    // The camera's image size (`--image`).
    let motion = motion_for(request.image.0, request.image.1);
    let (collected, nominal) =
        fly(&mut link, None, &config, &motion, request).map_err(|e| (3, e))?;
    finish(
        request,
        &collected,
        &nominal,
        None,
        wall.elapsed().as_secs_f64(),
    )
}

/// The emulated cell of `scenario` (as `reach demo` runs it, lockstep),
/// reachd configured with the scenario's nominal rig.
fn emulated(request: &Request, name: &str, wall: Instant) -> Result<ExitCode, (u8, String)> {
    let scenario = Scenario::load(name, request.seed).map_err(|e| (2, e.to_string()))?;
    let ns = format!(
        "calib{}x{}",
        std::process::id(),
        wall.elapsed().as_nanos() % 1_000_000
    );
    let config = daemon_config::calibration_config(&scenario, &ns).map_err(|e| (2, e))?;
    let dir = &request.out;
    let config_path = dir.join("reachd.toml");
    std::fs::write(&config_path, reach_rt::config::to_toml(&config))
        .map_err(|e| (3, e.to_string()))?;
    let scenario_path = dir.join("scenario.toml");
    std::fs::write(
        &scenario_path,
        toml::to_string(&scenario).map_err(|e| (3, e.to_string()))?,
    )
    .map_err(|e| (3, e.to_string()))?;
    let reachd = sibling("reachd")?;
    let sim_bin = sibling("reach-sim")?;
    let mut cell = Cell {
        children: Vec::new(),
    };
    let daemon = spawn(
        &reachd,
        &["--config", config_path.to_str().unwrap_or_default()],
        &dir.join("reachd.log"),
    )?;
    cell.children.push(("reachd", daemon));
    let result = (|| {
        let mut link = Link::open(&ns).map_err(|e| (3, e))?;
        // Long enough for any motion: the procedure ends the run.
        let mut long = scenario.clone();
        long.duration_s = 3600.0;
        let long_path = dir.join("scenario-run.toml");
        std::fs::write(
            &long_path,
            toml::to_string(&long).map_err(|e| (3, e.to_string()))?,
        )
        .map_err(|e| (3, e.to_string()))?;
        let sim = spawn(
            &sim_bin,
            &[
                "--scenario",
                long_path.to_str().unwrap_or_default(),
                "--namespace",
                &ns,
            ],
            &dir.join("reach-sim.log"),
        )?;
        cell.children.push(("reach-sim", sim));
        let motion = motion_for(scenario.camera.image_size[0], scenario.camera.image_size[1]);
        let flown = fly(&mut link, Some(&mut cell), &config, &motion, request);
        cell.stop();
        let (collected, nominal) =
            flown.map_err(|e| (3, format!("{e}; logs in {}", dir.display())))?;
        finish(
            request,
            &collected,
            &nominal,
            Some(&scenario),
            wall.elapsed().as_secs_f64(),
        )
    })();
    cell.stop();
    result
}

#[cfg(test)]
mod tests {
    use super::parse_image;

    #[test]
    fn the_image_size_is_width_by_height_and_a_bad_one_is_named() {
        assert_eq!(parse_image("1280x1024"), Ok((1280, 1024)));
        assert_eq!(parse_image("640X480"), Ok((640, 480)));
        for bad in [
            "640",
            "x480",
            "640x",
            "0x480",
            "640x480x3",
            "-1x5",
            "99999x10",
        ] {
            let e = parse_image(bad).expect_err(bad);
            assert!(e.starts_with("--image:") && e.contains(bad), "{e}");
        }
    }
}
