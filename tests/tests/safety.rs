//! Safety rules of the servo and the loop (architecture.md, reachd): bad
//! samples are rejected and counted, never panic; consecutive deadline
//! misses halt; everything recovers by itself when good input returns.

use crossbeam_queue::ArrayQueue;
use ipc_types::{
    LAYOUT_VERSION, RobotState, ServoState, ServoStatus, StripeSample, TwistCommand,
    service as leaf,
};
use reach_core::control::ControllerKind;
use reach_core::servo::{Inputs, Rejection, Servo};
use reach_rt::control_loop::{ControlLoop, EVENT_QUEUE, Ports, Shared, TickTiming};
use reach_rt::ipc::{monotonic_ns, service};
use reach_sim::Simulator;
use reach_tests::{Feeder, scenario, servo_config, unique_namespace};
use std::sync::Arc;

#[test]
fn backwards_time_bad_robot_states_and_bad_counts_are_rejected_and_counted_by_cause() {
    let s = scenario("workcell");
    let mut sim = Simulator::new(s.clone()).unwrap();
    let mut servo = Servo::new(&servo_config(&s, ControllerKind::Quaternion)).unwrap();
    let mut sample = Box::new(StripeSample::default());
    let mut robot = RobotState::default();
    for _ in 0..5 {
        sim.sample(0, &mut sample);
        sim.robot_state(0, &mut robot);
        assert!(
            servo
                .step(&Inputs {
                    sample: &sample,
                    robot: &robot
                })
                .rejection
                .is_none()
        );
        sim.advance();
    }
    sim.sample(0, &mut sample);
    sim.robot_state(0, &mut robot);

    let mut older = sample.clone();
    older.header.sim_time_ns = 1;
    assert_eq!(
        servo
            .step(&Inputs {
                sample: &older,
                robot: &robot
            })
            .rejection,
        Some(Rejection::Backwards)
    );

    let out = servo.step(&Inputs {
        sample: &older,
        robot: &robot,
    });
    assert!(out.halt && out.state == ServoState::Halted && out.twist.v.norm() == 0.0);

    let mut bad_robot = robot;
    bad_robot.camera_in_world.orientation_wxyz = [2.0, 0.0, 0.0, 0.0];
    assert_eq!(
        servo
            .step(&Inputs {
                sample: &sample,
                robot: &bad_robot
            })
            .rejection,
        Some(Rejection::RobotState)
    );

    let mut wrong_sheets = sample.clone();
    wrong_sheets.sheet_count = 3;
    assert_eq!(
        servo
            .step(&Inputs {
                sample: &wrong_sheets,
                robot: &robot
            })
            .rejection,
        Some(Rejection::SheetCount)
    );

    let mut over = sample.clone();
    over.sheets[0].point_count = ipc_types::MAX_POINTS as u32 + 1;
    assert_eq!(
        servo
            .step(&Inputs {
                sample: &over,
                robot: &robot
            })
            .rejection,
        Some(Rejection::Capacity)
    );

    let c = servo.counters();
    assert_eq!(
        (
            c.rejected_backwards,
            c.rejected_robot_state,
            c.rejected_sheet_count,
            c.rejected_capacity,
            c.rejected_samples(),
        ),
        (2, 1, 1, 1, 5),
        "each cause under its own counter"
    );
    // Good input again: servoing resumes by itself.
    let out = servo.step(&Inputs {
        sample: &sample,
        robot: &robot,
    });
    assert!(out.rejection.is_none() && !out.halt, "{out:?}");
}

/// The loop under test as reachd runs it, on a fresh namespace: its ports,
/// its relay thread, a feeder publishing reach-sim's workcell in reach-sim's
/// order, and the emulator.
struct LoopRig {
    ns: String,
    ports: Ports,
    _relay: reach_rt::relay::RelayThread,
    feeder: Feeder,
    control: ControlLoop,
    sim: Simulator,
}

impl LoopRig {
    fn new(tag: &str, max_misses: u32) -> Self {
        let ns = unique_namespace(tag);
        let s = scenario("workcell");
        let ports = Ports::open(&ns).unwrap();
        let relay = reach_rt::relay::start(&ns).unwrap();
        let feeder = Feeder::new(&ns);
        let servo = Servo::new(&servo_config(&s, ControllerKind::Quaternion)).unwrap();
        let control = ControlLoop::new(
            servo,
            0.05,
            max_misses,
            Arc::new(Shared::default()),
            Arc::new(ArrayQueue::new(EVENT_QUEUE)),
            relay.relay(),
        );
        Self {
            ns,
            ports,
            _relay: relay,
            feeder,
            control,
            sim: Simulator::new(s).unwrap(),
        }
    }

    /// One tick as reachd's loop runs it: the emulator's frame (edited by
    /// `edit`) published in reach-sim's order, the emulator advanced, then
    /// `ControlLoop::tick` woken `late_ns` after its deadline.
    fn tick(&mut self, late_ns: u64, edit: impl FnOnce(&mut StripeSample)) -> ServoState {
        self.feeder.publish_with(&mut self.sim, edit);
        self.sim.advance();
        let wake = monotonic_ns();
        self.control.tick(
            &self.ports,
            TickTiming {
                wake_ns: wake,
                deadline_ns: wake - late_ns,
                period_ns: PERIOD_NS,
                by_deadline: true,
            },
        )
    }
}

const PERIOD_NS: u64 = 1_000_000;

#[test]
fn consecutive_deadline_misses_halt_and_on_time_ticks_resume() {
    let max_misses = 5;
    let mut rig = LoopRig::new("miss", max_misses);
    let node = reach_rt::ipc::node("miss-probe").unwrap();
    let commands = service::<TwistCommand>(&node, &rig.ns, leaf::COMMAND)
        .unwrap()
        .subscriber_builder()
        .buffer_size(64)
        .create()
        .unwrap();
    let mut tick = |late_ns: u64| {
        let state = rig.tick(late_ns, |_| {});
        let mut last = None;
        while let Ok(Some(c)) = commands.receive() {
            last = Some(*c.payload());
        }
        (state, last.expect("one command per tick"))
    };
    for _ in 0..10 {
        let (state, c) = tick(0);
        assert_eq!(state, ServoState::Servoing);
        assert!(!c.is_halt());
    }
    // Late by two periods, again and again.
    let mut halted_after = None;
    for k in 1..=8 {
        let (state, c) = tick(2 * PERIOD_NS);
        if state == ServoState::Halted && halted_after.is_none() {
            assert!(c.is_halt() && c.twist_in_camera.linear_m_s == [0.0; 3]);
            assert!(c.flags & ipc_types::COMMAND_SAFETY_OVERRIDE != 0);
            halted_after = Some(k);
        }
    }
    assert_eq!(
        halted_after,
        Some(max_misses as usize),
        "halt after exactly {max_misses} misses in a row"
    );
    let (state, c) = tick(0);
    assert_eq!(
        state,
        ServoState::Servoing,
        "on time again: servoing resumes"
    );
    assert!(!c.is_halt());
}

#[test]
fn a_foreign_layout_is_refused_by_the_loop_with_a_halt_and_counted() {
    let mut rig = LoopRig::new("layout", 5);
    let node = reach_rt::ipc::node("layout-probe").unwrap();
    let status = service::<ServoStatus>(&node, &rig.ns, leaf::STATUS)
        .unwrap()
        .subscriber_builder()
        .buffer_size(64)
        .create()
        .unwrap();
    let mut ticks = 0u64;
    let mut tick = |foreign: bool| {
        ticks += 1;
        let state = rig.tick(0, |x| {
            if foreign {
                x.header.layout_version = LAYOUT_VERSION + 1;
            }
        });
        // The relay thread publishes this tick's status.
        let give_up = std::time::Instant::now() + std::time::Duration::from_secs(10);
        let mut last: Option<ServoStatus> = None;
        while last.is_none_or(|x| x.header.seq < ticks) && std::time::Instant::now() < give_up {
            match status.receive() {
                Ok(Some(x)) => last = Some(*x.payload()),
                _ => std::thread::yield_now(),
            }
        }
        (state, last.expect("one status per tick"))
    };
    for _ in 0..5 {
        assert_eq!(tick(false).0, ServoState::Servoing);
    }
    let (state, st) = tick(true);
    assert_eq!(state, ServoState::Halted, "a foreign layout halts");
    assert_eq!(st.twist_in_camera.linear_m_s, [0.0; 3]);
    assert_eq!(
        (st.counters.rejected_layout, st.counters.samples_used),
        (1, 5),
        "counted under its own cause, never stepped"
    );
    assert_eq!(tick(false).0, ServoState::Servoing, "and it resumes");
}
