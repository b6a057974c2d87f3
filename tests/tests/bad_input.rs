//! Bad input, table-driven (issue 11): every kind of malformed sample is
//! refused under its own cause, counted, answered with a halt, and the next
//! good sample is servoed again; the function is the one reachd's loop calls.

use ipc_types::{Counters, MAX_POINTS, RobotState, ServoState, StripeSample};
use reach_core::control::ControllerKind;
use reach_core::profile::ProfileError;
use reach_core::servo::{Inputs, Rejection, Servo};
use reach_sim::Simulator;
use reach_tests::{scenario, servo_config};

type Edit = fn(&mut StripeSample, &mut RobotState);
/// The counter a cause is documented under (ipc_types' `Counters`),
/// written out here rather than taken from the servo's own mapping.
type Field = fn(&mut Counters) -> &mut u64;

#[test]
fn each_bad_sample_is_refused_under_its_own_cause_and_servoing_resumes() {
    let cases: [(&str, Edit, Rejection, Field); 12] = [
        (
            "NaN point",
            |s, _| s.sheets[0].points[3].u = f32::NAN,
            Rejection::NonFinite,
            |c| &mut c.rejected_non_finite,
        ),
        (
            "+Inf point",
            |s, _| s.sheets[0].points[3].v = f32::INFINITY,
            Rejection::NonFinite,
            |c| &mut c.rejected_non_finite,
        ),
        (
            "-Inf point",
            |s, _| s.sheets[1].points[0].u = f32::NEG_INFINITY,
            Rejection::NonFinite,
            |c| &mut c.rejected_non_finite,
        ),
        (
            // A line far outside the tracking gate: the track is lost (and
            // reset, so the next good profile is acquired afresh).
            "1e30 coordinates",
            |s, _| {
                for p in &mut s.sheets[0].points[..s.sheets[0].point_count as usize] {
                    p.u = 1e30;
                }
            },
            Rejection::Profile(ProfileError::TrackLost),
            |c| &mut c.rejected_track_lost,
        ),
        (
            "too many points",
            |s, _| s.sheets[0].point_count = MAX_POINTS as u32 + 1,
            Rejection::Capacity,
            |c| &mut c.rejected_capacity,
        ),
        (
            "zero points",
            |s, _| s.sheets[1].point_count = 0,
            Rejection::Profile(ProfileError::TooFewPoints),
            |c| &mut c.rejected_profile,
        ),
        (
            "one sheet of two",
            |s, _| s.sheet_count = 1,
            Rejection::SheetCount,
            |c| &mut c.rejected_sheet_count,
        ),
        (
            "three sheets",
            |s, _| s.sheet_count = 3,
            Rejection::SheetCount,
            |c| &mut c.rejected_sheet_count,
        ),
        (
            "time going backwards",
            |s, _| s.header.sim_time_ns = 0,
            Rejection::Backwards,
            |c| &mut c.rejected_backwards,
        ),
        (
            "non-unit robot rotation",
            |_, r| r.camera_in_world.orientation_wxyz = [3.0, 0.0, 0.0, 0.0],
            Rejection::RobotState,
            |c| &mut c.rejected_robot_state,
        ),
        (
            "NaN robot position",
            |_, r| r.camera_in_world.position_m[1] = f64::NAN,
            Rejection::RobotState,
            |c| &mut c.rejected_robot_state,
        ),
        (
            "Inf robot twist",
            |_, r| r.twist_in_camera.angular_rad_s[2] = f64::INFINITY,
            Rejection::RobotState,
            |c| &mut c.rejected_robot_state,
        ),
    ];
    let s = scenario("workcell");
    let mut sim = Simulator::new(s.clone()).unwrap();
    let mut servo = Servo::new(&servo_config(&s, ControllerKind::Quaternion)).unwrap();
    let (mut sample, mut robot) = (Box::new(StripeSample::default()), RobotState::default());
    let mut step = |servo: &mut Servo, sim: &mut Simulator, edit: Option<Edit>| {
        sim.sample(0, &mut sample);
        sim.robot_state(0, &mut robot);
        let (mut bad, mut bad_robot) = (sample.clone(), robot);
        if let Some(edit) = edit {
            edit(&mut bad, &mut bad_robot);
        }
        let out = servo.step(&Inputs {
            sample: &bad,
            robot: &bad_robot,
        });
        sim.command(out.twist.v.into(), out.twist.w.into(), out.halt, 0);
        sim.advance();
        out
    };
    for _ in 0..20 {
        assert!(step(&mut servo, &mut sim, None).rejection.is_none());
    }
    for (name, edit, cause, field) in cases {
        let before = *servo.counters();
        let out = step(&mut servo, &mut sim, Some(edit));
        assert_eq!(out.rejection, Some(cause), "{name}");
        assert!(
            out.halt && out.state == ServoState::Halted && out.twist.v.norm() == 0.0,
            "{name}: answered with a halt"
        );
        let after = *servo.counters();
        assert_eq!(
            after.rejected_samples(),
            before.rejected_samples() + 1,
            "{name}: counted once"
        );
        // Under its own counter: exactly that field moved, by one.
        let mut expected = before;
        *field(&mut expected) += 1;
        assert_eq!(after, expected, "{name}: counted under its own cause");
        let good = step(&mut servo, &mut sim, None);
        assert!(
            good.rejection.is_none() && !good.halt,
            "{name}: the next good sample is servoed ({good:?})"
        );
        println!("{name:<26} → {cause}");
    }
}
