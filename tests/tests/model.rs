//! reach-core's model against reach-sim's independent geometry: the sheet
//! plane reach-core derives from the sheet keys against the plane of the
//! emulator's laser fan; the image line each predicts for a face against
//! the other's and against the stripe the emulator renders; and bit-for-bit
//! determinism of the closed loop.

use ipc_types::{SimTruth, StripeSample};
use nalgebra::{UnitQuaternion, Vector3};
use reach_core::camera::Intrinsics;
use reach_core::control::ControllerKind;
use reach_core::geometry::wrap_angle;
use reach_core::profile::{ProfileConfig, ProfileProcessor};
use reach_core::sheet::LightSheet;
use reach_sim::Simulator;
use reach_sim::head::{SheetSpec, build_sheet};
use reach_sim::rng::Rng;
use reach_sim::scenario::Scenario;
use reach_tests::{run_in_process, scenario, servo_config};

/// reach-core's sheet from a scenario's sheet keys (reachd reads the same
/// keys in `[[servo.sheets]]`).
fn core_sheet(x: &SheetSpec) -> LightSheet {
    LightSheet::from_spec(x, "sheet").unwrap()
}

/// The emulator's scenario sheets as reach-core builds them from the same keys.
fn core_sheets(s: &Scenario) -> Vec<LightSheet> {
    s.sheets.iter().map(core_sheet).collect()
}

/// A plane as (unit normal, distance from the camera centre), the normal
/// oriented away from the camera.
fn unit_plane(normal: &Vector3<f64>, offset: f64) -> (Vector3<f64>, f64) {
    let k = normal.norm() * offset.signum();
    (normal / k, offset / k)
}

/// Sheet keys to compare: the bundled scenarios' and calibration and plane
/// forms across their ranges.
fn sheet_cases() -> Vec<SheetSpec> {
    let mut cases: Vec<SheetSpec> = ["paper", "workcell"]
        .iter()
        .flat_map(|n| scenario(n).sheets)
        .collect();
    let mut rng = Rng::new(5);
    for _ in 0..200 {
        cases.push(SheetSpec {
            alpha_rad: Some(rng.range(0.05, 1.55)),
            beta_rad: Some(rng.range(-1.4, 1.4)),
            baseline_m: Some(rng.range(0.01, 2.0)),
            ..SheetSpec::default()
        });
        cases.push(SheetSpec {
            normal: Some([
                rng.range(-8.0, 8.0),
                rng.range(-8.0, 8.0),
                rng.range(0.2, 2.0),
            ]),
            z0_m: Some(rng.range(0.05, 3.0)),
            ..SheetSpec::default()
        });
    }
    cases
}

#[test]
fn reach_core_and_the_emulators_laser_give_the_same_sheet_plane() {
    // reach-core derives n_s, z0 from the keys by eq. 5; the emulator places
    // a laser (origin, central ray, fan axis) and takes the plane of its
    // fan. The planes must agree, and the laser must lie in core's plane.
    let cases = sheet_cases();
    for spec in &cases {
        let core = core_sheet(spec);
        let emulator = build_sheet(spec, "sheet").unwrap();
        let (n_core, d_core) = unit_plane(&core.normal, core.z0);
        let (n_sim, d_sim) = unit_plane(&emulator.normal, emulator.z0);
        assert!(
            (n_core - n_sim).norm() < 1e-12 && (d_core - d_sim).abs() < 1e-12 * d_core.max(1.0),
            "{spec:?}: core ({n_core}, {d_core}) vs emulator ({n_sim}, {d_sim})"
        );
        let laser = emulator.laser;
        assert!((n_core.dot(&laser.origin) - d_core).abs() < 1e-12 * d_core.max(1.0));
        for dir in [laser.central, laser.spread] {
            assert!(
                n_core.dot(&dir.normalize()).abs() < 1e-12,
                "{spec:?}: {dir}"
            );
        }
    }
    assert!(cases.len() > 400);
}

#[test]
fn the_paper_laser_sits_at_its_baseline_and_crosses_the_axis_at_z0() {
    // Hand-computed from the paper's numbers (α = 85°, β = 18°, y0 = 0.35 m):
    // the lit plane crosses the optical axis at y0 tan α = 4.0005 m and the
    // camera's x axis at −y0.
    let sheet = build_sheet(&scenario("paper").sheets[0], "sheet").unwrap();
    let (n, d) = unit_plane(&sheet.normal, sheet.z0);
    let crossing = d / n.z;
    assert!((crossing - 0.35 * 85f64.to_radians().tan()).abs() < 1e-12);
    assert!((crossing - 4.000_5).abs() < 1e-4, "{crossing}");
    assert!(
        (d / n.x + 0.35).abs() < 1e-12,
        "x-axis crossing {}",
        d / n.x
    );
    assert_eq!(sheet.emitter(), Vector3::new(-0.35, 0.0, 0.0));
}

#[test]
fn the_servo_line_model_matches_the_emulators_projected_stripe() {
    // reach-core's ℓ = r n_s − z0 n (method.md §2) against reach-sim's image
    // of the line its laser's fan draws on the face, written independently:
    // a sign or convention error in either shows here.
    for (name, spread) in [("workcell", 0.05), ("paper", 0.5)] {
        let s = scenario(name);
        let world = s.world().unwrap();
        let sheets = core_sheets(&s);
        let camera = Intrinsics::from_array(s.camera.intrinsics);
        let mut rng = Rng::new(11);
        let mut compared = 0;
        for _ in 0..500 {
            let q = UnitQuaternion::from_scaled_axis(Vector3::new(
                rng.range(-0.4, 0.4),
                rng.range(-0.4, 0.4),
                rng.range(-0.4, 0.4),
            ));
            let c = Vector3::new(
                rng.range(-spread, spread),
                rng.range(-spread, spread),
                rng.range(-0.3, 0.1),
            );
            let truth = s.model_features(&world, &q, &c);
            let n_c = q.inverse() * world.face_normal;
            let r = world.face_offset - world.face_normal.dot(&c);
            for (sheet, t) in sheets.iter().zip(&truth) {
                let model = sheet
                    .stripe_line(&n_c, r)
                    .and_then(|l| camera.line_to_pixel(&l));
                let Some(model) = model else {
                    assert!(t[0].is_nan(), "{name}: only the emulator sees {t:?}");
                    continue;
                };
                let scale = 1e-6 * model.rho.abs().max(1.0);
                assert!(
                    wrap_angle(model.theta - t[0]).abs() < 1e-9 && (model.rho - t[1]).abs() < scale,
                    "{name}: core ({}, {}) vs emulator {t:?}",
                    model.theta,
                    model.rho
                );
                compared += 1;
            }
        }
        assert!(compared >= 400, "{name}: {compared} lines compared");
    }
}

#[test]
fn both_predicted_lines_are_the_rendered_stripe() {
    // The stripe the emulator renders (pixel peaks, noise-free, on a plane)
    // fitted by reach-core's profile processing, against the line each side
    // predicts for that face: reach-core's from its sheet and the true face,
    // the emulator's truth from its laser.
    let mut base = scenario("workcell");
    base.object.kind = "plane".into();
    base.noise = reach_sim::scene::NoiseConfig::default();
    let mut rng = Rng::new(99);
    let mut checked = 0;
    for trial in 0..40 {
        let s = base.with_random_start(&mut rng, trial % 2 == 1);
        let core = core_sheets(&s);
        let camera = Intrinsics::from_array(s.camera.intrinsics);
        let Ok(mut sim) = Simulator::new(s) else {
            continue;
        };
        let mut sample = Box::new(StripeSample::default());
        sim.sample(0, &mut sample);
        let mut truth = SimTruth::default();
        sim.truth(0, &mut truth);
        let n_c = Vector3::from(truth.normal_in_camera);
        for sheet in 0..sample.sheet_count as usize {
            let profile = &sample.sheets[sheet];
            let mut processor = ProfileProcessor::new(ProfileConfig::default());
            let fit = processor.process(profile.points().unwrap()).unwrap();
            let predicted = core[sheet]
                .stripe_line(&n_c, truth.distance_m)
                .and_then(|l| camera.line_to_pixel(&l))
                .expect("core sees the stripe the emulator renders");
            let emulator = (truth.features[2 * sheet], truth.features[2 * sheet + 1]);
            for (who, (theta, rho)) in [
                ("core", (predicted.theta, predicted.rho)),
                ("emulator", emulator),
            ] {
                assert!(
                    wrap_angle(fit.line.theta - theta).abs() < 1e-6,
                    "{who}: θ {theta} vs rendered {}",
                    fit.line.theta
                );
                // 1e-6 of the image scale: ρ is in pixels.
                assert!(
                    (fit.line.rho - rho).abs() < 1e-6 * 640.0,
                    "{who}: ρ {rho} vs rendered {}",
                    fit.line.rho
                );
            }
        }
        checked += 1;
    }
    assert!(checked >= 30, "only {checked} poses showed the stripe");
}

#[test]
fn same_inputs_same_bits() {
    let s = scenario("workcell");
    let cfg = servo_config(&s, ControllerKind::Quaternion);
    let a = run_in_process(&s, &cfg, 1.0);
    let b = run_in_process(&s, &cfg, 1.0);
    assert_eq!(a.ticks.len(), b.ticks.len());
    for (x, y) in a.ticks.iter().zip(&b.ticks) {
        assert_eq!(x.position.map(f64::to_bits), y.position.map(f64::to_bits));
        assert_eq!(x.tau_estimate.to_bits(), y.tau_estimate.to_bits());
    }
}

#[test]
fn daemon_defaults_are_the_workcell_goal() {
    let s = scenario("workcell");
    let expected = s.goal_features(&s.world().unwrap());
    let defaults = reach_rt::config::DaemonConfig::defaults();
    assert_eq!(defaults.servo.goal.features.len(), expected.len());
    for (a, b) in defaults.servo.goal.features.iter().zip(&expected) {
        assert!(
            (a[0] - b[0]).abs() < 1e-12 && (a[1] - b[1]).abs() < 1e-9,
            "{a:?} vs {b:?}"
        );
    }
    // And the shipped config file is the same as the defaults.
    let shipped =
        reach_rt::config::DaemonConfig::from_toml(include_str!("../../config/reachd.toml"))
            .unwrap();
    assert_eq!(shipped.servo.goal, defaults.servo.goal);
}
