//! reachd's pairing of samples with robot poses (`[pairing] mode =
//! "interpolate"`, reach_rt::pairing), flown in lockstep: reachd's own
//! `ControlLoop::tick` closes the workcell's loop with the emulator as a
//! robot on TF would feed it. Robot states come at half the loop's rate
//! (500 Hz), out of step with the 1 kHz samples, and each sample arrives
//! [`SAMPLE_DELAY`] ticks after its stamp (a camera's exposure mid-time,
//! read out and extracted). Each step's pose is graded against the
//! emulator's exact pose at the sample's stamp. tests/tests/pairing.rs and
//! `reach-bench ros` both fly it.

use ipc_types::{RobotState, ServoState, SimTruth, StripeSample, TwistCommand};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use reach_core::control::ControllerKind;
use reach_core::servo::Servo;
use reach_rt::control_loop::{ControlLoop, LoopPorts, TickTiming};
use reach_rt::pairing::{PairingConfig, PairingMode};
use reach_sim::Simulator;
use reach_sim::scenario::Scenario;
use std::cell::{Cell, RefCell};
use std::collections::{HashMap, VecDeque};

/// The loop's ports in memory.
#[derive(Default)]
struct Mem {
    sample: RefCell<Option<Box<StripeSample>>>,
    robots: RefCell<VecDeque<RobotState>>,
    command: Cell<Option<TwistCommand>>,
}

impl LoopPorts for Mem {
    type Stripe<'a> = Box<StripeSample>;

    fn newest_stripe(&self) -> Option<Box<StripeSample>> {
        self.sample.borrow_mut().take()
    }

    fn next_robot(&self) -> Option<RobotState> {
        self.robots.borrow_mut().pop_front()
    }

    fn send_command(&self, command: TwistCommand) -> bool {
        self.command.set(Some(command));
        true
    }
}

/// The loop clock's offset from the emulator's time, ns.
const OFFSET_NS: u64 = 1_000_000_000;
/// A robot state every this many ticks.
pub const STATE_EVERY: usize = 2;
/// Samples arrive this many ticks after their stamp.
pub const SAMPLE_DELAY: usize = 3;

fn rotation(wxyz: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(wxyz[0], wxyz[1], wxyz[2], wxyz[3]))
}

/// One flight.
pub struct Flight {
    /// The emulator's truth, every tick.
    pub truth: Vec<SimTruth>,
    /// When the servo first left acquisition (Servoing or Converged).
    pub servo_start_ns: Option<u64>,
    /// Per step: the used pose's error against the exact one, mm and degrees.
    pub errors: Vec<(f64, f64)>,
    /// Steps taken (samples used or rejected).
    pub steps: u64,
    /// The loop, for its last status.
    pub control: ControlLoop,
}

impl std::fmt::Debug for Flight {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Flight")
            .field("ticks", &self.truth.len())
            .field("servo_start_ns", &self.servo_start_ns)
            .field("steps", &self.steps)
            .finish_non_exhaustive()
    }
}

/// Flies `scenario` with the quaternion law for `seconds`, robot states
/// delivered until `states_until_s`. `around_tick` runs each tick (it is
/// handed the tick to call; the tests wrap it to count its allocations).
///
/// # Errors
/// The scenario's servo config is refused, or its emulator cannot start.
pub fn fly(
    scenario: &Scenario,
    seconds: f64,
    states_until_s: f64,
    mut around_tick: impl FnMut(&mut dyn FnMut()),
) -> Result<Flight, String> {
    let config = crate::daemon_config::servo_config(
        scenario,
        ControllerKind::Quaternion,
        reach_core::servo::IntrinsicsMode::Known,
    )
    .map_err(|e| e.to_string())?;
    let servo = Servo::new(&config).map_err(|e| format!("{e:?}"))?;
    let mut control = ControlLoop::in_process(servo, 0.05, 10).with_pairing(&PairingConfig {
        mode: PairingMode::Interpolate,
        ..PairingConfig::default()
    });
    let mut sim = Simulator::new(scenario.clone()).map_err(|e| format!("{e:?}"))?;
    let ports = Mem::default();
    let period_ns = (1e9 / scenario.control.rate_hz).round() as u64;
    let mut delayed: VecDeque<Box<StripeSample>> = VecDeque::new();
    let mut exact: HashMap<u64, RobotState> = HashMap::new();
    let mut truth = Vec::new();
    let mut errors = Vec::new();
    let (mut steps, mut servo_start_ns) = (0u64, None);
    let ticks = (seconds * scenario.control.rate_hz) as usize;
    let mut last_source = 0;
    for k in 0..ticks {
        let clock = OFFSET_NS + sim.time_ns();
        let mut sample = Box::<StripeSample>::default();
        sim.sample(clock, &mut sample);
        delayed.push_back(sample);
        let mut robot = RobotState::default();
        sim.robot_state(clock, &mut robot);
        exact.insert(clock, robot);
        let mut t = SimTruth::default();
        sim.truth(clock, &mut t);
        if k % STATE_EVERY == 1 && (sim.time_ns() as f64) * 1e-9 < states_until_s {
            ports.robots.borrow_mut().push_back(robot);
        }
        if delayed.len() > SAMPLE_DELAY {
            *ports.sample.borrow_mut() = delayed.pop_front();
        }
        let mut state = ServoState::Starting;
        around_tick(&mut || {
            state = control.tick(
                &ports,
                TickTiming {
                    wake_ns: clock,
                    deadline_ns: clock,
                    period_ns,
                    by_deadline: true,
                },
            );
        });
        let relay = control.relay();
        while relay.take_status().is_some() || relay.take_record().is_some() {}
        while control.take_event().is_some() {}
        // Each new step: its pose against the robot's exact pose then.
        let status = control.last_status();
        let sources = status.counters.samples_used + status.counters.rejected_samples();
        if sources > last_source {
            last_source = sources;
            let used = control.paired_robot();
            let at = exact
                .get(&used.header.stamp_ns)
                .ok_or("a step used a pose at a stamp no robot state had")?;
            let dp = Vector3::from(used.camera_in_world.position_m)
                - Vector3::from(at.camera_in_world.position_m);
            let dq = rotation(used.camera_in_world.orientation_wxyz)
                .angle_to(&rotation(at.camera_in_world.orientation_wxyz));
            errors.push((dp.norm() * 1e3, dq.to_degrees()));
            steps += 1;
        }
        if servo_start_ns.is_none() && matches!(state, ServoState::Servoing | ServoState::Converged)
        {
            servo_start_ns = Some(t.header.sim_time_ns);
        }
        truth.push(t);
        if let Some(c) = ports.command.take() {
            let w = c.twist_in_camera;
            sim.command(w.linear_m_s, w.angular_rad_s, c.is_halt(), c.header.seq);
        }
        sim.advance();
    }
    Ok(Flight {
        truth,
        servo_start_ns,
        errors,
        steps,
        control,
    })
}
