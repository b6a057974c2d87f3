use reach::control::ControllerKind;
use reach_tests::{run_in_process, scenario, servo_config};
fn main() {
    let name = std::env::args().nth(1).unwrap_or("workcell".into());
    let s = scenario(&name);
    let run = run_in_process(&s, &servo_config(&s, ControllerKind::Quaternion), 3.0);
    for t in run.ticks.iter().skip(1690).take(20) {
        println!(
            "{:.3} tau {:.4} est {:.4} speed {:.4} state {:?} err {:?} {:?}",
            t.time_s, t.tau, t.tau_estimate, t.speed, t.state, t.feature_error, t.rejection
        );
    }
}
