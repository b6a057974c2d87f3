//! Unknown intrinsics, measured (issue 7): the self-calibration (`ekf`) and
//! the paper's adaptive law (`paper`) against the known-intrinsics run on
//! the `paper` scenario and on 20 seeded workcell-like cases with 30 %
//! initial intrinsics error. Writes `reports/intrinsics.md`.

use reach_core::control::ControllerKind;
use reach_core::servo::{Inputs, IntrinsicsMode, Servo};
use reach_sim::Simulator;
use reach_sim::rng::Rng;
use reach_sim::scenario::Scenario;
use std::fmt::Write as _;

struct Outcome {
    sigma: [f64; 4],
    tau_err: f64,
    theta_err: f64,
    rho_err: f64,
}

fn run(s: &Scenario, mode: IntrinsicsMode, duration: f64) -> Outcome {
    let cfg = reach_launcher::daemon_config::servo_config(s, ControllerKind::Quaternion, mode)
        .expect("config");
    let mut servo = Servo::new(&cfg).expect("servo");
    let mut sim = Simulator::new(s.clone()).expect("sim");
    let mut sample = Box::new(ipc_types::StripeSample::default());
    let mut robot = ipc_types::RobotState::default();
    let mut truth = ipc_types::SimTruth::default();
    let steps = (duration * s.control.rate_hz) as u64;
    for k in 0..steps {
        sim.sample(0, &mut sample);
        sim.robot_state(0, &mut robot);
        let out = servo.step(&Inputs {
            sample: &sample,
            robot: &robot,
        });
        sim.command(out.twist.v.into(), out.twist.w.into(), out.halt, k + 1);
        sim.advance();
    }
    sim.truth(0, &mut truth);
    let n = truth.sheet_count as usize;
    let worst = |off: usize| {
        (0..n)
            .map(|i| (truth.features[2 * i + off] - truth.features_goal[2 * i + off]).abs())
            .fold(0.0, f64::max)
    };
    Outcome {
        sigma: servo.report().intrinsics,
        tau_err: (truth.tau - 1.0).abs(),
        theta_err: worst(0),
        rho_err: worst(1),
    }
}

fn sigma_err(o: &Outcome, truth: [f64; 4]) -> f64 {
    o.sigma
        .iter()
        .zip(truth)
        .map(|(e, t)| ((e - t) / t).abs())
        .fold(0.0, f64::max)
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    let mut report =
        String::from("# Unknown intrinsics (in-process closed loop, quaternion law)\n\n");
    let paper = Scenario::from_toml(Scenario::bundled("paper").unwrap()).unwrap();
    let truth = paper.camera.intrinsics;
    let _ = writeln!(
        report,
        "## `paper` scenario (true {truth:?}, start {:?}), 80 s\n",
        paper.camera.nominal_intrinsics
    );
    let _ = writeln!(
        report,
        "| mode | σ̂ | worst σ error | final τ err | θ err (rad) | ρ err |\n|---|---|---|---|---|---|"
    );
    for mode in [
        IntrinsicsMode::Known,
        IntrinsicsMode::Ekf,
        IntrinsicsMode::Paper,
    ] {
        let o = run(&paper, mode, 80.0);
        let _ = writeln!(
            report,
            "| {} | {:.3?} | {:.1} % | {:.2e} | {:.2e} | {:.3} |",
            mode.name(),
            o.sigma,
            100.0 * sigma_err(&o, truth),
            o.tau_err,
            o.theta_err,
            o.rho_err
        );
    }
    let _ = writeln!(
        report,
        "\n## 20 workcell-like cases, every intrinsic 30 % off, 15 s each\n"
    );
    let _ = writeln!(
        report,
        "| seed | ekf σ err | ekf τ / θ / ρ err | known τ / θ / ρ err | paper σ err | paper ρ err | ekf within 2 % | ekf ≤ 2× known |\n|---|---|---|---|---|---|---|---|"
    );
    let (mut cases, mut sigma_ok, mut both_ok) = (0, 0, 0);
    for seed in 0..40u64 {
        if cases == 20 {
            break;
        }
        let mut s = Scenario::random_workcell(seed);
        if Simulator::new(s.clone()).is_err() {
            continue;
        }
        cases += 1;
        let truth = s.camera.intrinsics;
        let mut rng = Rng::new(seed + 1000);
        let mut nominal = truth;
        for v in &mut nominal {
            *v *= if rng.uniform() < 0.5 { 0.7 } else { 1.3 };
        }
        s.camera.nominal_intrinsics = nominal;
        let known = run(&s, IntrinsicsMode::Known, 15.0);
        let ekf = run(&s, IntrinsicsMode::Ekf, 15.0);
        let law = run(&s, IntrinsicsMode::Paper, 15.0);
        let ok_sigma = sigma_err(&ekf, truth) <= 0.02;
        let ok_reach = ekf.tau_err <= 2.0 * known.tau_err.max(1e-3)
            && ekf.theta_err <= 2.0 * known.theta_err.max(1e-3)
            && ekf.rho_err <= 2.0 * known.rho_err.max(1e-3);
        sigma_ok += usize::from(ok_sigma);
        both_ok += usize::from(ok_sigma && ok_reach);
        let _ = writeln!(
            report,
            "| {seed} | {:.2} % | {:.1e} / {:.1e} / {:.2} | {:.1e} / {:.1e} / {:.2} | {:.1} % | {:.2} | {} | {} |",
            100.0 * sigma_err(&ekf, truth),
            ekf.tau_err,
            ekf.theta_err,
            ekf.rho_err,
            known.tau_err,
            known.theta_err,
            known.rho_err,
            100.0 * sigma_err(&law, truth),
            law.rho_err,
            if ok_sigma { "yes" } else { "no" },
            if ok_reach { "yes" } else { "no" }
        );
    }
    let _ = writeln!(
        report,
        "\nekf: σ̂ within 2 % in {sigma_ok}/{cases}; within 2 % and final errors ≤ 2× the known run in {both_ok}/{cases}."
    );
    print!("{report}");
    let dir = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("reports");
    let _ = std::fs::create_dir_all(&dir);
    let _ = std::fs::write(dir.join("intrinsics.md"), report);
}
