//! Unknown intrinsics (issue 7, method.md §6) in the in-process closed loop.
//! The 20-case comparison of both estimators is a benchmark with a report
//! (`cargo bench -p reach-bench --bench intrinsics`); these tests pin what
//! holds on a single case.

use reach_core::control::ControllerKind;
use reach_core::servo::IntrinsicsMode;
use reach_sim::scenario::Scenario;
use reach_tests::{Run, run_in_process, scenario};

fn run_mode(s: &Scenario, mode: IntrinsicsMode, duration: f64) -> Run {
    let cfg =
        reach_launcher::daemon_config::servo_config(s, ControllerKind::Quaternion, mode).unwrap();
    run_in_process(s, &cfg, duration)
}

#[test]
fn self_calibration_recovers_thirty_percent_wrong_intrinsics_and_reaches_the_face() {
    // Workcell-like case 3 of the generator, every intrinsic 30 % off.
    let mut s = Scenario::random_workcell(3);
    let truth = s.camera.intrinsics;
    s.camera.nominal_intrinsics = [
        truth[0] * 1.3,
        truth[1] * 0.7,
        truth[2] * 0.7,
        truth[3] * 1.3,
    ];
    let run = run_mode(&s, IntrinsicsMode::Ekf, 20.0);
    let worst = run
        .final_intrinsics
        .iter()
        .zip(truth)
        .map(|(e, t)| ((e - t) / t).abs())
        .fold(0.0, f64::max);
    println!(
        "σ̂ {:?} vs {truth:?}: worst {:.3} %, std {:?}",
        run.final_intrinsics,
        100.0 * worst,
        run.final_intrinsics_std
    );
    assert!(
        worst <= 0.02,
        "σ̂ {:?} not within 2 % of {truth:?}",
        run.final_intrinsics
    );
    assert!(
        run.final_intrinsics_std
            .iter()
            .all(|s| *s > 0.0 && *s < 0.02 * truth[0]),
        "the estimate reports its uncertainty"
    );
    let last = run.last();
    assert!((last.tau - 1.0).abs() < 0.01, "τ {}", last.tau);
    assert!(run.converged_at().is_some(), "reached the face");
}

#[test]
fn the_adaptive_law_runs_the_paper_scenario_and_reports_what_it_gets() {
    let s = scenario("paper");
    let run = run_mode(&s, IntrinsicsMode::Paper, 80.0);
    let truth = s.camera.intrinsics;
    let last = run.last();
    println!(
        "paper law on `paper`: σ̂ {:?} (truth {truth:?}, start {:?}); final τ {:.3}, θ err {:.2e}, ρ err {:.3}; rejected {}",
        run.final_intrinsics,
        s.camera.nominal_intrinsics,
        last.tau,
        last.feature_error[0],
        last.feature_error[1],
        run.rejected
    );
    assert_eq!(run.ticks.len(), 80_000);
    assert!(run.final_intrinsics.iter().all(|x| x.is_finite()));
    // Graded by the truth: whatever the estimate does, the camera never
    // moves away from the face, and every refused sample is counted.
    let tau0 = run.ticks[0].tau;
    assert!(
        run.ticks.iter().all(|t| t.tau <= tau0 * 1.01),
        "the adaptive law drove the camera away from the face"
    );
    let refused = run.ticks.iter().filter(|t| t.rejection.is_some()).count() as u64;
    assert_eq!(refused, run.rejected, "each refusal counted once");
}
