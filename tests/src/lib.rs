//! Shared harness of reach's integration tests: an in-process closed loop
//! (the simulator's renderer and robot, the servo core's `Servo::step`), and
//! helpers to start the real binaries on a private namespace.

use ipc_types::{RobotState, ServoState, SimTruth, StripeSample};
use nalgebra::Vector3;
use reach::control::ControllerKind;
use reach::servo::{Inputs, Servo, ServoConfig};
use reach_sim::Simulator;
use reach_sim::scenario::Scenario;

/// One tick of an in-process run.
#[derive(Debug, Clone, Copy)]
pub struct Tick {
    /// Sim time, s.
    pub time_s: f64,
    /// True τ.
    pub tau: f64,
    /// The servo's τ.
    pub tau_estimate: f64,
    /// True camera centre.
    pub position: Vector3<f64>,
    /// State after the step.
    pub state: ServoState,
    /// |v| commanded.
    pub speed: f64,
    /// True features minus goal, per sheet (θ, ρ).
    pub feature_error: [f64; 4],
    /// Why the sample was refused, if it was.
    pub rejection: Option<reach::servo::Rejection>,
}

/// A whole in-process run.
#[derive(Debug, Clone)]
pub struct Run {
    /// Every tick.
    pub ticks: Vec<Tick>,
    /// The start camera centre.
    pub start: Vector3<f64>,
    /// The goal camera centre.
    pub goal: Vector3<f64>,
    /// Samples the servo refused.
    pub rejected: u64,
}

impl Run {
    /// Distance of `p` from the segment start → goal.
    #[must_use]
    pub fn distance_from_path(&self, p: &Vector3<f64>) -> f64 {
        let d = self.goal - self.start;
        let t = ((p - self.start).dot(&d) / d.norm_squared()).clamp(0.0, 1.0);
        (p - (self.start + d * t)).norm()
    }

    /// Largest distance of the camera centre from the straight path, metres.
    #[must_use]
    pub fn max_path_deviation(&self) -> f64 {
        self.ticks
            .iter()
            .map(|t| self.distance_from_path(&t.position))
            .fold(0.0, f64::max)
    }

    /// Mean distance from the straight path (method.md §8 tracking error).
    #[must_use]
    pub fn mean_path_deviation(&self) -> f64 {
        self.ticks
            .iter()
            .map(|t| self.distance_from_path(&t.position))
            .sum::<f64>()
            / self.ticks.len() as f64
    }

    /// The first tick at which the servo left Acquiring (or the first tick).
    #[must_use]
    pub fn servo_start(&self) -> usize {
        self.ticks
            .iter()
            .position(|t| matches!(t.state, ServoState::Servoing | ServoState::Converged))
            .unwrap_or(0)
    }

    /// First time the servo reported Converged and stayed there.
    #[must_use]
    pub fn converged_at(&self) -> Option<f64> {
        let last_not = self
            .ticks
            .iter()
            .rposition(|t| t.state != ServoState::Converged);
        match last_not {
            None => self.ticks.first().map(|t| t.time_s),
            Some(i) if i + 1 < self.ticks.len() => Some(self.ticks[i + 1].time_s),
            Some(_) => None,
        }
    }

    /// The last tick.
    #[must_use]
    pub fn last(&self) -> &Tick {
        self.ticks.last().expect("a run has ticks")
    }
}

/// Loads a bundled scenario.
#[must_use]
pub fn scenario(name: &str) -> Scenario {
    Scenario::from_toml(Scenario::bundled(name).expect("bundled scenario")).expect("valid scenario")
}

/// Runs scenario × controller in process for `duration_s` of sim time.
#[must_use]
pub fn run_in_process(scenario: &Scenario, config: &ServoConfig, duration_s: f64) -> Run {
    let mut sim = Simulator::new(scenario.clone()).expect("simulator");
    let mut servo = Servo::new(config).expect("servo");
    let mut sample = Box::new(StripeSample::default());
    let mut robot = RobotState::default();
    let mut truth = SimTruth::default();
    let steps = (duration_s * scenario.control.rate_hz).round() as usize;
    let mut ticks = Vec::with_capacity(steps);
    let start = sim.robot().position;
    for k in 0..steps {
        sim.sample(0, &mut sample);
        sim.robot_state(0, &mut robot);
        sim.truth(0, &mut truth);
        let out = servo.step(&Inputs {
            sample: &sample,
            robot: &robot,
        });
        let mut feature_error = [0.0; 4];
        for i in 0..4 {
            feature_error[i] = truth.features[i] - truth.features_goal[i];
        }
        ticks.push(Tick {
            time_s: sim.time_ns() as f64 * 1e-9,
            tau: truth.tau,
            tau_estimate: out.report.tau,
            position: Vector3::from(truth.camera_in_world.position_m),
            state: out.state,
            speed: out.twist.v.norm(),
            feature_error,
            rejection: out.rejection,
        });
        sim.command(
            out.twist.v.into(),
            out.twist.w.into(),
            out.halt,
            k as u64 + 1,
        );
        sim.advance();
    }
    Run {
        ticks,
        start,
        goal: Vector3::zeros(),
        rejected: servo.counters().rejected_samples(),
    }
}

/// The servo config of a bundled scenario with a controller.
#[must_use]
pub fn servo_config(scenario: &Scenario, controller: ControllerKind) -> ServoConfig {
    scenario.servo_config(controller).expect("servo config")
}
