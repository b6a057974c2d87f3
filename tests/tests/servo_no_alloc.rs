//! `Servo::step` allocates nothing once built (style.md §3): a counting
//! global allocator armed only around the calls, on this thread.

use ipc_types::{RobotState, StripeSample};
use reach_core::control::ControllerKind;
use reach_core::servo::{Inputs, Servo};
use reach_sim::Simulator;
use reach_tests::{scenario, servo_config};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

struct Counting;
static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
thread_local! {
    static ARMED: Cell<bool> = const { Cell::new(false) };
}

// SAFETY: forwards to the system allocator; only counts.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if ARMED.with(Cell::get) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if ARMED.with(Cell::get) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// The count is global: one test at a time, or one's armed allocations
/// (the first test's probe) land in the other's window.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn count_step_allocations(name: &str, controller: ControllerKind) -> u64 {
    let s = scenario(name);
    let mut sim = Simulator::new(s.clone()).expect("sim");
    let mut servo = Servo::new(&servo_config(&s, controller)).expect("servo");
    let mut sample = Box::new(StripeSample::default());
    let mut robot = RobotState::default();
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    for k in 0..11_000u64 {
        sim.sample(0, &mut sample);
        sim.robot_state(0, &mut robot);
        let warm = k >= 1_000;
        ARMED.with(|a| a.set(warm));
        let out = servo.step(&Inputs {
            sample: &sample,
            robot: &robot,
        });
        ARMED.with(|a| a.set(false));
        sim.command(out.twist.v.into(), out.twist.w.into(), out.halt, k + 1);
        sim.advance();
    }
    ALLOCATIONS.load(Ordering::Relaxed) - before
}

#[test]
fn step_allocates_nothing_over_ten_thousand_warm_calls() {
    let _one = ONE_AT_A_TIME
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    // The counter must see allocations at all, or the test proves nothing.
    ARMED.with(|a| a.set(true));
    let probe = std::hint::black_box(vec![1u8; 16]);
    ARMED.with(|a| a.set(false));
    assert!(ALLOCATIONS.load(Ordering::Relaxed) >= 1 && probe.len() == 16);

    for (name, controller) in [
        ("workcell", ControllerKind::Quaternion),
        ("workcell", ControllerKind::IbvsKf),
        ("paper", ControllerKind::Quaternion),
        // A moving part, its motion estimated and fed forward, centred.
        ("moving", ControllerKind::Quaternion),
        ("moving", ControllerKind::IbvsKf),
    ] {
        let n = count_step_allocations(name, controller);
        assert_eq!(
            n,
            0,
            "{name}/{}: {n} allocations in step",
            controller.name()
        );
    }
}

#[test]
fn the_face_motion_filter_allocates_nothing() {
    use nalgebra::Vector3;
    use reach_core::face_motion::{FaceMotion, FaceMotionConfig, FaceSample};
    let _one = ONE_AT_A_TIME
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let mut f = FaceMotion::new(FaceMotionConfig::default());
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    ARMED.with(|a| a.set(true));
    let mut seen = 0usize;
    for k in 0..5_000u32 {
        let t = f64::from(k) * 1e-3;
        // A face approaching at 0.1 m/s and turning slowly; one outlier,
        // then a jump of 5 cm for good.
        let jump = if k == 2_000 || k >= 3_000 { 0.05 } else { 0.0 };
        let n = Vector3::new(0.2 + 0.01 * t, -0.1, 1.0);
        let sample = FaceSample {
            time_s: t,
            normal_w: n,
            normal_age_s: 0.0195,
            distance_m: 0.6 - 0.1 * t + jump,
            camera_rate_m_s: 0.0,
        };
        let _ = f.update(&sample, 0.0005, 0.002);
        seen += usize::from(f.estimate().is_some()) + usize::from(f.predict(0.05).is_some());
    }
    ARMED.with(|a| a.set(false));
    assert_eq!(ALLOCATIONS.load(Ordering::Relaxed) - before, 0);
    assert!(
        seen > 9_000 && f.resets() == 1,
        "{seen} estimates, {} resets",
        f.resets()
    );
}
