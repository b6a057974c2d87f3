//! reach-calib against the emulator's own rendering: reach-sim places the
//! camera at designed poses in front of the workcell's face and renders
//! the stripes there with its own head geometry (each sheet the fan of a
//! laser with an origin) and its noise (peak noise, outliers, dropouts).
//! The peaks are reduced to segments as a calibration procedure would; the
//! flange poses are the camera poses through a hand–eye the test chooses.
//! The estimate, from a nominal rig several per cent and degrees off, is
//! graded against the emulator's true sheets and camera and the chosen
//! hand–eye, in units of its own Cramér–Rao bounds.

use ipc_types::{Pose, RobotState, SimTruth, StripeSample};
use nalgebra::{Quaternion, Unit, UnitQuaternion, Vector3};
use reach_calib::design::{Image, Reach, candidates, design, prior_std};
use reach_calib::model::{Observation, Plane, Rig, State};
use reach_calib::segment::segment;
use reach_calib::solve::{Options, solve};
use reach_sim::Simulator;
use reach_sim::scenario::Scenario;

fn quat(wxyz: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(wxyz[0], wxyz[1], wxyz[2], wxyz[3]))
}

#[test]
fn the_emulated_workcell_rig_is_found_within_its_bounds() {
    let scenario = Scenario::load("workcell", None).expect("workcell");
    let mut sim = Simulator::new(scenario.clone()).expect("emulator");
    let world = scenario.world().expect("world");
    // Where the reach ends: the goal pose, 0.25 m from the face.
    let mut truth0 = SimTruth::default();
    sim.truth(0, &mut truth0);
    let goal = (
        quat(truth0.goal_in_world.orientation_wxyz),
        Vector3::from(truth0.goal_in_world.position_m),
    );
    // The true rig: the emulator's sheets and camera, and a hand–eye of the
    // test's choosing (4 cm and 15 cm, turned 0.3 rad about y and 2° about x).
    let hand_eye = (
        UnitQuaternion::from_scaled_axis(Vector3::new(2f64.to_radians(), 0.3, 0.0)),
        Vector3::new(0.04, 0.0, 0.15),
    );
    let k = &world.intrinsics;
    let true_rig = Rig {
        sheets: world.sheets.iter().map(|s| s.normal / s.z0).collect(),
        hand_eye_rotation: hand_eye.0,
        hand_eye_translation_m: hand_eye.1,
        intrinsics: [k.alpha_u, k.alpha_v, k.u0, k.v0],
    };
    // The nominal rig a user writes down: the sheets 3 % and a few degrees
    // off, the hand–eye 2° and 8 mm, the intrinsics 6–8 %; the surface a
    // guess 2 cm and a few degrees off the face.
    let mut nominal = State {
        rig: true_rig.clone(),
        plane: Plane {
            normal: Unit::new_normalize(world.face_normal + Vector3::new(0.03, -0.02, 0.0)),
            distance_m: world.face_offset + 0.02,
        },
    };
    nominal.rig.sheets[0] = Vector3::new(-6.3, 0.15, 1.0) / 0.31;
    nominal.rig.sheets[1] = Vector3::new(0.1, -5.8, 1.0) / 0.29;
    nominal.rig.hand_eye_rotation =
        hand_eye.0 * UnitQuaternion::from_scaled_axis(Vector3::new(0.02, -0.025, 0.015));
    nominal.rig.hand_eye_translation_m += Vector3::new(0.006, -0.004, 0.005);
    nominal.rig.intrinsics = [640.0, 560.0, 300.0, 255.0];
    // The designed motion about the goal, on the nominal rig, the stripes
    // kept 20 px inside the image.
    let image = Image {
        width: f64::from(scenario.camera.image_size[0]),
        height: f64::from(scenario.camera.image_size[1]),
        half_length_px: 120.0,
        margin_px: 20.0,
    };
    let reach = Reach {
        tilt_rad: 0.2,
        roll_rad: 0.4,
        depth_m: 0.04,
        lateral_m: 0.03,
        steps: 3,
    };
    let lay = nominal.layout();
    let prior = prior_std(&nominal);
    let poses = design(
        &nominal,
        &candidates(&nominal, &goal, &reach),
        &image,
        30,
        &prior,
    );
    assert_eq!(poses.len(), 30);
    // Each pose held for 20 samples: the emulator renders, the peaks become
    // segments.
    let mut obs = Vec::new();
    let mut t_ns = 0u64;
    let mut sample = Box::<StripeSample>::default();
    for (rf, tf) in &poses {
        // The pose was designed on the nominal hand–eye; the robot goes
        // there, and the camera is where the true hand–eye puts it.
        let rc = rf * hand_eye.0;
        let tc = rf * hand_eye.1 + tf;
        let q = rc.quaternion();
        let state = RobotState {
            camera_in_world: Pose {
                orientation_wxyz: [q.w, q.i, q.j, q.k],
                position_m: tc.into(),
            },
            ..RobotState::default()
        };
        for _ in 0..20 {
            t_ns += 1_000_000;
            sim.place(&state, t_ns);
            sim.sample(t_ns, &mut sample);
            for s in 0..sample.sheet_count as usize {
                let profile = &sample.sheets[s];
                let Some(points) = profile.points() else {
                    continue;
                };
                let pts: Vec<[f64; 2]> = points
                    .iter()
                    .filter(|p| p.intensity > 0.0)
                    .map(|p| [f64::from(p.u), f64::from(p.v)])
                    .collect();
                if let Some(seg) = segment(&pts) {
                    obs.push(Observation {
                        flange_rotation: *rf,
                        flange_translation_m: *tf,
                        sheet: profile.sheet_id as usize,
                        ends_px: seg.ends_px,
                    });
                }
            }
        }
    }
    assert!(obs.len() > 1000, "{} segments", obs.len());
    // First solve for the estimate and the residuals' size, then the bounds
    // at that noise.
    let first = solve(&[nominal.clone()], &obs, &Options::default()).expect("solved");
    let options = Options {
        noise_px: first.rms_px,
        ..Options::default()
    };
    let sol = solve(&[first.state], &obs, &options).expect("solved");
    assert!(sol.undetermined().is_empty(), "{:?}", sol.undetermined());
    let e = &sol.state;
    let mut worst: f64 = 0.0;
    let mut check = |name: &str, err: f64, k: usize| {
        let std = sol.std[k].expect("determined");
        let z = err / std;
        eprintln!("{name:28} error {err:+.3e}  bound {std:.3e}  ({z:+.2} σ)");
        worst = worst.max(z.abs());
    };
    for j in 0..2 {
        for c in 0..3 {
            check(
                &sol.names[lay.sheet(j) + c],
                true_rig.sheets[j][c] - e.rig.sheets[j][c],
                lay.sheet(j) + c,
            );
        }
    }
    let dr = (e.rig.hand_eye_rotation.inverse() * true_rig.hand_eye_rotation).scaled_axis();
    let dt = true_rig.hand_eye_translation_m - e.rig.hand_eye_translation_m;
    for c in 0..3 {
        check(&sol.names[lay.rotation() + c], dr[c], lay.rotation() + c);
        check(
            &sol.names[lay.translation() + c],
            dt[c],
            lay.translation() + c,
        );
    }
    for c in 0..4 {
        check(
            &sol.names[lay.intrinsics() + c],
            true_rig.intrinsics[c] - e.rig.intrinsics[c],
            lay.intrinsics() + c,
        );
    }
    // The face, as the emulator built it (nᵀX = r*, world = base).
    let dn = (e.plane.normal.into_inner() - world.face_normal.normalize()).norm();
    let dd = world.face_offset - e.plane.distance_m;
    eprintln!(
        "{} segments, rms {:.4} px; face normal off by {:.4}°, offset by {:.3} mm; \
         hand–eye off by {:.4}° and {:.3} mm; worst {worst:.2} σ",
        obs.len(),
        sol.rms_px,
        dn.to_degrees(),
        dd * 1e3,
        dr.norm().to_degrees(),
        dt.norm() * 1e3
    );
    assert!(worst < 4.5, "an error of {worst:.2} of its bounds");

    // What a calibration writes: the config's forms, read back.
    let written =
        reach_calib::report::calibration_toml(&sol).expect("every rig parameter determined");
    let doc: toml::Value = toml::from_str(&written).expect("calibration.toml is TOML");
    let sheets = doc["servo"]["sheets"].as_array().expect("servo.sheets");
    assert_eq!(sheets.len(), world.sheets.len());
    for (j, (w, sheet)) in sheets.iter().zip(&world.sheets).enumerate() {
        let n: Vec<f64> = w["normal"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_float().unwrap())
            .collect();
        let n = Vector3::new(n[0], n[1], n[2]);
        // The same plane in unit form, against the emulator's (unit normal, z0).
        let z0 = w["z0_m"].as_float().unwrap() / n.norm();
        let angle = n.normalize().angle(&sheet.normal);
        let z0_rel = (z0 - sheet.z0).abs() / sheet.z0;
        eprintln!(
            "sheet {j}: normal {:.4}° off, z0 {:.4} % off",
            angle.to_degrees(),
            z0_rel * 100.0
        );
        assert!(
            angle.to_degrees() < 0.05 && z0_rel < 0.001,
            "sheet {j}: {w}"
        );
    }
    let k = doc["servo"]["intrinsics"].as_array().unwrap();
    for (c, v) in k.iter().enumerate() {
        let rel = (v.as_float().unwrap() - true_rig.intrinsics[c]).abs() / true_rig.intrinsics[c];
        assert!(rel < 0.002, "intrinsic {c} {rel:e} off");
    }
    assert!(doc["rig"]["hand_eye"]["rotation_wxyz"].as_array().is_some());
    let report = reach_calib::report::report_json(&sol);
    assert_eq!(report["undetermined"].as_array().unwrap().len(), 0);
    assert_eq!(report["parameters"].as_array().unwrap().len(), lay.len());
}
