//! reach-sim's library: scenarios, the scene renderer, the robot, and the
//! `Simulator` that ties them into one frame-by-frame emulator of the
//! camera-laser head on a robot (architecture.md, reach-sim).
//!
//! The binary publishes what `Simulator` produces over iceoryx2; the
//! in-process closed-loop tests and the benchmarks drive it directly.

pub mod camera;
pub mod head;
pub mod metrics;
pub mod rng;
pub mod robot;
pub mod scenario;
pub mod scene;

use core::time::Duration;
use ipc_types::{Header, MAX_POINTS, Pose, RobotState, SimTruth, StripePoint, StripeSample, Twist};
use nalgebra::{UnitQuaternion, Vector3};
use rng::Rng;
use robot::{Command, Robot};
use scenario::{Scenario, World};
use scene::{Peak, Renderer};

/// Why a simulator could not start.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    /// The scenario is invalid.
    #[error(transparent)]
    Config(#[from] reach_config::ConfigError),
    /// The stripe is not on the grasping face at the start pose.
    #[error(
        "at the start pose sheet {sheet} shows {points} stripe points on the grasping face (need at least {needed}): move the start so the stripe is visible"
    )]
    StripeNotVisible {
        /// Sheet index.
        sheet: usize,
        /// Points seen.
        points: usize,
        /// Points needed.
        needed: usize,
    },
}

/// Fewest grasping-face stripe points a start pose must show per sheet.
pub const MIN_START_POINTS: usize = 8;

/// The emulator state: robot pose, renderer, noise stream, clock.
#[derive(Debug, Clone)]
pub struct Simulator {
    scenario: Scenario,
    world: World,
    robot: Robot,
    renderer: Renderer,
    rng: Rng,
    encoder_rng: Rng,
    peaks: Vec<Peak>,
    /// Fewest points any sheet put on the grasping face in the last frame.
    on_face: usize,
    tick: u64,
    dt_ns: u64,
    goal_features: Vec<[f64; 2]>,
    /// With `[object.motion]`: the faces and the grasping face's plane as
    /// built (at t = 0), which each step displaces to the object's pose now.
    still: Option<(Vec<scene::Face>, Vector3<f64>, f64)>,
}

fn pose_of(q: &UnitQuaternion<f64>, c: &Vector3<f64>) -> Pose {
    let q = q.quaternion();
    Pose {
        orientation_wxyz: [q.w, q.i, q.j, q.k],
        position_m: (*c).into(),
    }
}

impl Simulator {
    /// Builds the scene and places the robot at the start pose.
    pub fn new(scenario: Scenario) -> Result<Self, SimError> {
        scenario.validate()?;
        let world = scenario.world()?;
        let (q0, c0) = world.start;
        let robot = Robot::new(scenario.robot, q0, c0);
        let goal_features = scenario.goal_features(&world);
        let dt_ns = (1e9 / scenario.control.rate_hz).round() as u64;
        let mut sim = Self {
            rng: Rng::new(scenario.seed),
            encoder_rng: Rng::new(scenario.seed ^ 0xe4c0_de00),
            scenario,
            world,
            robot,
            renderer: Renderer::default(),
            peaks: Vec::with_capacity(MAX_POINTS),
            on_face: 0,
            tick: 0,
            dt_ns,
            goal_features,
            still: None,
        };
        if sim.scenario.object.motion.is_some() {
            let w = &sim.world;
            sim.still = Some((w.faces.clone(), w.face_normal, w.face_offset));
        }
        for sheet in 0..sim.world.sheets.len() {
            let points = sim
                .render_sheet_noise_free(sheet)
                .iter()
                .filter(|p| p.face == 0)
                .count();
            if points < MIN_START_POINTS {
                return Err(SimError::StripeNotVisible {
                    sheet,
                    points,
                    needed: MIN_START_POINTS,
                });
            }
        }
        Ok(sim)
    }

    /// The scenario.
    #[must_use]
    pub const fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// The built scene.
    #[must_use]
    pub const fn world(&self) -> &World {
        &self.world
    }

    /// The robot.
    #[must_use]
    pub const fn robot(&self) -> &Robot {
        &self.robot
    }

    /// Ticks advanced so far.
    #[must_use]
    pub const fn tick(&self) -> u64 {
        self.tick
    }

    /// Sim time now, ns.
    #[must_use]
    pub const fn time_ns(&self) -> u64 {
        self.tick * self.dt_ns
    }

    /// Control period, ns.
    #[must_use]
    pub const fn period_ns(&self) -> u64 {
        self.dt_ns
    }

    /// Goal features per sheet.
    #[must_use]
    pub fn goal_features(&self) -> &[[f64; 2]] {
        &self.goal_features
    }

    /// How many sim steps one wall-clock tick of `real_period` covers: in
    /// realtime, `time_scale` times the period over the sim step (at least
    /// one); in lockstep, one.
    #[must_use]
    pub fn steps_per_tick(&self, realtime: bool, time_scale: f64, real_period: Duration) -> u64 {
        if realtime {
            (time_scale * real_period.as_secs_f64() / (self.period_ns() as f64 * 1e-9))
                .max(1.0)
                .round() as u64
        } else {
            1
        }
    }

    /// Renders one sheet without noise at the current pose (for tests and checks).
    pub fn render_sheet_noise_free(&mut self, sheet: usize) -> Vec<Peak> {
        let mut out = Vec::new();
        self.render_sheet(sheet, false, &mut out);
        out
    }

    /// The peaks of sheet `sheet` at the current pose into `out`, with the
    /// scenario's noise (from the run's own generator) or none.
    fn render_sheet(&mut self, sheet: usize, noisy: bool, out: &mut Vec<Peak>) {
        let quiet = scene::NoiseConfig::default();
        let mut still = Rng::new(0);
        let (noise, rng) = if noisy {
            (&self.scenario.noise, &mut self.rng)
        } else {
            (&quiet, &mut still)
        };
        let size = self.scenario.camera.image_size;
        self.renderer.render(
            &self.world.faces,
            (&self.robot.orientation, &self.robot.position),
            &self.world.intrinsics,
            (size[0], size[1]),
            &self.world.sheets[sheet],
            noise,
            rng,
            out,
        );
    }

    /// Renders the frame at the current pose into `out` (seq = tick + 1).
    pub fn sample(&mut self, stamp_ns: u64, out: &mut StripeSample) {
        out.header = Header::new(self.tick + 1, stamp_ns, self.time_ns());
        out.sheet_count = self.world.sheets.len() as u32;
        self.on_face = usize::MAX;
        // The peak buffer is lent out and back, never reallocated.
        let mut peaks = core::mem::take(&mut self.peaks);
        for s in 0..self.world.sheets.len() {
            self.render_sheet(s, true, &mut peaks);
            self.on_face = self
                .on_face
                .min(peaks.iter().filter(|p| p.face == 0).count());
            let profile = &mut out.sheets[s];
            profile.sheet_id = s as u32;
            let n = peaks.len().min(MAX_POINTS);
            profile.point_count = n as u32;
            for (dst, p) in profile.points.iter_mut().zip(&peaks[..n]) {
                *dst = StripePoint {
                    u: p.u as f32,
                    v: p.v as f32,
                    intensity: 1.0,
                    flags: 0,
                };
            }
        }
        self.peaks = peaks;
    }

    /// Ground truth about the last frame [`Self::sample`] rendered: the
    /// fewest stripe points any sheet put on the grasping face (0: some
    /// sheet's stripe left the face or the image).
    #[must_use]
    pub const fn stripe_points_on_face(&self) -> usize {
        self.on_face
    }

    /// The robot's report at the current pose (with encoder noise if
    /// configured): its flange, which carries the camera through the
    /// rig's true hand–eye (`[rig]`; the camera itself for the identity).
    pub fn robot_state(&mut self, stamp_ns: u64, out: &mut RobotState) {
        let cfg = &self.scenario.robot;
        let (mut q, mut c) = self.flange_pose();
        let (v, w) = self.flange_twist();
        if cfg.rotation_noise_rad > 0.0 {
            let e = Vector3::new(
                self.encoder_rng.gauss(),
                self.encoder_rng.gauss(),
                self.encoder_rng.gauss(),
            );
            q *= UnitQuaternion::from_scaled_axis(e * cfg.rotation_noise_rad);
        }
        if cfg.position_noise_m > 0.0 {
            c += Vector3::new(
                self.encoder_rng.gauss(),
                self.encoder_rng.gauss(),
                self.encoder_rng.gauss(),
            ) * cfg.position_noise_m;
        }
        *out = RobotState {
            header: Header::new(self.tick + 1, stamp_ns, self.time_ns()),
            camera_in_world: pose_of(&q, &c),
            twist_in_camera: Twist {
                linear_m_s: v.into(),
                angular_rad_s: w.into(),
            },
            applied_command_seq: self.robot.applied_seq,
        };
    }

    /// The flange's true pose: `R_WF = R_WC R_Xᵀ`, `p_WF = c − R_WF p_X`.
    #[must_use]
    pub fn flange_pose(&self) -> (UnitQuaternion<f64>, Vector3<f64>) {
        let (r_x, p_x) = &self.world.hand_eye;
        let q = self.robot.orientation * r_x.inverse();
        (q, self.robot.position - q * p_x)
    }

    /// The flange's body twist while the camera moves by the robot's:
    /// `ω_f = R_X ω_c`, `v_f = R_X v_c − ω_f × p_X`.
    fn flange_twist(&self) -> (Vector3<f64>, Vector3<f64>) {
        let (r_x, p_x) = &self.world.hand_eye;
        let w = r_x * self.robot.w;
        (r_x * self.robot.v - w.cross(p_x), w)
    }

    /// The camera's body twist a flange twist makes:
    /// `ω_c = R_Xᵀ ω_f`, `v_c = R_Xᵀ (v_f + ω_f × p_X)`.
    fn camera_twist(&self, v: [f64; 3], w: [f64; 3]) -> (Vector3<f64>, Vector3<f64>) {
        let (r_x, p_x) = &self.world.hand_eye;
        let (v, w) = (Vector3::from(v), Vector3::from(w));
        (r_x.inverse() * (v + w.cross(p_x)), r_x.inverse() * w)
    }

    /// Ground truth at the current pose.
    pub fn truth(&self, stamp_ns: u64, out: &mut SimTruth) {
        let (q, c) = (&self.robot.orientation, &self.robot.position);
        let n_c = q.inverse() * self.world.face_normal;
        let r = self.world.face_offset - self.world.face_normal.dot(c);
        let features = self.scenario.model_features(&self.world, q, c);
        // The world is the goal camera frame at t = 0 and the goal is fixed
        // to the object: it moves with the object's displacement.
        let (goal_in_world, object_velocity) = match &self.scenario.object.motion {
            Some(m) => {
                let (r, p) = m.displacement(self.time_ns() as f64 * 1e-9);
                let (v, w) = self.object_velocity_at(&p);
                (
                    pose_of(&r, &p),
                    Twist {
                        linear_m_s: v.into(),
                        angular_rad_s: w.into(),
                    },
                )
            }
            None => (Pose::default(), Twist::default()),
        };
        let centre_offset_m = self.centre_offset(q, c).map_or([f64::NAN; 3], Into::into);
        *out = SimTruth {
            centre_offset_m,
            header: Header::new(self.tick + 1, stamp_ns, self.time_ns()),
            camera_in_world: pose_of(q, c),
            goal_in_world,
            object_velocity,
            start_in_world: pose_of(&self.world.start.0, &self.world.start.1),
            normal_in_camera: n_c.into(),
            distance_m: r,
            tau: r / self.scenario.goal.distance_m,
            sheet_count: self.world.sheets.len() as u32,
            face_id: 0,
            features: [0.0; ipc_types::MAX_FEATURES],
            features_goal: [0.0; ipc_types::MAX_FEATURES],
        };
        for (i, (f, g)) in features.iter().zip(&self.goal_features).enumerate() {
            out.features[2 * i] = f[0];
            out.features[2 * i + 1] = f[1];
            out.features_goal[2 * i] = g[0];
            out.features_goal[2 * i + 1] = g[1];
        }
    }

    /// The truth's `centre_offset_m`: where the true sheets' lines cross on
    /// the grasping face (one sheet: its line's point nearest the optical
    /// axis) less the centre of the face's polygon, within its plane, world
    /// frame. No allocation.
    fn centre_offset(&self, q: &UnitQuaternion<f64>, c: &Vector3<f64>) -> Option<Vector3<f64>> {
        // The closest points of p₁ + s d₁ and p₂ + t d₂: the s.
        let along_first =
            |p1: Vector3<f64>, d1: Vector3<f64>, p2: Vector3<f64>, d2: Vector3<f64>| {
                let (d1, d2) = (d1.try_normalize(1e-12)?, d2.try_normalize(1e-12)?);
                let b = d1.dot(&d2);
                let det = 1.0 - b * b;
                let w = p1 - p2;
                (det > 1e-9)
                    .then(|| (b * d2.dot(&w) - d1.dot(&w)) / det)
                    .map(|s| p1 + d1 * s)
            };
        let n_w = self.world.face_normal;
        let n_c = q.inverse() * n_w;
        let r = self.world.face_offset - n_w.dot(c);
        let sheets = &self.world.sheets;
        let (p1, d1) = sheets.first()?.meet(&n_c, r)?;
        let cross_c = match sheets.get(1) {
            Some(second) => {
                let (p2, d2) = second.meet(&n_c, r)?;
                along_first(p1, d1, p2, d2)?
            }
            None => along_first(p1, d1, Vector3::zeros(), Vector3::z())?,
        };
        let face = self.world.faces.first()?;
        let count = face.vertices.len();
        if count == 0 {
            return None;
        }
        let centre = face.vertices.iter().sum::<Vector3<f64>>() / count as f64;
        let offset = c + q * cross_c - centre;
        Some(offset - n_w * n_w.dot(&offset))
    }

    /// Puts the flange where an external robot reports it (`reach-sim
    /// --robot external`), the camera on it through the rig's true mount:
    /// its pose and twist, and the command it applied;
    /// the next sample and truth are taken there. The clock moves to the
    /// state's own time (`header.sim_time_ns` counted from the first state
    /// by the caller).
    pub fn place(&mut self, state: &RobotState, time_ns: u64) {
        let [w, x, y, z] = state.camera_in_world.orientation_wxyz;
        let r_wf = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
        let (r_x, p_x) = self.world.hand_eye;
        self.robot.orientation = r_wf * r_x;
        self.robot.position = Vector3::from(state.camera_in_world.position_m) + r_wf * p_x;
        let (v, w) = self.camera_twist(
            state.twist_in_camera.linear_m_s,
            state.twist_in_camera.angular_rad_s,
        );
        self.robot.v = v;
        self.robot.w = w;
        self.robot.applied_seq = state.applied_command_seq;
        self.tick = time_ns / self.dt_ns.max(1);
        self.move_object();
    }

    /// Hands the robot a command (it applies after its delay).
    pub fn command(&mut self, v: [f64; 3], w: [f64; 3], halt: bool, seq: u64) {
        let received_s = self.time_ns() as f64 * 1e-9;
        // The robot takes its flange's twist; the camera moves by it
        // through the rig's true mount.
        let (v, w) = self.camera_twist(v, w);
        self.robot.command(Command {
            v,
            w,
            halt,
            received_s,
            seq,
        });
    }

    /// Advances the robot by one control period (and a moving object with
    /// it).
    pub fn advance(&mut self) {
        let now = self.time_ns() as f64 * 1e-9;
        self.robot.step(now, self.dt_ns as f64 * 1e-9);
        self.tick += 1;
        self.move_object();
    }

    /// Puts a moving object (`[object.motion]`) where it is at the sim time
    /// now: each face of the object as built, displaced by X ↦ R X + p
    /// (n ↦ R n, offset ↦ offset + (R n)ᵀ p, vertices ↦ R v + p). No
    /// allocation: the faces keep their vertex buffers.
    fn move_object(&mut self) {
        let (Some(motion), Some((faces, normal, offset))) =
            (&self.scenario.object.motion, &self.still)
        else {
            return;
        };
        let (r, p) = motion.displacement(self.time_ns() as f64 * 1e-9);
        for (now, built) in self.world.faces.iter_mut().zip(faces) {
            now.normal = r * built.normal;
            now.offset = built.offset + now.normal.dot(&p);
            for (v, b) in now.vertices.iter_mut().zip(&built.vertices) {
                *v = r * b + p;
            }
        }
        self.world.face_normal = r * normal;
        self.world.face_offset = offset + self.world.face_normal.dot(&p);
    }

    /// A moving object's velocity now (`[object.motion]`): the linear
    /// velocity of the point of the object at `x` and the angular velocity,
    /// world frame; zero for an object that stands still.
    #[must_use]
    pub fn object_velocity_at(&self, x: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
        let Some(m) = &self.scenario.object.motion else {
            return (Vector3::zeros(), Vector3::zeros());
        };
        let t = self.time_ns() as f64 * 1e-9;
        let f = m.rate(t);
        let (r, p) = m.displacement(t);
        let w = Vector3::from(m.angular_velocity_rad_s) * f;
        // The pivot has moved with the object's translation.
        let pivot = r * Vector3::from(m.pivot_m) + p;
        (Vector3::from(m.velocity_m_s) * f + w.cross(&(x - pivot)), w)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scenario(name: &str) -> Scenario {
        Scenario::from_toml(Scenario::bundled(name).unwrap()).unwrap()
    }

    #[test]
    fn rendered_noise_free_stripe_fits_the_projected_truth_line_at_random_poses() {
        let mut base = scenario("workcell");
        base.object.kind = "plane".into();
        base.noise = scene::NoiseConfig::default();
        let mut rng = Rng::new(99);
        let mut checked = 0;
        for trial in 0..40 {
            let s = base.with_random_start(&mut rng, trial % 2 == 1);
            let Ok(mut sim) = Simulator::new(s) else {
                continue;
            };
            let mut sample = Box::new(StripeSample::default());
            sim.sample(0, &mut sample);
            let mut truth = SimTruth::default();
            sim.truth(0, &mut truth);
            for sheet in 0..sample.sheet_count as usize {
                let points: Vec<(f64, f64)> = sample.sheets[sheet]
                    .points()
                    .unwrap()
                    .iter()
                    .map(|p| (f64::from(p.u), f64::from(p.v)))
                    .collect();
                let fit = head::fit_line(&points).unwrap();
                let (theta, rho) = (truth.features[2 * sheet], truth.features[2 * sheet + 1]);
                assert!(
                    metrics::wrap_angle(fit.theta - theta).abs() < 1e-6,
                    "θ {} vs {theta}",
                    fit.theta
                );
                // 1e-6 of the image scale: ρ is in pixels.
                assert!(
                    (fit.rho - rho).abs() < 1e-6 * 640.0,
                    "ρ {} vs {rho}",
                    fit.rho
                );
            }
            checked += 1;
        }
        assert!(checked >= 30, "only {checked} poses showed the stripe");
    }

    #[test]
    fn a_face_in_front_hides_the_stripe_behind_it() {
        let mut s = scenario("workcell");
        s.noise = scene::NoiseConfig::default();
        let mut sim = Simulator::new(s).unwrap();
        let before = sim.render_sheet_noise_free(0);
        assert!(before.iter().all(|p| p.face == 0 || p.face > 1));
        // A plate between camera and box covering the upper half of the image.
        let (q, c) = (sim.robot.orientation, sim.robot.position);
        let depth = 0.2;
        let corners = [(-1.0, -1.0), (1.0, -1.0), (1.0, 0.0), (-1.0, 0.0)]
            .map(|(x, y)| c + q * Vector3::new(x, y, depth));
        let normal = q * Vector3::new(0.0, 0.0, -1.0);
        let mut vertices = corners.to_vec();
        if (vertices[1] - vertices[0])
            .cross(&(vertices[2] - vertices[0]))
            .dot(&normal)
            < 0.0
        {
            vertices.reverse();
        }
        sim.world.faces.push(scene::Face {
            normal,
            offset: normal.dot(&corners[0]),
            vertices,
        });
        let after = sim.render_sheet_noise_free(0);
        let plate = sim.world.faces.len() - 1;
        // Rows in the upper half now show the plate; the box behind is hidden there.
        assert!(
            after.iter().any(|p| p.face == plate),
            "the plate catches the laser"
        );
        assert!(
            after
                .iter()
                .filter(|p| p.v < 200.0)
                .all(|p| p.face == plate),
            "stripe behind the plate still visible"
        );
        assert!(
            after.iter().filter(|p| p.v > 280.0).any(|p| p.face == 0),
            "the lower half still sees the face"
        );
    }

    #[test]
    fn the_same_seed_gives_byte_identical_samples() {
        let run = || {
            let mut sim = Simulator::new(scenario("workcell")).unwrap();
            let mut out = Vec::new();
            let mut sample = Box::new(StripeSample::default());
            for k in 0..50u64 {
                sim.sample(k, &mut sample);
                let bytes: Vec<u8> = sample
                    .sheets
                    .iter()
                    .flat_map(|s| {
                        s.points[..s.point_count as usize].iter().flat_map(|p| {
                            let mut b = p.u.to_le_bytes().to_vec();
                            b.extend_from_slice(&p.v.to_le_bytes());
                            b
                        })
                    })
                    .collect();
                out.push(bytes);
                sim.command([0.01, 0.0, 0.02], [0.0, 0.1, 0.0], false, k + 1);
                sim.advance();
            }
            out
        };
        let (a, b) = (run(), run());
        assert_eq!(a, b);
        let mut other = scenario("workcell");
        other.seed = 1;
        let mut sim = Simulator::new(other).unwrap();
        let mut sample = Box::new(StripeSample::default());
        sim.sample(0, &mut sample);
        assert_ne!(
            sample.sheets[0].points[0].u.to_le_bytes().to_vec(),
            a[0][..8].to_vec(),
            "another seed, other noise"
        );
    }

    #[test]
    fn an_invisible_start_is_a_clear_error() {
        let mut s = scenario("workcell");
        s.start.angle_rad = 3.0;
        s.start.axis = [1.0, 0.0, 0.0];
        let err = Simulator::new(s).unwrap_err();
        assert!(err.to_string().contains("stripe"), "{err}");
    }

    fn motion(profile: &str) -> scenario::MotionConfig {
        scenario::MotionConfig {
            profile: profile.into(),
            start_s: 1.0,
            ramp_s: 1.0,
            period_s: 4.0,
            ..scenario::MotionConfig::default()
        }
    }

    #[test]
    fn each_motion_profile_travels_as_worked_out_by_hand() {
        // (profile, t, travel s(t), speed fraction f(t)); the motion starts
        // at 1 s, ramps over 1 s, has a period of 4 s.
        let cases = [
            ("constant", 0.5, 0.0, 0.0),
            ("constant", 3.0, 2.0, 1.0),
            // Ramp: ½ t²/T while ramping, then t − T/2.
            ("ramp", 1.5, 0.125, 0.5),
            ("ramp", 4.0, 2.5, 1.0),
            // Stop and go: moving 2 s, standing 2 s.
            ("stop_and_go", 2.0, 1.0, 1.0),
            ("stop_and_go", 4.0, 2.0, 0.0),
            ("stop_and_go", 6.0, 3.0, 1.0),
            ("stop_and_go", 8.0, 4.0, 0.0),
            // Sinusoid: P/2π (1 − cos 2πt/P); at half a period 4/π, at a
            // whole one back to 0.
            ("sinusoid", 3.0, 4.0 / std::f64::consts::PI, 0.0),
            ("sinusoid", 5.0, 0.0, 0.0),
            ("sinusoid", 2.0, 2.0 / std::f64::consts::PI, 1.0),
        ];
        for (profile, t, travel, rate) in cases {
            let m = motion(profile);
            assert!(
                (m.travel(t) - travel).abs() < 1e-12,
                "{profile} travel at {t}: {} against {travel}",
                m.travel(t)
            );
            assert!(
                (m.rate(t) - rate).abs() < 1e-12,
                "{profile} rate at {t}: {} against {rate}",
                m.rate(t)
            );
        }
    }

    #[test]
    fn a_moving_face_comes_towards_a_still_camera_at_its_speed() {
        let mut s = scenario("workcell");
        let still = Simulator::new(s.clone()).unwrap();
        let n = still.world().face_normal;
        // The grasping face's normal points away from the camera (the
        // plane is nᵀX = r* seen from the goal): moving the object against
        // it at 0.05 m/s brings the face 0.05 m/s closer.
        let v = -n * 0.05;
        s.object.motion = Some(scenario::MotionConfig {
            velocity_m_s: v.into(),
            start_s: 0.0,
            ..scenario::MotionConfig::default()
        });
        let mut sim = Simulator::new(s).unwrap();
        let mut before = SimTruth::default();
        sim.truth(0, &mut before);
        let vertex0 = sim.world().faces[0].vertices[0];
        for _ in 0..1000 {
            sim.advance();
        }
        let t = sim.time_ns() as f64 * 1e-9;
        let mut after = SimTruth::default();
        sim.truth(0, &mut after);
        let camera_moved = (Vector3::from(after.camera_in_world.position_m)
            - Vector3::from(before.camera_in_world.position_m))
        .norm();
        assert!(camera_moved < 1e-12, "the camera stood still");
        assert!(
            (before.distance_m - after.distance_m - 0.05 * t).abs() < 1e-9,
            "distance {} then {} after {t} s",
            before.distance_m,
            after.distance_m
        );
        let moved = sim.world().faces[0].vertices[0] - vertex0;
        assert!((moved - v * t).norm() < 1e-12, "{moved:?}");
        let (vel, w) = sim.object_velocity_at(&sim.world().faces[0].vertices[0]);
        assert!((vel - v).norm() < 1e-12 && w.norm() == 0.0, "{vel:?} {w:?}");
    }

    #[test]
    fn a_turning_object_turns_its_face_about_the_pivot() {
        let mut s = scenario("workcell");
        let still = Simulator::new(s.clone()).unwrap();
        let n0 = still.world().face_normal;
        let pivot = still.world().faces[0].vertices[0];
        // 0.2 rad/s about an axis in the face's plane, through one of its
        // corners: after 1 s the normal has turned by 0.2 rad and the
        // corner has not moved.
        let axis = n0.cross(&Vector3::x()).normalize();
        s.object.motion = Some(scenario::MotionConfig {
            angular_velocity_rad_s: (axis * 0.2).into(),
            pivot_m: pivot.into(),
            ..scenario::MotionConfig::default()
        });
        let mut sim = Simulator::new(s).unwrap();
        let steps = (1e9 / sim.period_ns() as f64).round() as usize;
        for _ in 0..steps {
            sim.advance();
        }
        let n1 = sim.world().face_normal;
        assert!((n0.angle(&n1) - 0.2).abs() < 1e-9, "{}", n0.angle(&n1));
        assert!((sim.world().faces[0].vertices[0] - pivot).norm() < 1e-12);
        // The face's plane still holds its (displaced) vertices.
        let f = &sim.world().faces[0];
        for v in &f.vertices {
            assert!((f.normal.dot(v) - f.offset).abs() < 1e-12);
        }
        let (vel, w) = sim.object_velocity_at(&pivot);
        assert!(vel.norm() < 1e-12 && (w - axis * 0.2).norm() < 1e-12);
    }

    #[test]
    fn a_bad_motion_key_is_named() {
        for (toml_motion, key) in [
            ("profile = \"jerk\"", "object.motion.profile"),
            (
                "velocity_m_s = [5.0, 0.0, 0.0]",
                "object.motion.velocity_m_s[0]",
            ),
            (
                "angular_velocity_rad_s = [0.0, 0.0, nan]",
                "object.motion.angular_velocity_rad_s[2]",
            ),
            ("period_s = 0.0", "object.motion.period_s"),
            ("speed = 1.0", "object.motion.speed"),
        ] {
            let text = format!(
                "{}\n[object.motion]\n{toml_motion}\n",
                Scenario::bundled("workcell").unwrap()
            );
            let err = Scenario::from_toml(&text).unwrap_err();
            assert!(err.key.contains(key), "{toml_motion}: {err}");
        }
    }
}
