//! `Servo::step` fuzzed with arbitrary damage to real samples (issue 11):
//! never a panic, never a hang; every output is either a refusal (zero
//! twist, halt, a cause) or a finite twist within the configured limits.
//! Every controller with every intrinsics mode it accepts (`known`,
//! `paper`: the adaptive law, quaternion only; `ekf`: self-calibration),
//! and the combinations it refuses refused by name. Bounded here (2048
//! cases of 16 steps each); `PROPTEST_CASES=100000` for a long run.

use ipc_types::{MAX_POINTS, RobotState, ServoState, StripeSample};
use proptest::prelude::*;
use reach_core::control::ControllerKind;
use reach_core::servo::{Inputs, IntrinsicsMode, Servo, ServoConfig};
use reach_sim::Simulator;
use reach_tests::scenario;

#[derive(Debug, Clone)]
enum Damage {
    Point {
        sheet: usize,
        index: usize,
        u: f32,
        v: f32,
    },
    Count {
        sheet: usize,
        count: u32,
    },
    Sheets(u32),
    Time(u64),
    Rotation([f64; 4]),
    Position([f64; 3]),
    None,
}

fn special_f32() -> impl Strategy<Value = f32> {
    prop_oneof![
        4 => -2000.0f32..2000.0,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::NEG_INFINITY),
        1 => Just(f32::MAX),
        1 => Just(0.0f32),
        1 => any::<f32>(),
    ]
}

fn special_f64() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -2.0f64..2.0,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(1e300),
        1 => any::<f64>(),
    ]
}

fn damage() -> impl Strategy<Value = Damage> {
    prop_oneof![
        3 => (0..2usize, 0..MAX_POINTS, special_f32(), special_f32())
            .prop_map(|(sheet, index, u, v)| Damage::Point { sheet, index, u, v }),
        2 => (0..2usize, prop_oneof![0..4u32, 0..2000u32, Just(u32::MAX)])
            .prop_map(|(sheet, count)| Damage::Count { sheet, count }),
        1 => prop_oneof![0..4u32, Just(u32::MAX)].prop_map(Damage::Sheets),
        1 => any::<u64>().prop_map(Damage::Time),
        1 => proptest::array::uniform4(special_f64()).prop_map(Damage::Rotation),
        1 => proptest::array::uniform3(special_f64()).prop_map(Damage::Position),
        3 => Just(Damage::None),
    ]
}

fn apply(d: &Damage, s: &mut StripeSample, r: &mut RobotState) {
    match *d {
        Damage::Point { sheet, index, u, v } => {
            s.sheets[sheet].points[index].u = u;
            s.sheets[sheet].points[index].v = v;
        }
        Damage::Count { sheet, count } => s.sheets[sheet].point_count = count,
        Damage::Sheets(n) => s.sheet_count = n,
        Damage::Time(t) => s.header.sim_time_ns = t,
        Damage::Rotation(q) => r.camera_in_world.orientation_wxyz = q,
        Damage::Position(p) => r.camera_in_world.position_m = p,
        Damage::None => {}
    }
}

/// Every (controller, intrinsics mode) pair `Servo::new` accepts: the
/// adaptive law exists for the quaternion controller only (README).
const COMBINATIONS: [(ControllerKind, IntrinsicsMode); 7] = [
    (ControllerKind::Quaternion, IntrinsicsMode::Known),
    (ControllerKind::Quaternion, IntrinsicsMode::Paper),
    (ControllerKind::Quaternion, IntrinsicsMode::Ekf),
    (ControllerKind::Ibvs, IntrinsicsMode::Known),
    (ControllerKind::Ibvs, IntrinsicsMode::Ekf),
    (ControllerKind::IbvsKf, IntrinsicsMode::Known),
    (ControllerKind::IbvsKf, IntrinsicsMode::Ekf),
];

fn config(controller: ControllerKind, mode: IntrinsicsMode) -> ServoConfig {
    reach_launcher::daemon_config::servo_config(&scenario("workcell"), controller, mode)
        .expect("servo config")
}

#[test]
fn the_fuzzed_combinations_are_all_and_the_refused_ones_say_why() {
    for controller in ControllerKind::ALL {
        for mode in IntrinsicsMode::ALL {
            let accepted = reach_launcher::daemon_config::servo_config(
                &scenario("workcell"),
                controller,
                mode,
            )
            .and_then(|c| Servo::new(&c));
            let listed = COMBINATIONS.contains(&(controller, mode));
            match accepted {
                Ok(_) => assert!(listed, "{controller:?}/{mode:?} runs but is not fuzzed"),
                Err(e) => {
                    assert!(!listed, "{controller:?}/{mode:?} is refused: {e}");
                    let text = e.to_string();
                    assert!(
                        mode == IntrinsicsMode::Paper
                            && controller != ControllerKind::Quaternion
                            && text.contains("intrinsics_mode")
                            && text.contains("quaternion controller only"),
                        "{controller:?}/{mode:?}: {text}"
                    );
                }
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2048, ..ProptestConfig::default() })]

    #[test]
    fn damaged_samples_never_panic_and_outputs_stay_safe(
        damages in proptest::collection::vec(damage(), 16),
        combination in 0..COMBINATIONS.len(),
    ) {
        let (controller, mode) = COMBINATIONS[combination];
        let s = scenario("workcell");
        let cfg = config(controller, mode);
        let mut servo = Servo::new(&cfg).unwrap();
        let mut sim = Simulator::new(s).unwrap();
        let (mut sample, mut robot) = (Box::new(StripeSample::default()), RobotState::default());
        for d in &damages {
            sim.sample(0, &mut sample);
            sim.robot_state(0, &mut robot);
            apply(d, &mut sample, &mut robot);
            let out = servo.step(&Inputs { sample: &sample, robot: &robot });
            let halted = out.halt && out.twist.v.norm() == 0.0 && out.twist.w.norm() == 0.0;
            // A refused sample halts, except the one documented recovery: a
            // stripe lost during the self-calibration's acquisition flight
            // is refused and counted while the camera turns back (README,
            // "Excitation designed"), a bounded, finite twist in Acquiring.
            let recovering = mode == IntrinsicsMode::Ekf
                && out.state == ServoState::Acquiring
                && !out.halt
                && out.twist.is_finite()
                && out.twist.v.norm() <= cfg.v_max_m_s * (1.0 + 1e-12)
                && out.twist.w.norm() <= cfg.w_max_rad_s * (1.0 + 1e-12);
            if out.rejection.is_some() {
                prop_assert!(halted || recovering, "{:?} refused {:?} and moved: {:?}", (controller, mode), out.rejection, out.twist);
            } else {
                prop_assert!(out.twist.is_finite());
                prop_assert!(out.twist.v.norm() <= cfg.v_max_m_s * (1.0 + 1e-12));
                prop_assert!(out.twist.w.norm() <= cfg.w_max_rad_s * (1.0 + 1e-12));
            }
            sim.command(out.twist.v.into(), out.twist.w.into(), out.halt, 0);
            sim.advance();
        }
    }
}
