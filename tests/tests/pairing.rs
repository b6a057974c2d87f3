//! reachd's pairing of samples with robot poses (`[pairing] mode =
//! "interpolate"`, reach_rt::pairing): reachd's own `ControlLoop::tick`
//! closes the workcell's loop with the emulator as a robot on TF would
//! feed it: robot states at 500 Hz, out of step with the 1 kHz samples,
//! and each sample arriving 3 ms after its stamp (a camera's exposure
//! mid-time, read out and extracted). Graded by the emulator's truth: the
//! pose each step used against the robot's exact pose at the sample's
//! stamp, and the reach itself. Each tick runs registered with reachd's
//! loop allocator: it allocates nothing.

use ipc_types::{RobotState, SimTruth, StripeSample, TwistCommand};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use reach_core::control::ControllerKind;
use reach_core::servo::Servo;
use reach_launcher::lockstep::Limits;
use reach_rt::control_loop::{ControlLoop, LoopPorts, TickTiming};
use reach_rt::pairing::{PairingConfig, PairingMode};
use reach_rt::pool_alloc::{
    LoopAllocator, heap_allocations_in_loop, pool_allocations, register_loop_thread,
    unregister_loop_thread,
};
use reach_sim::{Simulator, metrics};
use reach_tests::{scenario, servo_config};
use std::cell::{Cell, RefCell};
use std::collections::{HashMap, VecDeque};
use std::sync::Mutex;

#[global_allocator]
static GLOBAL: LoopAllocator = LoopAllocator;

/// The allocator watches one thread: one run at a time.
static ONE_LOOP: Mutex<()> = Mutex::new(());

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

const OFFSET_NS: u64 = 1_000_000_000;
const STATE_EVERY: usize = 2;
const SAMPLE_DELAY: usize = 3;

fn rotation(wxyz: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(wxyz[0], wxyz[1], wxyz[2], wxyz[3]))
}

struct Outcome {
    truth: Vec<SimTruth>,
    servo_start_ns: Option<u64>,
    /// Per step: the pose error, mm and degrees.
    errors: Vec<(f64, f64)>,
    steps: u64,
    /// Allocations the ticks made (heap or pool).
    heap_allocations: u64,
    control: ControlLoop,
}

/// The workcell for `seconds`, robot states delivered until `states_until_s`.
fn fly(seconds: f64, states_until_s: f64) -> Outcome {
    let s = scenario("workcell");
    let servo = Servo::new(&servo_config(&s, ControllerKind::Quaternion)).unwrap();
    let mut control = ControlLoop::in_process(servo, 0.05, 10).with_pairing(&PairingConfig {
        mode: PairingMode::Interpolate,
        ..PairingConfig::default()
    });
    let mut sim = Simulator::new(s.clone()).unwrap();
    let ports = Mem::default();
    let period_ns = (1e9 / s.control.rate_hz).round() as u64;
    let mut delayed: VecDeque<Box<StripeSample>> = VecDeque::new();
    let mut exact: HashMap<u64, RobotState> = HashMap::new();
    let mut out = Outcome {
        truth: Vec::new(),
        servo_start_ns: None,
        errors: Vec::new(),
        steps: 0,
        heap_allocations: 0,
        control: ControlLoop::in_process(
            Servo::new(&servo_config(&s, ControllerKind::Quaternion)).unwrap(),
            0.05,
            10,
        ),
    };
    let steps = (seconds * s.control.rate_hz) as usize;
    let _one = ONE_LOOP
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let before = (heap_allocations_in_loop(), pool_allocations());
    let mut last_source = 0;
    for k in 0..steps {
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
        // Only the tick on the loop allocator's books (the harness around
        // it allocates).
        register_loop_thread();
        let state = control.tick(
            &ports,
            TickTiming {
                wake_ns: clock,
                deadline_ns: clock,
                period_ns,
                by_deadline: true,
            },
        );
        unregister_loop_thread();
        let relay = control.relay();
        while relay.take_status().is_some() || relay.take_record().is_some() {}
        while control.take_event().is_some() {}
        // Each new step: its pose against the robot's exact pose then.
        let status = control.last_status();
        if status.counters.samples_used + status.counters.rejected_samples() > last_source {
            last_source = status.counters.samples_used + status.counters.rejected_samples();
            let used = control.paired_robot();
            let truth = exact[&used.header.stamp_ns];
            let dp = Vector3::from(used.camera_in_world.position_m)
                - Vector3::from(truth.camera_in_world.position_m);
            let dq = rotation(used.camera_in_world.orientation_wxyz)
                .angle_to(&rotation(truth.camera_in_world.orientation_wxyz));
            out.errors.push((dp.norm() * 1e3, dq.to_degrees()));
            out.steps += 1;
        }
        if out.servo_start_ns.is_none()
            && matches!(
                state,
                ipc_types::ServoState::Servoing | ipc_types::ServoState::Converged
            )
        {
            out.servo_start_ns = Some(t.header.sim_time_ns);
        }
        out.truth.push(t);
        if let Some(c) = ports.command.take() {
            let w = c.twist_in_camera;
            sim.command(w.linear_m_s, w.angular_rad_s, c.is_halt(), c.header.seq);
        }
        sim.advance();
    }
    // In-memory ports loan nothing: neither the heap nor the pool served
    // the ticks anything.
    out.heap_allocations = heap_allocations_in_loop() - before.0 + (pool_allocations() - before.1);
    out.control = control;
    out
}

/// The `q` quantile of `v`.
fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

#[test]
fn states_at_500_hz_out_of_step_with_late_samples_pair_within_the_target_and_the_reach_converges() {
    let s = scenario("workcell");
    let run = fly(s.duration_s, f64::INFINITY);
    let counters = run.control.last_status().counters;
    let mut mm: Vec<f64> = run.errors.iter().map(|e| e.0).collect();
    let mut deg: Vec<f64> = run.errors.iter().map(|e| e.1).collect();
    let (mm50, mm99, mm_max) = (
        quantile(&mut mm, 0.5),
        quantile(&mut mm, 0.99),
        quantile(&mut mm, 1.0),
    );
    let (d50, d99, d_max) = (
        quantile(&mut deg, 0.5),
        quantile(&mut deg, 0.99),
        quantile(&mut deg, 1.0),
    );
    eprintln!(
        "{} steps; pose error p50/p99/max {mm50:.5}/{mm99:.5}/{mm_max:.5} mm, \
         {d50:.6}/{d99:.6}/{d_max:.6}°; samples used {}, unpaired {}",
        run.steps, counters.samples_used, counters.unpaired_samples
    );
    // The target at the 99th percentile. The emulated robot takes
    // each command's velocity at once (no acceleration limit); across such
    // a kink a straight interpolation between states 2 ms apart is off by
    // up to Δv·Δt/4 (0.25 m/s: 0.125 mm), which a real arm's limited
    // acceleration does not produce: the largest error is reported, and
    // held to that bound.
    assert_eq!(run.heap_allocations, 0, "the ticks allocated");
    assert!(mm99 < 0.05 && d99 < 0.01, "p99 {mm99:.4} mm, {d99:.5}°");
    assert!(
        mm_max < 0.13 && d_max < 0.05,
        "max {mm_max:.4} mm, {d_max:.5}°"
    );
    // Every sample after the first states pairs: a state every 2 ms, a
    // sample 3 ms late, a 20 ms gap allowed.
    assert!(counters.unpaired_samples <= 2, "{counters:?}");
    assert!(
        run.steps as f64 > 0.9 * s.duration_s * s.control.rate_hz,
        "{}",
        run.steps
    );
    let limits = Limits::for_scenario(&s);
    let n_goal = Vector3::from(s.goal.normal_in_goal).normalize();
    let e = metrics::evaluate(
        &run.truth,
        run.servo_start_ns,
        None,
        &n_goal,
        &limits.criteria(&s),
    )
    .unwrap();
    assert!(e.success, "{e:?}");
    eprintln!(
        "converged at {:.2} s, final position error {:.3} mm",
        e.convergence_time_s.unwrap_or(f64::NAN),
        e.final_error.position_m * 1e3
    );
}

#[test]
fn when_the_robot_states_stop_samples_go_unpaired_counted_and_the_loop_halts() {
    let run = fly(3.0, 1.0);
    let status = run.control.last_status();
    // 2 s without states: every sample of them waits, is passed over for
    // the next or times out, and is counted unpaired; none is stepped on.
    assert!(
        status.counters.unpaired_samples > 1900,
        "{:?}",
        status.counters
    );
    assert_eq!(status.state, ipc_types::ServoState::Halted as u32);
    assert_eq!(run.heap_allocations, 0, "the ticks allocated");
    assert!(status.counters.stale_ticks > 1900, "{:?}", status.counters);
}
