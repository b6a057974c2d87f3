//! One closed-loop run in a single process, in lockstep: the simulator
//! renders a frame (the stripe sample, the robot state and the truth, in
//! reach-sim's order), reachd's own loop tick (`reach_rt::control_loop::ControlLoop::
//! tick`) takes them, the robot takes the command that tick published and
//! advances one period. The tick is reachd's, whole: the repeated-sample and
//! layout rules, the stale-input and deadline-miss halts, the control
//! requests (an arm at [`Limits::arm_at_ns`] goes through `{ns}/control`'s
//! queue as an operator's Arm does, judged by the loop's sensor rule), the
//! command's halt flag and state. Many cases run in parallel and every run
//! is reproducible. The process path (`reach demo`) produces the same
//! trajectory (tested).
//!
//! What it leaves out, precisely:
//! - the wait for the tick: no timer, sample notification or spin. Each tick
//!   wakes exactly at its deadline, at the frame's time on a clock that is
//!   the sim time (plus one second, so no stamp is 0), and finds exactly one
//!   new sample; so no deadline is ever missed and input never goes stale
//!   here (those rules run, and cannot fire);
//! - iceoryx2: the ports are memory ([`LoopPorts`] over one sample, one
//!   robot state and one command slot), so a payload of another layout
//!   cannot fail to open a service (the header's layout check still runs),
//!   and nothing is lost or late in transport;
//! - the relay and helper threads: this harness submits the arm request,
//!   takes its answer, and discards statuses, control records and events;
//! - the loop driver's work accounting (`record_work`: CPU time, overruns,
//!   connection ticks) and the allocator's counters, which measure a
//!   process, not a trajectory.

use ipc_types::{
    ControlKind, ControlRequest, LAYOUT_VERSION, RobotState, ServoState, SimTruth, StripeSample,
    TwistCommand, refusal,
};
use nalgebra::Vector3;
use reach_core::servo::{Output, Servo, ServoConfig};
use reach_rt::control_loop::{ControlLoop, LoopPorts, TickTiming};
use reach_sim::Simulator;
use reach_sim::metrics::{self, Criteria, Evaluation, Tolerance};
use reach_sim::scenario::Scenario;
use std::cell::Cell;

/// Why a run could not be made.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LockstepError {
    /// The servo config is invalid.
    #[error("servo config: {0}")]
    Config(String),
    /// The scenario cannot be simulated.
    #[error("scenario: {0}")]
    Scenario(String),
    /// The loop refused the arm request (a [`refusal`] text).
    #[error("arm refused: {0}")]
    ArmRefused(&'static str),
    /// The run ended before any sample.
    #[error("the run produced no samples")]
    NoSamples,
}

/// When a run stops and how it is judged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Sim time limit, seconds (the scenario's duration by default).
    pub time_limit_s: f64,
    /// Settle time after convergence before the final error (5/λ_t).
    pub settle_s: f64,
    /// A stripe off the grasping face this long is lost, seconds ("off":
    /// fewer points on the face than the profile stage's smallest segment).
    pub stripe_lost_after_s: f64,
    /// Start disarmed and arm (with the configured goal) on the first
    /// sample at or after this sim time, as an operator's Arm does; `None`:
    /// as configured (`start_armed`).
    pub arm_at_ns: Option<u64>,
    /// The daemon's `[rig] hand_eye` (what it believes the mount is; the
    /// scenario's true mount by default, the reference run).
    pub hand_eye: reach_config::HandEyeSpec,
}

impl Limits {
    /// The scenario's time limit, 5/λ_t of settling, 0.1 s of stripe loss.
    #[must_use]
    pub fn for_scenario(scenario: &Scenario) -> Self {
        Self {
            time_limit_s: scenario.duration_s,
            settle_s: 5.0 / scenario.control.gains.translation_per_s,
            stripe_lost_after_s: 0.1,
            arm_at_ns: None,
            hand_eye: scenario.true_hand_eye(),
        }
    }

    /// §8's criteria with the scenario's tolerances.
    #[must_use]
    pub fn criteria(&self, scenario: &Scenario) -> Criteria {
        Criteria {
            tolerance: Tolerance::with_features(
                scenario.control.tolerance_theta_rad,
                scenario.control.tolerance_rho_px,
            ),
            settle_s: self.settle_s,
            time_limit_s: self.time_limit_s,
        }
    }
}

/// Per tick, for plots: sim time, |v| and |ω| commanded, the servo's state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tick {
    /// Sim time, seconds.
    pub t_s: f64,
    /// |v| commanded, m/s.
    pub v_m_s: f64,
    /// |ω| commanded, rad/s.
    pub w_rad_s: f64,
}

/// A finished run.
#[derive(Debug, Clone)]
pub struct RunRecord {
    /// Ground truth of every tick.
    pub truth: Vec<SimTruth>,
    /// What was commanded each tick.
    pub ticks: Vec<Tick>,
    /// `Servo::step` time of each tick the law ran (servoing or converged,
    /// nothing refused), nanoseconds (when timed).
    pub step_ns: Vec<u64>,
    /// Samples the servo refused after the servo phase began, by cause.
    pub refused: std::collections::BTreeMap<String, u64>,
    /// The judgement (method.md §8).
    pub evaluation: Evaluation,
}

/// One tick as an observer of [`run_observed`] sees it.
#[derive(Debug, Clone, Copy)]
pub struct Step<'a> {
    /// Tick index from 0.
    pub k: usize,
    /// Ground truth at the frame's pose.
    pub truth: &'a SimTruth,
    /// What the servo returned.
    pub output: &'a Output,
    /// `Servo::step` time as the loop measured it, when timed.
    pub step_ns: Option<u64>,
    /// The servo after the step (read-only: diagnostics such as the
    /// self-calibration's state).
    pub servo: &'a Servo,
}

/// Runs `scenario` under `config` until it has settled after converging,
/// failed, or reached the time limit. `time_steps` measures each
/// `Servo::step`.
///
/// # Errors
/// When the servo or the simulator cannot be built from the inputs.
pub fn run(
    scenario: &Scenario,
    config: &ServoConfig,
    limits: &Limits,
    time_steps: bool,
) -> Result<RunRecord, LockstepError> {
    let steps = (limits.time_limit_s * scenario.control.rate_hz).ceil() as usize + 1;
    let mut truth = Vec::with_capacity(steps);
    let mut ticks = Vec::with_capacity(steps);
    let mut step_ns = Vec::new();
    let mut refused = std::collections::BTreeMap::new();
    let mut servoing = false;
    let evaluation = run_observed(scenario, config, limits, true, time_steps, |s| {
        servoing |= matches!(s.output.state, ServoState::Servoing | ServoState::Converged);
        let law_ran = s.output.rejection.is_none()
            && matches!(s.output.state, ServoState::Servoing | ServoState::Converged);
        if let (Some(ns), true) = (s.step_ns, law_ran) {
            step_ns.push(ns);
        }
        if let (Some(why), true) = (s.output.rejection, servoing) {
            *refused.entry(why.to_string()).or_insert(0) += 1;
        }
        truth.push(*s.truth);
        ticks.push(Tick {
            t_s: s.truth.header.sim_time_ns as f64 * 1e-9,
            v_m_s: s.output.twist.v.norm(),
            w_rad_s: s.output.twist.w.norm(),
        });
    })?;
    Ok(RunRecord {
        truth,
        ticks,
        step_ns,
        refused,
        evaluation,
    })
}

/// The loop's ports in memory: the frame's sample and robot state, and the
/// command slot.
struct MemoryPorts {
    sample: Box<StripeSample>,
    fresh: Cell<bool>,
    robot: Cell<Option<RobotState>>,
    command: Cell<Option<TwistCommand>>,
}

impl LoopPorts for MemoryPorts {
    type Stripe<'a> = &'a StripeSample;

    fn newest_stripe(&self) -> Option<&StripeSample> {
        self.fresh.replace(false).then_some(&*self.sample)
    }

    fn next_robot(&self) -> Option<RobotState> {
        self.robot.take()
    }

    fn send_command(&self, command: TwistCommand) -> bool {
        self.command.set(Some(command));
        true
    }
}

/// The clock of the harness: the sim time, one second on (no stamp is 0).
const CLOCK_OFFSET_NS: u64 = 1_000_000_000;

/// The operator's Arm (with the goal the servo holds), submitted once the
/// frame's time reaches `arm_at_ns`; a refusal for want of a sensor is
/// retried next tick, as an operator would.
#[derive(Debug)]
struct Arming {
    at_ns: Option<u64>,
    pending: bool,
    done: bool,
}

impl Arming {
    fn submit(&mut self, control: &ControlLoop, now_ns: u64) {
        if self.done || self.pending || self.at_ns.is_none_or(|at| now_ns < at) {
            return;
        }
        let request = ControlRequest {
            layout_version: LAYOUT_VERSION,
            kind: ControlKind::Arm as u32,
            use_current_goal: 1,
            ..ControlRequest::default()
        };
        self.pending = control.relay().submit(0, request);
    }

    fn answered(&mut self, control: &ControlLoop) -> Result<(), LockstepError> {
        let Some((_, answer)) = control.relay().take_answer() else {
            return Ok(());
        };
        self.pending = false;
        match answer.refusal {
            refusal::NONE => self.done = true,
            refusal::NO_SENSOR => {}
            code => return Err(LockstepError::ArmRefused(refusal::text(code))),
        }
        Ok(())
    }
}

/// Builds the loop reachd would run for `config` (with reachd's default
/// safety settings) and the simulator.
fn build(
    scenario: &Scenario,
    config: &ServoConfig,
    limits: &Limits,
) -> Result<(ControlLoop, Simulator), LockstepError> {
    let servo = match limits.arm_at_ns {
        Some(_) => Servo::new(&ServoConfig {
            start_armed: false,
            ..config.clone()
        }),
        None => Servo::new(config),
    }
    .map_err(|e| LockstepError::Config(e.to_string()))?;
    let daemon = reach_rt::config::DaemonConfig::defaults();
    let control =
        ControlLoop::in_process(servo, daemon.stale_after_s, daemon.max_consecutive_misses)
            .with_hand_eye(&limits.hand_eye);
    let sim =
        Simulator::new(scenario.clone()).map_err(|e| LockstepError::Scenario(e.to_string()))?;
    Ok((control, sim))
}

/// One tick: the frame in, reachd's tick, the command out to the robot.
/// Returns the servo's output of the tick.
fn tick(
    control: &mut ControlLoop,
    sim: &mut Simulator,
    ports: &mut MemoryPorts,
    truth: &mut SimTruth,
    period_ns: u64,
) -> Option<Output> {
    // Rendered in reach-sim's order: the sample, the robot state, the truth.
    let clock_ns = CLOCK_OFFSET_NS + sim.time_ns();
    sim.sample(clock_ns, &mut ports.sample);
    let mut robot = RobotState::default();
    sim.robot_state(clock_ns, &mut robot);
    sim.truth(clock_ns, truth);
    ports.robot.set(Some(robot));
    ports.fresh.set(true);
    control.tick(
        &*ports,
        TickTiming {
            wake_ns: clock_ns,
            deadline_ns: clock_ns,
            period_ns,
            by_deadline: true,
        },
    );
    let relay = control.relay();
    while relay.take_status().is_some() || relay.take_record().is_some() {}
    while control.take_event().is_some() {}
    if let Some(c) = ports.command.take() {
        let t = c.twist_in_camera;
        sim.command(t.linear_m_s, t.angular_rad_s, c.is_halt(), c.header.seq);
    }
    control.last_output().copied()
}

/// The loop of [`run`], handing every tick to `observe`. With `stop_early`
/// it ends once settled after convergence, on a lost stripe or on
/// divergence; without, it runs to the time limit (the judgement is the same).
///
/// # Errors
/// When the servo or the simulator cannot be built from the inputs, or the
/// loop refuses the arm request for another reason than a missing sensor.
pub fn run_observed(
    scenario: &Scenario,
    config: &ServoConfig,
    limits: &Limits,
    stop_early: bool,
    time_steps: bool,
    mut observe: impl FnMut(&Step<'_>),
) -> Result<Evaluation, LockstepError> {
    let (mut control, mut sim) = build(scenario, config, limits)?;
    let criteria = limits.criteria(scenario);
    let n_goal = Vector3::from(scenario.goal.normal_in_goal).normalize();
    let dt = 1.0 / scenario.control.rate_hz;
    let period_ns = (dt * 1e9).round() as u64;
    let steps = (limits.time_limit_s / dt).round() as usize;
    let lost_ticks = (limits.stripe_lost_after_s / dt).ceil().max(1.0) as usize;
    let settle_ticks = (limits.settle_s / dt).ceil() as usize;
    let mut ports = MemoryPorts {
        sample: Box::default(),
        fresh: Cell::new(false),
        robot: Cell::new(None),
        command: Cell::new(None),
    };
    let mut arming = Arming {
        at_ns: limits.arm_at_ns,
        pending: false,
        done: false,
    };
    // What the judgement needs: the truth of every tick.
    let mut truth: Vec<SimTruth> = Vec::with_capacity(steps);
    let (mut servo_start_ns, mut lost_since, mut stripe_lost_ns) = (None, None, None);
    let mut start_distance = 0.0;
    let mut inside_for = 0usize;
    for k in 0..steps {
        arming.submit(&control, sim.time_ns());
        let mut t = SimTruth::default();
        let Some(out) = tick(&mut control, &mut sim, &mut ports, &mut t, period_ns) else {
            return Err(LockstepError::NoSamples);
        };
        arming.answered(&control)?;
        let now_ns = t.header.sim_time_ns;
        if servo_start_ns.is_none()
            && matches!(out.state, ServoState::Servoing | ServoState::Converged)
        {
            servo_start_ns = Some(now_ns);
            start_distance = metrics::distance_to_goal(&t);
        }
        // Ground truth, not the servo's view: the simulator put fewer stripe
        // points on the face than any line fit of the profile stage needs.
        if sim.stripe_points_on_face() < config.profile.min_segment_points {
            let since = *lost_since.get_or_insert(k);
            if k + 1 - since >= lost_ticks && stripe_lost_ns.is_none() {
                stripe_lost_ns = Some(truth.get(since).map_or(now_ns, |s| s.header.sim_time_ns));
            }
        } else {
            lost_since = None;
        }
        let first_tau = truth.first().map_or(t.tau, |s| s.tau);
        inside_for =
            if servo_start_ns.is_some() && metrics::inside(&t, first_tau, &criteria.tolerance) {
                inside_for + 1
            } else {
                0
            };
        let diverged = servo_start_ns.is_some() && metrics::diverged(&t, start_distance);
        observe(&Step {
            k,
            truth: &t,
            output: &out,
            step_ns: time_steps.then(|| control.last_status().timing.step_ns),
            servo: control.servo(),
        });
        truth.push(t);
        if stop_early && (stripe_lost_ns.is_some() || diverged || inside_for > settle_ticks) {
            break;
        }
        sim.advance();
    }
    metrics::evaluate(&truth, servo_start_ns, stripe_lost_ns, &n_goal, &criteria)
        .ok_or(LockstepError::NoSamples)
}
