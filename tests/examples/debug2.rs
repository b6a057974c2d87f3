use ipc_types::{RobotState, StripeSample};
use reach::control::ControllerKind;
use reach::servo::{Inputs, Servo};
use reach_sim::Simulator;
use reach_tests::{scenario, servo_config};
fn main() {
    let s = scenario("paper");
    let mut sim = Simulator::new(s.clone()).unwrap();
    let mut servo = Servo::new(&servo_config(&s, ControllerKind::Quaternion)).unwrap();
    let mut sample = Box::new(StripeSample::default());
    let mut robot = RobotState::default();
    for k in 0..3000 {
        sim.sample(0, &mut sample);
        sim.robot_state(0, &mut robot);
        let out = servo.step(&Inputs {
            sample: &sample,
            robot: &robot,
        });
        if out.rejection.is_some() || k == 1600 {
            println!(
                "tick {k}: {:?} count {}",
                out.rejection, sample.sheets[0].point_count
            );
            for p in &sample.sheets[0].points[..sample.sheets[0].point_count as usize] {
                println!("  {:.4} {:.4}", p.u, p.v);
            }
            println!("segments {:?}", servo_segments(&servo));
            if out.rejection.is_some() {
                break;
            }
        }
        sim.command(out.twist.v.into(), out.twist.w.into(), out.halt, k + 1);
        sim.advance();
    }
}
fn servo_segments(_s: &Servo) -> usize {
    0
}
