//! The calibration model and solver against finite differences and a
//! noisy synthetic rig whose errors are compared with their bounds.

use nalgebra::{DVector, Unit, UnitQuaternion, Vector3};
use reach_calib::model::{Observation, Plane, Rig, State};
use reach_calib::solve::{Options, solve};

/// The emulator's seeded generator, with a symmetric uniform draw.
struct Noise(reach_sim::rng::Rng);

impl Noise {
    fn new(seed: u64) -> Self {
        Self(reach_sim::rng::Rng::new(seed))
    }
    fn next(&mut self) -> f64 {
        self.0.uniform()
    }
    fn gauss(&mut self) -> f64 {
        self.0.gauss()
    }
    fn uniform(&mut self, half: f64) -> f64 {
        self.0.range(-half, half)
    }
}

const WIDTH: f64 = 640.0;
const HEIGHT: f64 = 480.0;

/// A cross-hair head like the workcell's: sheets n_s = (−6, 0, 1) and
/// (0, −6, 1) at z0 = 0.3 m (a = n_s / z0), the camera 4 cm along the
/// flange's x and 15 cm along its z, turned 2° about x; the surface the
/// base frame's z = 0, seen from above (its normal points away from the
/// camera: down).
fn truth() -> State {
    State {
        rig: Rig {
            sheets: vec![
                Vector3::new(-6.0, 0.0, 1.0) / 0.3,
                Vector3::new(0.0, -6.0, 1.0) / 0.3,
            ],
            hand_eye_rotation: UnitQuaternion::from_scaled_axis(Vector3::new(
                2f64.to_radians(),
                0.0,
                0.0,
            )),
            hand_eye_translation_m: Vector3::new(0.04, 0.0, 0.15),
            intrinsics: [800.0, 790.0, 322.0, 238.0],
        },
        plane: Plane {
            normal: Unit::new_normalize(Vector3::new(0.0, 0.0, -1.0)),
            distance_m: 0.0,
        },
    }
}

/// Flange poses over the surface: the camera looking down from 0.22–0.34 m,
/// tilted up to ±`tilt` about x and y and rolled up to ±`roll`, moved up to
/// ±5 cm sideways. With `tilt = roll = 0` only the translation changes.
fn poses(
    noise: &mut Noise,
    n: usize,
    tilt: f64,
    roll: f64,
) -> Vec<(UnitQuaternion<f64>, Vector3<f64>)> {
    let s = truth();
    // The camera looking down: its z along the base's −z.
    let down = UnitQuaternion::from_scaled_axis(Vector3::new(std::f64::consts::PI, 0.0, 0.0));
    (0..n)
        .map(|_| {
            let turn = UnitQuaternion::from_scaled_axis(Vector3::new(
                noise.uniform(tilt),
                noise.uniform(tilt),
                noise.uniform(roll),
            ));
            let rc = down * turn;
            let tc = Vector3::new(
                noise.uniform(0.05),
                noise.uniform(0.05),
                0.22 + noise.next() * 0.12,
            );
            // R_F = R_C R_X⁻¹, t_F = t_C − R_F t_X.
            let rf = rc * s.rig.hand_eye_rotation.inverse();
            let tf = tc - rf * s.rig.hand_eye_translation_m;
            (rf, tf)
        })
        .collect()
}

/// Each sheet's stripe at each pose: the segment of its true line ±150 px
/// about the point nearest the image centre, each end moved across the line
/// by Gaussian noise of `sigma_px`; segments leaving the image are dropped.
fn observe(
    s: &State,
    poses: &[(UnitQuaternion<f64>, Vector3<f64>)],
    sigma_px: f64,
    noise: &mut Noise,
) -> Vec<Observation> {
    let mut out = Vec::new();
    for (rf, tf) in poses {
        for sheet in 0..s.rig.sheets.len() {
            let mut o = Observation {
                flange_rotation: *rf,
                flange_translation_m: *tf,
                sheet,
                ends_px: [[0.0; 2]; 2],
            };
            let Some(l) = s.predicted_line(&o) else {
                continue;
            };
            let h = l.x.hypot(l.y);
            let (nx, ny, c) = (l.x / h, l.y / h, l.z / h);
            // The foot of the image centre on the line, and the direction.
            let (cx, cy) = (WIDTH / 2.0, HEIGHT / 2.0);
            let dist = nx * cx + ny * cy + c;
            let (fx, fy) = (cx - dist * nx, cy - dist * ny);
            let (dx, dy) = (-ny, nx);
            let mut inside = true;
            for (k, t) in [-150.0, 150.0].iter().enumerate() {
                let e = sigma_px * noise.gauss();
                let (u, v) = (fx + t * dx + e * nx, fy + t * dy + e * ny);
                inside &= (0.0..WIDTH).contains(&u) && (0.0..HEIGHT).contains(&v);
                o.ends_px[k] = [u, v];
            }
            if inside {
                out.push(o);
            }
        }
    }
    out
}

/// The nominal rig a user would write down: sheets a few degrees and a few
/// per cent off, the hand–eye 2° and 8 mm off, the intrinsics 8 % off, the
/// surface 2 cm off.
fn nominal() -> State {
    let t = truth();
    let mut n = t.clone();
    n.rig.sheets[0] = Vector3::new(-6.3, 0.2, 1.0) / 0.31;
    n.rig.sheets[1] = Vector3::new(0.15, -5.8, 1.0) / 0.285;
    n.rig.hand_eye_rotation = UnitQuaternion::from_scaled_axis(Vector3::new(
        0.0,
        1f64.to_radians(),
        -1.5f64.to_radians(),
    ));
    n.rig.hand_eye_translation_m += Vector3::new(0.006, -0.005, 0.003);
    n.rig.intrinsics = [740.0, 850.0, 300.0, 255.0];
    n.plane.distance_m = 0.02;
    n
}

#[test]
fn the_analytic_jacobian_matches_finite_differences() {
    let mut noise = Noise::new(7);
    let s = nominal();
    let obs = observe(&truth(), &poses(&mut noise, 12, 0.2, 0.3), 0.1, &mut noise);
    assert!(obs.len() >= 20, "{} observations", obs.len());
    let (_, j) = s.residuals(&obs, true).expect("predicted");
    let j = j.expect("jacobian");
    let n = s.layout().len();
    let mut worst: f64 = 0.0;
    for k in 0..n {
        // Steps scaled to each parameter's size.
        let h = match k {
            _ if k < s.layout().rotation() => 1e-4,
            _ if k >= s.layout().intrinsics() && k < s.layout().plane_normal() => 1e-3,
            _ => 1e-6,
        };
        let mut d = DVector::zeros(n);
        d[k] = h;
        let (rp, _) = s.retract(&d).residuals(&obs, false).unwrap();
        d[k] = -h;
        let (rm, _) = s.retract(&d).residuals(&obs, false).unwrap();
        let fd = (rp - rm) / (2.0 * h);
        let col = j.column(k);
        let scale = fd.amax().max(col.amax()).max(1e-9);
        let err = (fd - col).amax() / scale;
        worst = worst.max(err);
        assert!(
            err < 1e-5,
            "column {k} ({}): relative error {err:e}",
            s.layout().names()[k]
        );
    }
    eprintln!(
        "worst relative Jacobian error {worst:e} over {n} columns, {} rows",
        j.nrows()
    );
}

#[test]
fn a_noisy_rig_is_found_within_its_bounds() {
    let mut noise = Noise::new(2026);
    let sigma = 0.05;
    let truth = truth();
    let obs = observe(
        &truth,
        &poses(&mut noise, 400, 0.25, 0.4),
        sigma,
        &mut noise,
    );
    let options = Options {
        noise_px: sigma,
        ..Options::default()
    };
    let sol = solve(&[nominal()], &obs, &options).expect("solved");
    assert!(
        sol.undetermined().is_empty(),
        "undetermined: {:?}",
        sol.undetermined()
    );
    // The error of each parameter in its increment's coordinates: what
    // retract would have to add to the estimate to reach the truth, to
    // first order (computed by differences, not by the solver).
    let e = &sol.state;
    let lay = e.layout();
    let mut err = DVector::zeros(lay.len());
    for j in 0..2 {
        err.fixed_rows_mut::<3>(lay.sheet(j))
            .copy_from(&(truth.rig.sheets[j] - e.rig.sheets[j]));
    }
    let dr = (e.rig.hand_eye_rotation.inverse() * truth.rig.hand_eye_rotation).scaled_axis();
    err.fixed_rows_mut::<3>(lay.rotation()).copy_from(&dr);
    err.fixed_rows_mut::<3>(lay.translation())
        .copy_from(&(truth.rig.hand_eye_translation_m - e.rig.hand_eye_translation_m));
    for k in 0..4 {
        err[lay.intrinsics() + k] = truth.rig.intrinsics[k] - e.rig.intrinsics[k];
    }
    let (t1, t2) = reach_calib::model::tangent_basis(&e.plane.normal);
    err[lay.plane_normal()] = truth.plane.normal.dot(&t1);
    err[lay.plane_normal() + 1] = truth.plane.normal.dot(&t2);
    err[lay.plane_distance()] = truth.plane.distance_m - e.plane.distance_m;
    let mut chi2 = 0.0;
    for k in 0..lay.len() {
        let std = sol.std[k].expect("determined");
        let z = err[k] / std;
        chi2 += z * z;
        eprintln!(
            "{:28} error {:+.3e}  bound {:.3e}  ({:+.2} σ)",
            sol.names[k], err[k], std, z
        );
        assert!(z.abs() < 4.0, "{}: {z:.2} σ", sol.names[k]);
    }
    // The normalised errors' sum of squares, against its χ² with one
    // degree per parameter (mean 25 for 25; 2.5 × is far out in the tail).
    eprintln!(
        "{} observations, rms {:.4} px, χ² {chi2:.1} for {} parameters",
        obs.len(),
        sol.rms_px,
        lay.len()
    );
    assert!(chi2 < 2.5 * lay.len() as f64, "χ² {chi2:.1}");
    assert!(
        (sol.rms_px - sigma).abs() < 0.2 * sigma,
        "rms {}",
        sol.rms_px
    );
    // How far this design is from issue 27's targets (0.05°, 0.2 mm,
    // 0.2 %): printed, not judged here; `reach-bench calibrate`'s designed
    // motion is what they are for.
    let dt = (truth.rig.hand_eye_translation_m - e.rig.hand_eye_translation_m).norm();
    let worst_k = (0..4)
        .map(|k| (truth.rig.intrinsics[k] - e.rig.intrinsics[k]).abs() / truth.rig.intrinsics[k])
        .fold(0.0, f64::max);
    eprintln!(
        "hand–eye off by {:.4}° and {:.3} mm, intrinsics by {:.3} % at worst",
        dr.norm().to_degrees(),
        dt * 1e3,
        worst_k * 100.0
    );
}

#[test]
fn translations_alone_leave_part_of_the_hand_eye_undetermined() {
    // With the flange's orientation fixed, the robot's translations show
    // the surface's normal in the base frame (the distance changes along
    // it) and the stripes show it in the camera frame, which fixes the
    // hand–eye rotation but for a turn about that normal (here about the
    // camera's optical axis, which looks straight down at the surface).
    // The translation of the camera on the flange is seen only through the
    // distance to the plane: its parts within the plane never, its part
    // along the normal only against the plane's own offset. No value is
    // given for parameters in those directions.
    let mut noise = Noise::new(11);
    let truth = truth();
    let obs = observe(&truth, &poses(&mut noise, 60, 0.0, 0.0), 0.05, &mut noise);
    let sol = solve(&[nominal()], &obs, &Options::default()).expect("solved");
    let undetermined = sol.undetermined();
    eprintln!("undetermined: {undetermined:?}");
    for name in [
        "hand_eye.rotation_z",
        "hand_eye.translation_x",
        "hand_eye.translation_y",
        "hand_eye.translation_z",
        "surface.distance",
    ] {
        assert!(
            undetermined.contains(&name),
            "{name} given a value: {undetermined:?}"
        );
    }
    assert!(
        !undetermined.contains(&"hand_eye.rotation_x"),
        "the tilt of the camera on the flange is seen: {undetermined:?}"
    );
    // No calibration file with those values: the writer refuses, naming them.
    match reach_calib::report::calibration_toml(&sol) {
        Err(reach_calib::report::WriteError::Undetermined(names)) => {
            assert!(
                names.iter().any(|n| n == "hand_eye.rotation_z"),
                "{names:?}"
            );
        }
        other => panic!("a calibration.toml from an undetermined rig: {other:?}"),
    }
    let report = reach_calib::report::report_json(&sol);
    let params = report["parameters"].as_array().unwrap();
    assert!(params.iter().any(|p| p["name"] == "hand_eye.rotation_z"
        && p["value"].is_null()
        && p["bound"].is_null()));
}

/// Each parameter's bound from noiseless data at the truth, for `poses`
/// each observed `samples` times with `sigma` per segment end.
fn bounds(
    poses: &[(UnitQuaternion<f64>, Vector3<f64>)],
    samples: usize,
    sigma: f64,
) -> Vec<Option<f64>> {
    let truth = truth();
    let mut quiet = Noise::new(1);
    let obs = observe(&truth, poses, 0.0, &mut quiet);
    let options = Options {
        noise_px: sigma / (samples as f64).sqrt(),
        ..Options::default()
    };
    solve(&[truth], &obs, &options).expect("solved").std
}

#[test]
fn a_designed_motion_tells_more_than_a_random_one_of_the_same_length() {
    use reach_calib::design::{Image, Reach, candidates, design};
    let nominal = nominal();
    // The camera 0.28 m above the surface, looking straight down.
    let start = (
        UnitQuaternion::from_scaled_axis(Vector3::new(std::f64::consts::PI, 0.0, 0.0)),
        Vector3::new(0.0, 0.0, 0.28),
    );
    let reach = Reach {
        tilt_rad: 0.25,
        roll_rad: 0.4,
        depth_m: 0.05,
        lateral_m: 0.04,
        steps: 3,
    };
    let image = Image {
        width: WIDTH,
        height: HEIGHT,
        half_length_px: 150.0,
        margin_px: 5.0,
    };
    // Prior scales: the nominal's uncertainty (0.05 in a, 3° and 10 mm,
    // 10 % of K, 2° and 2 cm of the surface).
    let lay = nominal.layout();
    let mut prior = vec![0.05; lay.len()];
    for k in 0..3 {
        prior[lay.rotation() + k] = 3f64.to_radians();
        prior[lay.translation() + k] = 0.01;
    }
    for (k, v) in nominal.rig.intrinsics.iter().enumerate() {
        prior[lay.intrinsics() + k] = 0.1 * v;
    }
    prior[lay.plane_normal()] = 2f64.to_radians();
    prior[lay.plane_normal() + 1] = 2f64.to_radians();
    prior[lay.plane_distance()] = 0.02;
    let cands = candidates(&nominal, &start, &reach);
    let count = 24;
    let designed = design(&nominal, &cands, &image, count, &prior);
    assert_eq!(designed.len(), count);
    let mut noise = Noise::new(5);
    let random = poses(&mut noise, count, 0.25, 0.4);
    // 50 samples at each pose (half a second at 100 Hz), 0.05 px per end.
    let (d, r) = (bounds(&designed, 50, 0.05), bounds(&random, 50, 0.05));
    let names = lay.names();
    let mut better = 0;
    for k in 0..lay.len() {
        let (dk, rk) = (
            d[k].expect("designed: determined"),
            r[k].unwrap_or(f64::INFINITY),
        );
        eprintln!("{:28} designed {dk:.3e}  random {rk:.3e}", names[k]);
        better += usize::from(dk < rk);
    }
    // log det of the bounds' product, both ways: the design's is smaller.
    let volume = |b: &[Option<f64>]| {
        b.iter()
            .map(|s| s.unwrap_or(f64::INFINITY).ln())
            .sum::<f64>()
    };
    eprintln!(
        "{better}/{} bounds smaller designed; log volume {:.2} against {:.2}",
        lay.len(),
        volume(&d),
        volume(&r)
    );
    assert!(volume(&d) < volume(&r));
    let rot = (0..3)
        .map(|c| d[lay.rotation() + c].unwrap())
        .fold(0.0, f64::max);
    let tr = (0..3)
        .map(|c| d[lay.translation() + c].unwrap())
        .fold(0.0, f64::max);
    eprintln!(
        "designed: hand–eye rotation bound {:.4}°, translation {:.3} mm",
        rot.to_degrees(),
        tr * 1e3
    );
}
