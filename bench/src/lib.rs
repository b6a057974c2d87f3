//! Shared inputs of reach's benchmarks: recorded-style samples from the
//! simulator, so every benchmark measures the same work.

pub mod cell;

use ipc_types::{RobotState, StripeSample};
use reach_core::control::ControllerKind;
use reach_core::servo::{Servo, ServoConfig};
use reach_sim::Simulator;
use reach_sim::scenario::Scenario;

/// A servo and `n` samples of the workcell at its start pose, with `sheets` sheets.
#[must_use]
pub fn workcell_inputs(
    sheets: usize,
    n: usize,
) -> (Servo, ServoConfig, Vec<(StripeSample, RobotState)>) {
    let mut scenario =
        Scenario::from_toml(Scenario::bundled("workcell").expect("bundled")).expect("valid");
    scenario.sheets.truncate(sheets);
    let config = reach_launcher::daemon_config::servo_config(
        &scenario,
        ControllerKind::Quaternion,
        reach_core::servo::IntrinsicsMode::Known,
    )
    .expect("config");
    let servo = Servo::new(&config).expect("servo");
    let mut sim = Simulator::new(scenario).expect("sim");
    let mut inputs = Vec::with_capacity(n);
    for _ in 0..n {
        let mut sample = StripeSample::default();
        let mut robot = RobotState::default();
        sim.sample(0, &mut sample);
        sim.robot_state(0, &mut robot);
        inputs.push((sample, robot));
        sim.advance();
    }
    (servo, config, inputs)
}

/// Percentile of a sorted slice (nanoseconds here): the one definition
/// every report uses.
pub use reach_sim::metrics::percentile;
