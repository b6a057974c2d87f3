//! The robot: integrates the commanded camera twist exactly on SE(3), with
//! velocity and acceleration limits, an optional command delay, and a
//! command timeout after which it decelerates to rest by itself, as a real
//! robot controller does (architecture.md, reach-sim).

use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use std::collections::VecDeque;

/// Robot limits and behaviour.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    /// |v| limit, m/s (`inf`: none).
    pub v_max_m_s: f64,
    /// |ω| limit, rad/s.
    pub w_max_rad_s: f64,
    /// |dv/dt| limit, m/s² (`inf`: none).
    pub a_max_m_s2: f64,
    /// |dω/dt| limit, rad/s².
    pub alpha_max_rad_s2: f64,
    /// Commands take effect this many ticks after they arrive.
    pub delay_ticks: usize,
    /// A command older than this (sim time) is void: the robot brakes to rest.
    pub command_timeout_s: f64,
    /// Std of the reported position (encoder noise), metres.
    pub position_noise_m: f64,
    /// Std of the reported rotation, radians.
    pub rotation_noise_rad: f64,
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            v_max_m_s: f64::INFINITY,
            w_max_rad_s: f64::INFINITY,
            a_max_m_s2: f64::INFINITY,
            alpha_max_rad_s2: f64::INFINITY,
            delay_ticks: 0,
            command_timeout_s: 0.1,
            position_noise_m: 0.0,
            rotation_noise_rad: 0.0,
        }
    }
}

/// exp of a body twist over one step: (R, t) with T ← T · (R, t).
#[must_use]
pub fn se3_exp(v: &Vector3<f64>, w: &Vector3<f64>, dt: f64) -> (UnitQuaternion<f64>, Vector3<f64>) {
    let phi = w * dt;
    let theta = phi.norm();
    let rotation = UnitQuaternion::from_scaled_axis(phi);
    let k = Matrix3::new(0.0, -phi.z, phi.y, phi.z, 0.0, -phi.x, -phi.y, phi.x, 0.0);
    // V = I + (1 − cos θ)/θ² K + (θ − sin θ)/θ³ K²; Taylor series near 0.
    let (a, b) = if theta < 1e-5 {
        (
            0.5 - theta * theta / 24.0,
            1.0 / 6.0 - theta * theta / 120.0,
        )
    } else {
        (
            (1.0 - theta.cos()) / (theta * theta),
            (theta - theta.sin()) / (theta * theta * theta),
        )
    };
    let v_mat = Matrix3::identity() + k * a + k * k * b;
    (rotation, v_mat * (v * dt))
}

/// A commanded twist, with the sim time it was received.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    /// Linear velocity, camera frame.
    pub v: Vector3<f64>,
    /// Angular velocity, camera frame.
    pub w: Vector3<f64>,
    /// Halt: brake to rest.
    pub halt: bool,
    /// Sim time of arrival, seconds.
    pub received_s: f64,
    /// The command's seq.
    pub seq: u64,
}

/// The robot's state and its integrator.
#[derive(Debug, Clone)]
pub struct Robot {
    config: RobotConfig,
    /// Camera orientation R_WC.
    pub orientation: UnitQuaternion<f64>,
    /// Camera centre in the world.
    pub position: Vector3<f64>,
    /// Executed twist, camera frame.
    pub v: Vector3<f64>,
    /// Executed angular velocity, camera frame.
    pub w: Vector3<f64>,
    pending: VecDeque<(usize, Command)>,
    active: Option<Command>,
    /// seq of the command in effect.
    pub applied_seq: u64,
}

fn limit_norm(x: &mut Vector3<f64>, max: f64) {
    let n = x.norm();
    if n > max {
        *x *= max / n;
    }
}

impl Robot {
    /// A robot at rest at the given pose.
    #[must_use]
    pub fn new(
        config: RobotConfig,
        orientation: UnitQuaternion<f64>,
        position: Vector3<f64>,
    ) -> Self {
        Self {
            config,
            orientation,
            position,
            v: Vector3::zeros(),
            w: Vector3::zeros(),
            pending: VecDeque::with_capacity(config.delay_ticks + 4),
            active: None,
            applied_seq: 0,
        }
    }

    /// Receives a command; it takes effect after the configured delay.
    pub fn command(&mut self, command: Command) {
        self.pending.push_back((self.config.delay_ticks, command));
    }

    /// Advances by dt seconds at sim time `now_s` (the start of the step).
    pub fn step(&mut self, now_s: f64, dt: f64) {
        while let Some((ticks, _)) = self.pending.front() {
            if *ticks > 0 {
                break;
            }
            let (_, c) = self.pending.pop_front().expect("front exists");
            self.active = Some(c);
            self.applied_seq = c.seq;
        }
        for (ticks, _) in &mut self.pending {
            *ticks = ticks.saturating_sub(1);
        }
        let (mut v_target, mut w_target) = match self.active {
            Some(c) if !c.halt && now_s - c.received_s <= self.config.command_timeout_s => {
                (c.v, c.w)
            }
            _ => (Vector3::zeros(), Vector3::zeros()),
        };
        // Velocity limits scale the whole twist so its direction is kept.
        let mut scale: f64 = 1.0;
        let (nv, nw) = (v_target.norm(), w_target.norm());
        if nv > self.config.v_max_m_s {
            scale = scale.min(self.config.v_max_m_s / nv);
        }
        if nw > self.config.w_max_rad_s {
            scale = scale.min(self.config.w_max_rad_s / nw);
        }
        v_target *= scale;
        w_target *= scale;
        let mut dv = v_target - self.v;
        let mut dw = w_target - self.w;
        limit_norm(&mut dv, self.config.a_max_m_s2 * dt);
        limit_norm(&mut dw, self.config.alpha_max_rad_s2 * dt);
        self.v += dv;
        self.w += dw;
        let (r, t) = se3_exp(&self.v, &self.w, dt);
        self.position += self.orientation * t;
        self.orientation *= r;
        self.orientation.renormalize();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cmd(v: Vector3<f64>, w: Vector3<f64>, t: f64) -> Command {
        Command {
            v,
            w,
            halt: false,
            received_s: t,
            seq: 1,
        }
    }

    #[test]
    fn constant_twist_lands_exactly_on_the_exponential() {
        let (v, w) = (Vector3::new(0.1, -0.05, 0.2), Vector3::new(0.3, 0.2, -0.4));
        let q0 = UnitQuaternion::from_scaled_axis(Vector3::new(0.1, 0.2, 0.3));
        let p0 = Vector3::new(0.5, -0.2, 0.1);
        let mut robot = Robot::new(
            RobotConfig {
                command_timeout_s: 10.0,
                ..RobotConfig::default()
            },
            q0,
            p0,
        );
        let dt = 1e-3;
        let steps = 2000;
        for k in 0..steps {
            robot.command(cmd(v, w, f64::from(k) * dt));
            robot.step(f64::from(k) * dt, dt);
        }
        let (r, t) = se3_exp(&v, &w, dt * f64::from(steps));
        let (q_end, p_end) = (q0 * r, p0 + q0 * t);
        assert!(robot.orientation.angle_to(&q_end) < 1e-9);
        assert!((robot.position - p_end).norm() < 1e-9);
        // And exp itself: for a pure rotation about an axis through the
        // origin with v = ω × p_axis offset, the centre circles the axis.
        let (_, t_pure) = se3_exp(&Vector3::zeros(), &w, 1.0);
        assert!(t_pure.norm() < 1e-15);
    }

    #[test]
    fn limits_hold_and_the_command_timeout_brings_the_robot_to_rest() {
        let config = RobotConfig {
            v_max_m_s: 0.25,
            w_max_rad_s: 1.0,
            a_max_m_s2: 2.0,
            alpha_max_rad_s2: 5.0,
            command_timeout_s: 0.05,
            ..RobotConfig::default()
        };
        let mut robot = Robot::new(config, UnitQuaternion::identity(), Vector3::zeros());
        let dt = 1e-3;
        let mut t = 0.0;
        let mut previous_v = Vector3::zeros();
        for _ in 0..500 {
            robot.command(cmd(
                Vector3::new(1.0, 0.0, 0.0),
                Vector3::new(0.0, 0.0, 0.5),
                t,
            ));
            robot.step(t, dt);
            assert!(robot.v.norm() <= 0.25 + 1e-12);
            assert!((robot.v - previous_v).norm() <= 2.0 * dt + 1e-12);
            previous_v = robot.v;
            t += dt;
        }
        // Whole-twist scaling: ω is scaled by the same 0.25 as v.
        assert!((robot.w.z - 0.125).abs() < 1e-9);
        // No more commands: after the timeout the robot brakes to rest.
        for _ in 0..400 {
            robot.step(t, dt);
            t += dt;
        }
        assert!(robot.v.norm() < 1e-12 && robot.w.norm() < 1e-12);
    }

    #[test]
    fn delay_holds_commands_back() {
        let config = RobotConfig {
            delay_ticks: 3,
            command_timeout_s: 1.0,
            ..RobotConfig::default()
        };
        let mut robot = Robot::new(config, UnitQuaternion::identity(), Vector3::zeros());
        robot.command(cmd(Vector3::new(0.1, 0.0, 0.0), Vector3::zeros(), 0.0));
        for k in 0..3 {
            robot.step(f64::from(k) * 1e-3, 1e-3);
            assert_eq!(robot.v.norm(), 0.0, "tick {k}");
        }
        robot.step(3e-3, 1e-3);
        assert!((robot.v.x - 0.1).abs() < 1e-12);
    }
}
