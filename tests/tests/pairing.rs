//! reachd's pairing of samples with robot poses (`[pairing] mode =
//! "interpolate"`, reach_rt::pairing): reachd's own `ControlLoop::tick`
//! closes the workcell's loop with the emulator as a robot on TF would
//! feed it: robot states at 500 Hz, out of step with the 1 kHz samples,
//! and each sample arriving 3 ms after its stamp (a camera's exposure
//! mid-time, read out and extracted). Graded by the emulator's truth: the
//! pose each step used against the robot's exact pose at the sample's
//! stamp, and the reach itself. Each tick runs registered with reachd's
//! loop allocator: it allocates nothing.

use nalgebra::Vector3;
use reach_launcher::lockstep::Limits;
use reach_launcher::pairing_flight::{Flight, fly};
use reach_rt::pool_alloc::{
    LoopAllocator, heap_allocations_in_loop, pool_allocations, register_loop_thread,
    unregister_loop_thread,
};
use reach_sim::metrics;
use reach_tests::scenario;
use std::sync::Mutex;

#[global_allocator]
static GLOBAL: LoopAllocator = LoopAllocator;

/// The allocator watches one thread: one run at a time.
static ONE_LOOP: Mutex<()> = Mutex::new(());

/// The workcell's flight (reach_launcher::pairing_flight, which reach-bench
/// ros flies too) for `seconds`, robot states delivered until
/// `states_until_s`, with the allocations its ticks made (heap or pool; the
/// harness around them allocates, off the loop allocator's books).
fn flown(seconds: f64, states_until_s: f64) -> (Flight, u64) {
    let _one = ONE_LOOP
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let before = (heap_allocations_in_loop(), pool_allocations());
    let flight = fly(&scenario("workcell"), seconds, states_until_s, |tick| {
        register_loop_thread();
        tick();
        unregister_loop_thread();
    })
    .expect("the flight starts");
    // In-memory ports loan nothing: neither the heap nor the pool served
    // the ticks anything.
    let allocations = heap_allocations_in_loop() - before.0 + (pool_allocations() - before.1);
    (flight, allocations)
}

/// The `q` quantile of `v`.
fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

#[test]
fn states_at_500_hz_out_of_step_with_late_samples_pair_within_the_target_and_the_reach_converges() {
    let s = scenario("workcell");
    let (run, allocations) = flown(s.duration_s, f64::INFINITY);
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
    assert_eq!(allocations, 0, "the ticks allocated");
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
    let (run, allocations) = flown(3.0, 1.0);
    let status = run.control.last_status();
    // 2 s without states: every sample of them waits, is passed over for
    // the next or times out, and is counted unpaired; none is stepped on.
    assert!(
        status.counters.unpaired_samples > 1900,
        "{:?}",
        status.counters
    );
    assert_eq!(status.state, ipc_types::ServoState::Halted as u32);
    assert_eq!(allocations, 0, "the ticks allocated");
    assert!(status.counters.stale_ticks > 1900, "{:?}", status.counters);
}
