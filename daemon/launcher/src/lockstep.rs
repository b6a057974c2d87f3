//! One closed-loop run in a single process, in lockstep: the simulator
//! renders a frame, the servo steps on it exactly as reachd's loop does
//! (`Servo::step` on the sample and the robot state of the same tick), the
//! robot takes the command and advances one period. No shared memory and no
//! clock, so many cases run in parallel and every run is reproducible. The
//! process path (`reach demo`) produces the same trajectory (tested).

use ipc_types::ServoState;
use ipc_types::{RobotState, SimTruth, StripeSample};
use nalgebra::Vector3;
use reach_core::servo::{Inputs, Output, Servo, ServoConfig};
use reach_sim::Simulator;
use reach_sim::metrics::{self, Criteria, Evaluation, Tolerance};
use reach_sim::scenario::Scenario;
use std::time::Instant;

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
    /// `Servo::step` time, when timed.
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
) -> Result<RunRecord, String> {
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

/// The loop of [`run`], handing every tick to `observe`. With `stop_early`
/// it ends once settled after convergence, on a lost stripe or on
/// divergence; without, it runs to the time limit (the judgement is the same).
///
/// # Errors
/// When the servo or the simulator cannot be built from the inputs.
pub fn run_observed(
    scenario: &Scenario,
    config: &ServoConfig,
    limits: &Limits,
    stop_early: bool,
    time_steps: bool,
    mut observe: impl FnMut(&Step<'_>),
) -> Result<Evaluation, String> {
    let mut servo = match limits.arm_at_ns {
        Some(_) => Servo::new(&ServoConfig {
            start_armed: false,
            ..config.clone()
        }),
        None => Servo::new(config),
    }
    .map_err(|e| e.to_string())?;
    let mut sim = Simulator::new(scenario.clone()).map_err(|e| e.to_string())?;
    let criteria = limits.criteria(scenario);
    let n_goal = Vector3::from(scenario.goal.normal_in_goal).normalize();
    let dt = 1.0 / scenario.control.rate_hz;
    let steps = (limits.time_limit_s / dt).round() as usize;
    let lost_ticks = (limits.stripe_lost_after_s / dt).ceil().max(1.0) as usize;
    let settle_ticks = (limits.settle_s / dt).ceil() as usize;
    let mut sample = Box::<StripeSample>::default();
    let mut robot = RobotState::default();
    // What the judgement needs: the truth of every tick.
    let mut truth: Vec<SimTruth> = Vec::with_capacity(steps);
    let (mut servo_start_ns, mut lost_since, mut stripe_lost_ns) = (None, None, None);
    let mut start_distance = 0.0;
    let mut inside_for = 0usize;
    let mut armed_once = false;
    for k in 0..steps {
        let mut t = SimTruth::default();
        sim.truth(0, &mut t);
        sim.sample(0, &mut sample);
        sim.robot_state(0, &mut robot);
        if limits
            .arm_at_ns
            .is_some_and(|at| !armed_once && t.header.sim_time_ns >= at)
        {
            servo.arm(None, true).map_err(|r| r.to_string())?;
            armed_once = true;
        }
        let begin = time_steps.then(Instant::now);
        let out = servo.step(&Inputs {
            sample: &sample,
            robot: &robot,
        });
        let step_ns = begin.map(|b| u64::try_from(b.elapsed().as_nanos()).unwrap_or(u64::MAX));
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
            step_ns,
            servo: &servo,
        });
        truth.push(t);
        if stop_early && (stripe_lost_ns.is_some() || diverged || inside_for > settle_ticks) {
            break;
        }
        sim.command(
            out.twist.v.into(),
            out.twist.w.into(),
            out.halt,
            k as u64 + 1,
        );
        sim.advance();
    }
    metrics::evaluate(&truth, servo_start_ns, stripe_lost_ns, &n_goal, &criteria)
        .ok_or_else(|| "the run produced no samples".into())
}
