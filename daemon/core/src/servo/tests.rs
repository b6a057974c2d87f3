//! `Servo::step` in a small closed loop of its own: a static face seen by a
//! two-sheet head through the true intrinsics, the camera moved by the
//! twist each step. The stripe pixels are made here from plane geometry
//! (face ∩ sheet, projected), not by the servo's model, so the test's
//! expectations are independent of the code under test.

use super::*;
use ipc_types::StripePoint;
use nalgebra::{Matrix3, UnitQuaternion};

const K_TRUE: [f64; 4] = [600.0, 600.0, 320.0, 240.0];

/// The face n_Wᵀ X = d and the camera pose (R_WC, c).
struct Rig {
    n_w: Vector3<f64>,
    d: f64,
    q: UnitQuaternion<f64>,
    c: Vector3<f64>,
}

impl Rig {
    /// The stripe of `sheet` on the face, 300 pixels along it.
    fn profile(&self, sheet: &LightSheet, out: &mut ipc_types::SheetProfile) {
        let n = self.q.inverse() * self.n_w;
        let r = self.d - self.n_w.dot(&self.c);
        let along = n.cross(&sheet.normal).normalize();
        let a = Matrix3::from_rows(&[n.transpose(), sheet.normal.transpose(), along.transpose()]);
        let p0 = a.try_inverse().unwrap() * Vector3::new(r, sheet.z0, 0.0);
        let count = 300;
        for i in 0..count {
            let p = p0 + along * (0.06 * (f64::from(i) / f64::from(count) - 0.5));
            out.points[i as usize] = StripePoint {
                u: (K_TRUE[0] * p.x / p.z + K_TRUE[2]) as f32,
                v: (K_TRUE[1] * p.y / p.z + K_TRUE[3]) as f32,
                intensity: 1.0,
                flags: 0,
            };
        }
        out.point_count = count;
    }

    fn inputs(&self, sheets: &[LightSheet], k: u64) -> (Box<StripeSample>, RobotState) {
        let mut sample = Box::<StripeSample>::default();
        sample.header.sim_time_ns = k * 1_000_000;
        sample.sheet_count = sheets.len() as u32;
        for (s, sheet) in sheets.iter().enumerate() {
            self.profile(sheet, &mut sample.sheets[s]);
        }
        let mut robot = RobotState::default();
        robot.camera_in_world.orientation_wxyz = [self.q.w, self.q.i, self.q.j, self.q.k];
        robot.camera_in_world.position_m = self.c.into();
        (sample, robot)
    }

    /// Moves the camera by the twist (camera frame) for `dt` seconds.
    fn apply(&mut self, twist: &crate::control::CameraTwist, dt: f64) {
        self.c += self.q * twist.v * dt;
        self.q *= UnitQuaternion::from_scaled_axis(twist.w * dt);
    }

    fn tau(&self, goal_distance_m: f64) -> f64 {
        (self.d - self.n_w.dot(&self.c)) / goal_distance_m
    }
}

/// The workcell servo whose goal is the face n = z at 0.25 m (goal
/// features from the same plane geometry as the samples).
fn servo_config(mode: IntrinsicsMode, nominal: [f64; 4]) -> (ServoConfig, [LightSheet; 2]) {
    let goal = Rig {
        n_w: Vector3::z(),
        d: 0.25,
        q: UnitQuaternion::identity(),
        c: Vector3::zeros(),
    };
    let mut config = ServoConfig::workcell(vec![[0.0, 0.0]; 2]);
    let sheets = [
        LightSheet::crossing_axis(0.05, 0.3, false),
        LightSheet::crossing_axis(0.05, 0.3, true),
    ];
    for (s, sheet) in sheets.iter().enumerate() {
        let mut profile = ipc_types::SheetProfile::default();
        goal.profile(sheet, &mut profile);
        // The pixel line through the stripe's two end points.
        let (a, b) = (profile.points[0], profile.points[299]);
        let (du, dv) = (f64::from(b.u - a.u), f64::from(b.v - a.v));
        let mut theta = (-du).atan2(dv);
        let mut rho = f64::from(a.u) * theta.cos() + f64::from(a.v) * theta.sin();
        if rho < 0.0 {
            rho = -rho;
            theta = crate::geometry::wrap_angle(theta + core::f64::consts::PI);
        }
        config.goal.features[s] = [theta, rho];
    }
    config.intrinsics = nominal;
    config.intrinsics_mode = mode;
    config.start_armed = true;
    (config, sheets)
}

/// Runs `steps` ms from τ = 1.4 on the goal's face; the last output and τ.
fn run(mode: IntrinsicsMode, nominal: [f64; 4], steps: u64) -> (Output, f64, Servo) {
    let (config, sheets) = servo_config(mode, nominal);
    let mut servo = Servo::new(&config).unwrap();
    let mut rig = Rig {
        n_w: Vector3::z(),
        d: 0.35,
        q: UnitQuaternion::identity(),
        c: Vector3::zeros(),
    };
    let mut last = None;
    for k in 1..=steps {
        let (sample, robot) = rig.inputs(&sheets, k);
        let out = servo.step(&Inputs {
            sample: &sample,
            robot: &robot,
        });
        assert_eq!(out.rejection, None, "step {k}");
        rig.apply(&out.twist, 1e-3);
        last = Some(out);
    }
    (last.unwrap(), rig.tau(0.25), servo)
}

#[test]
fn the_first_step_moves_along_the_normal_at_the_laws_rate() {
    let (out, _, _) = run(IntrinsicsMode::Known, K_TRUE, 1);
    // The face is the goal's, 0.1 m farther: r = 0.35, τ = 1.4, n = z.
    let r = out.report;
    assert!((r.distance_m - 0.35).abs() < 1e-4, "r {}", r.distance_m);
    assert!(r.normal_in_camera.angle(&Vector3::z()) < 1e-4);
    // By hand: v = λ_t r* (τ − τ*) n = 0.5 · 0.25 · 0.4 z = 0.05 z, and the
    // range-compensated rotation has nothing to turn: ω = 0.
    assert!(
        (out.twist.v - Vector3::new(0.0, 0.0, 0.05)).norm() < 1e-4,
        "{:?}",
        out.twist
    );
    assert!(out.twist.w.norm() < 1e-3, "{:?}", out.twist);
    assert_eq!(out.state, ServoState::Servoing);
}

#[test]
fn the_quaternion_law_closes_the_distance_exponentially() {
    // τ − τ* = 0.4 decays as exp(−λ_t t): 0.4 e^{−1} ≈ 0.147 after 2 s. A
    // servo that did nothing would leave 0.4.
    let (_, tau, _) = run(IntrinsicsMode::Known, K_TRUE, 2000);
    let expected = 0.4 * (-1.0f64).exp();
    assert!(((tau - 1.0) / expected - 1.0).abs() < 0.05, "τ {tau}");
}

#[test]
fn the_adaptive_law_servoes_with_ten_percent_wrong_intrinsics_and_moves_sigma() {
    let nominal = [660.0, 540.0, 300.0, 260.0];
    let (out, tau, servo) = run(IntrinsicsMode::Paper, nominal, 2000);
    // The distance closes as with the true intrinsics (the translation
    // does not depend on σ̂), the servo never refused a sample, and σ̂ has
    // moved from the nominal value (the adaptive law integrates σ̇).
    assert!((tau - 1.0).abs() < 0.5 * 0.4, "τ {tau}");
    let moved = (0..4)
        .map(|i| (out.report.intrinsics[i] - nominal[i]).abs())
        .fold(0.0, f64::max);
    assert!(
        moved > 1e-3,
        "σ̂ {:?} never left {nominal:?}",
        out.report.intrinsics
    );
    assert_eq!(servo.counters().samples_used, 2000);
}
