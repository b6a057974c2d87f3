//! The arming state machine of `Servo` (issue 14), on the workcell emulator
//! in process: disarmed → armed → converged → hold or disarm; Disarm halts on
//! the very next step; every refusal has its own reason and changes nothing.
//! Graded by what the servo commands and by the emulator's truth.

use ipc_types::{Goal, RobotState, ServoState, SimTruth, StripeSample};
use reach_core::control::ControllerKind;
use reach_core::servo::{Inputs, OnConverged, Output, Refusal, Servo, ServoConfig};
use reach_sim::Simulator;
use reach_tests::{converged_by_truth, scenario, servo_config};

struct Cell {
    sim: Simulator,
    servo: Servo,
    sample: Box<StripeSample>,
    robot: RobotState,
    truth: Vec<SimTruth>,
    k: u64,
}

impl Cell {
    fn new(start_armed: bool, on_converged: OnConverged) -> Self {
        let s = scenario("workcell");
        let cfg = ServoConfig {
            start_armed,
            on_converged,
            ..servo_config(&s, ControllerKind::Quaternion)
        };
        Self {
            sim: Simulator::new(s).unwrap(),
            servo: Servo::new(&cfg).unwrap(),
            sample: Box::default(),
            robot: RobotState::default(),
            truth: Vec::new(),
            k: 0,
        }
    }

    fn step(&mut self) -> Output {
        let mut t = SimTruth::default();
        self.sim.truth(0, &mut t);
        self.truth.push(t);
        self.sim.sample(0, &mut self.sample);
        self.sim.robot_state(0, &mut self.robot);
        let out = self.servo.step(&Inputs {
            sample: &self.sample,
            robot: &self.robot,
        });
        self.k += 1;
        self.sim
            .command(out.twist.v.into(), out.twist.w.into(), out.halt, self.k);
        self.sim.advance();
        out
    }
}

#[test]
fn disarmed_it_measures_but_never_moves_armed_it_converges_and_holds() {
    let mut cell = Cell::new(false, OnConverged::Hold);
    for _ in 0..200 {
        let out = cell.step();
        assert!(out.halt && out.state == ServoState::Disarmed);
        assert!(out.twist.v.norm() == 0.0 && out.twist.w.norm() == 0.0);
    }
    // Measured while disarmed: the servo's features are the emulator's.
    let (measured, truth) = (
        cell.servo.report().features,
        cell.truth.last().unwrap().features,
    );
    for i in 0..4 {
        let tolerance = if i % 2 == 0 { 5e-3 } else { 0.5 };
        assert!(
            (measured[i] - truth[i]).abs() <= tolerance,
            "feature {i}: measured {} while disarmed, truth {}",
            measured[i],
            truth[i]
        );
    }
    let start = cell.truth[0].camera_in_world.position_m;
    assert_eq!(cell.truth.last().unwrap().camera_in_world.position_m, start);
    cell.servo.arm(None, true).unwrap();
    let mut converged = None;
    for k in 0..15_000 {
        let out = cell.step();
        assert!(!out.halt, "armed, yet halted at step {k}");
        if out.state == ServoState::Converged {
            converged.get_or_insert(k);
        }
        // Hold: once converged it keeps servoing on the goal.
        if converged.is_some_and(|c| k > c + 2000) {
            break;
        }
    }
    assert!(converged.is_some(), "never converged");
    assert!(cell.servo.armed());
    assert!(converged_by_truth(&scenario("workcell"), &cell.truth).is_some());
}

#[test]
fn on_converged_disarm_disarms_by_itself_and_stays_disarmed() {
    let mut cell = Cell::new(true, OnConverged::Disarm);
    let mut disarmed_at = None;
    for k in 0..15_000 {
        let out = cell.step();
        if out.state == ServoState::Disarmed {
            disarmed_at.get_or_insert(k);
        }
        if let Some(d) = disarmed_at {
            assert!(out.halt && out.state == ServoState::Disarmed, "step {k}");
            if k > d + 500 {
                break;
            }
        }
    }
    assert!(disarmed_at.is_some(), "never disarmed");
    assert!(!cell.servo.armed());
    assert!(converged_by_truth(&scenario("workcell"), &cell.truth).is_some());
}

#[test]
fn disarm_mid_run_halts_on_the_next_step() {
    let mut cell = Cell::new(true, OnConverged::Hold);
    for _ in 0..1000 {
        assert!(!cell.step().halt);
    }
    cell.servo.disarm();
    let out = cell.step();
    assert!(out.halt && out.state == ServoState::Disarmed);
    assert_eq!(out.twist.v.norm() + out.twist.w.norm(), 0.0);
    // The output the loop republishes without a sample is a halt too.
    assert!(cell.servo.disarmed_output().halt);
}

#[test]
fn every_refusal_has_its_reason_and_changes_nothing() {
    let mut cell = Cell::new(false, OnConverged::Hold);
    let configured = cell.servo.goal();
    // No sample yet, or the loop says the sensor is stale.
    assert_eq!(cell.servo.arm(None, true), Err(Refusal::NoSensor));
    assert_eq!(cell.servo.teach(true), Err(Refusal::NoSensor));
    for _ in 0..10 {
        cell.step();
    }
    assert_eq!(cell.servo.arm(None, false), Err(Refusal::NoSensor));
    let far = Goal {
        distance_m: 1000.0,
        ..configured
    };
    assert_eq!(
        cell.servo.arm(Some(&far), true),
        Err(Refusal::GoalOutOfRange)
    );
    // Features no face can produce at this distance.
    let mut nonsense = configured;
    nonsense.features[1] = 5.0e4;
    nonsense.features[3] = -5.0e4;
    assert_eq!(
        cell.servo.arm(Some(&nonsense), true),
        Err(Refusal::GoalOutOfRange)
    );
    let one_sheet = Goal {
        sheet_count: 1,
        ..configured
    };
    assert_eq!(
        cell.servo.arm(Some(&one_sheet), true),
        Err(Refusal::BadRequest)
    );
    assert_eq!(cell.servo.goal(), configured, "a refusal changed the goal");
    assert!(!cell.servo.armed());
    // Armed, the same goal again is fine; another one is refused.
    cell.servo.arm(Some(&configured), true).unwrap();
    assert_eq!(cell.servo.arm(Some(&configured), true), Ok(()));
    let other = Goal {
        tau: 1.5,
        ..configured
    };
    assert_eq!(
        cell.servo.arm(Some(&other), true),
        Err(Refusal::AlreadyArmed)
    );
    assert_eq!(cell.servo.teach(true), Err(Refusal::AlreadyArmed));
    assert_eq!(cell.servo.goal(), configured);
}

#[test]
fn a_taught_goal_is_where_the_robot_stands() {
    let mut cell = Cell::new(false, OnConverged::Hold);
    for _ in 0..20 {
        cell.step();
    }
    cell.servo.teach(true).unwrap();
    let taught = cell.servo.goal();
    let at_teach = *cell.truth.last().unwrap();
    // The taught goal is the emulator's distance and features there.
    assert!((taught.distance_m - at_teach.distance_m).abs() < 1e-3);
    for i in 0..4 {
        let tolerance = if i % 2 == 0 { 5e-3 } else { 0.5 };
        assert!(
            (taught.features[i] - at_teach.features[i]).abs() <= tolerance,
            "taught feature {i}: {} against the truth's {}",
            taught.features[i],
            at_teach.features[i]
        );
    }
    // Servo away toward the configured goal, disarm, and arm with the
    // taught goal: the emulator's distance and features come back to the
    // taught ones (a servo that ignored the taught goal would stay away).
    let configured = Cell::new(false, OnConverged::Hold).servo.goal();
    cell.servo.arm(Some(&configured), true).unwrap();
    for _ in 0..2000 {
        cell.step();
    }
    let away = cell.truth.last().unwrap().distance_m;
    cell.servo.disarm();
    cell.servo.arm(Some(&taught), true).unwrap();
    for _ in 0..12_000 {
        cell.step();
    }
    let back = *cell.truth.last().unwrap();
    println!(
        "taught at {:.4} m, sent to {away:.4} m, back at {:.4} m",
        at_teach.distance_m, back.distance_m
    );
    assert!(
        (away - at_teach.distance_m).abs() > 0.02,
        "the configured goal did not move the robot away: nothing to judge"
    );
    assert!(
        (back.distance_m - at_teach.distance_m).abs() < 2e-3,
        "back at {} m, taught at {} m",
        back.distance_m,
        at_teach.distance_m
    );
    for i in 0..4 {
        let tolerance = if i % 2 == 0 { 5e-3 } else { 0.5 };
        assert!(
            (back.features[i] - at_teach.features[i]).abs() <= tolerance,
            "feature {i} back at {}, taught {}",
            back.features[i],
            at_teach.features[i]
        );
    }
}
