//! The camera-laser head as the emulator builds it (method.md §2): a pinhole
//! camera and line lasers fixed in its frame, each casting a light sheet
//! (the plane of its fan: through the laser's origin, holding its two fan
//! directions). The stripe on a face is where the fan meets the face.
//!
//! Written from method.md, not taken from reach-core, so that the emulator
//! is an independent oracle: a sign or convention error in the servo's
//! geometry shows up as a closed loop that misses the truth instead of
//! moving both sides together. Image lines here are the images of 3D lines
//! through the pinhole (the join of two projected points), never the
//! servo's line formula.

use nalgebra::Vector3;
use reach_config::{ConfigError, SheetGeometry};

/// A pinhole camera: pixel (u, v) = (α_u x/z + u0, α_v y/z + v0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Focal length along u, pixels.
    pub alpha_u: f64,
    /// Focal length along v, pixels.
    pub alpha_v: f64,
    /// Principal point u, pixels.
    pub u0: f64,
    /// Principal point v, pixels.
    pub v0: f64,
}

/// An image line `u cos θ + v sin θ = ρ` in pixels, ρ ≥ 0 (method.md §2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelLine {
    /// Angle of the line's normal, radians, in (−π, π].
    pub theta: f64,
    /// Distance from the pixel origin, pixels, ≥ 0.
    pub rho: f64,
}

impl PixelLine {
    /// From `a u + b v + c = 0`; `None` for a degenerate triple.
    #[must_use]
    pub fn from_coefficients(a: f64, b: f64, c: f64) -> Option<Self> {
        let h = a.hypot(b);
        if !(h.is_finite() && h > 1e-300 && c.is_finite()) {
            return None;
        }
        // a u + b v = −c; make the right side non-negative.
        let s = if c > 0.0 { -1.0 } else { 1.0 };
        Some(Self {
            theta: (s * b).atan2(s * a),
            rho: -s * c / h,
        })
    }
}

impl Camera {
    /// From (α_u, α_v, u0, v0).
    #[must_use]
    pub const fn from_array(k: [f64; 4]) -> Self {
        Self {
            alpha_u: k[0],
            alpha_v: k[1],
            u0: k[2],
            v0: k[3],
        }
    }

    /// The homogeneous pixel (u w, v w, w) of a camera-frame point or
    /// direction `x`, with w = x_z.
    #[must_use]
    pub fn homogeneous(&self, x: &Vector3<f64>) -> Vector3<f64> {
        Vector3::new(
            self.alpha_u * x.x + self.u0 * x.z,
            self.alpha_v * x.y + self.v0 * x.z,
            x.z,
        )
    }

    /// The pixel of a camera-frame point in front of the camera.
    #[must_use]
    pub fn project(&self, x: &Vector3<f64>) -> Option<(f64, f64)> {
        (x.z > 1e-12).then(|| {
            (
                self.alpha_u * x.x / x.z + self.u0,
                self.alpha_v * x.y / x.z + self.v0,
            )
        })
    }

    /// The image of the 3D line `p + s d` (camera frame): the join of the
    /// image of `p` and the vanishing point of `d`, in homogeneous pixels.
    #[must_use]
    pub fn image_of_line(&self, p: &Vector3<f64>, d: &Vector3<f64>) -> Option<PixelLine> {
        let l = self.homogeneous(p).cross(&self.homogeneous(d));
        PixelLine::from_coefficients(l.x, l.y, l.z)
    }
}

/// A line laser fixed in the camera frame: its light leaves `origin` in a
/// flat fan spanned by `central` (the ray through the middle of the fan)
/// and `spread` (the direction the fan opens along). The light sheet is the
/// plane of the fan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Laser {
    /// Where the light leaves the laser, m (camera frame).
    pub origin: Vector3<f64>,
    /// The fan's central ray (any length).
    pub central: Vector3<f64>,
    /// The axis the fan opens along (any length, not along `central`).
    pub spread: Vector3<f64>,
}

impl Laser {
    /// A laser mounted as the paper's calibration describes it (method.md
    /// §2), read physically: it sits on the camera's horizontal axis at the
    /// baseline `baseline_m` from the lens, on the −x side; its central ray
    /// leaves at the disparity angle α from the baseline, towards the
    /// optical axis; its fan opens along the camera's vertical axis, turned
    /// by the tilt β about the optical axis.
    #[must_use]
    pub fn mounted(alpha_rad: f64, beta_rad: f64, baseline_m: f64) -> Self {
        Self {
            origin: Vector3::new(-baseline_m, 0.0, 0.0),
            central: Vector3::new(alpha_rad.cos(), 0.0, alpha_rad.sin()),
            spread: Vector3::new(-beta_rad.sin(), beta_rad.cos(), 0.0),
        }
    }

    /// The laser whose fan lies in the plane `normal · X = offset`, as a
    /// laser mounted beside the lens is: where the plane crosses the
    /// camera's x axis (or y axis, whichever it meets nearer the lens;
    /// on the optical axis when it crosses neither), its central ray aimed
    /// at the plane's crossing of the optical axis (straight ahead when it
    /// has none), its fan opening across. `None` for a plane through the
    /// camera centre or a zero normal.
    #[must_use]
    pub fn in_plane(normal: &Vector3<f64>, offset: f64) -> Option<Self> {
        let scale = normal.norm();
        if !(scale > 1e-12 && offset.is_finite() && offset.abs() > 1e-12 * scale) {
            return None;
        }
        let origin = if normal.x.abs().max(normal.y.abs()) < 1e-9 * scale {
            *normal * (offset / (scale * scale))
        } else if normal.x.abs() >= normal.y.abs() {
            Vector3::new(offset / normal.x, 0.0, 0.0)
        } else {
            Vector3::new(0.0, offset / normal.y, 0.0)
        };
        let ahead = if normal.z.abs() > 1e-9 * scale {
            Vector3::new(0.0, 0.0, offset / normal.z) - origin
        } else {
            Vector3::z()
        };
        // Within the plane: drop any part along the normal.
        let central = ahead - *normal * (normal.dot(&ahead) / (scale * scale));
        let spread = normal.cross(&central);
        (central.norm() > 1e-12 && spread.norm() > 1e-12).then_some(Self {
            origin,
            central,
            spread,
        })
    }

    /// The light sheet of this laser: the plane through `origin` that holds
    /// both fan directions.
    #[must_use]
    pub fn sheet(&self) -> Sheet {
        let n = self.central.cross(&self.spread);
        let n = n / n.norm();
        let offset = n.dot(&self.origin);
        // Written with the offset positive: the camera centre on the
        // normal's negative side.
        let sign = if offset < 0.0 { -1.0 } else { 1.0 };
        Sheet {
            laser: *self,
            normal: n * sign,
            z0: offset * sign,
        }
    }
}

/// A light sheet in the camera frame: the plane `normal · X = z0` of a
/// [`Laser`]'s fan (unit normal, `z0` the plane's distance from the camera
/// centre).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sheet {
    /// The laser that casts it.
    pub laser: Laser,
    /// Unit plane normal (camera frame), oriented so that `z0 > 0`.
    pub normal: Vector3<f64>,
    /// Distance of the plane from the camera centre, m.
    pub z0: f64,
}

impl Sheet {
    /// The line the laser draws on the plane `nᵀX = offset` (camera frame):
    /// a point (where the fan's ray that meets the plane most squarely hits
    /// it) and a direction (the fan's direction along the plane); `None`
    /// when the fan is parallel to the plane.
    #[must_use]
    pub fn meet(
        &self,
        plane_normal: &Vector3<f64>,
        plane_offset: f64,
    ) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let Laser {
            origin,
            central,
            spread,
        } = self.laser;
        let (a, b) = (plane_normal.dot(&central), plane_normal.dot(&spread));
        // The fan direction that gains no height over the plane.
        let along = spread * a - central * b;
        if along.norm() < 1e-12 * central.norm() * spread.norm() * plane_normal.norm() {
            return None;
        }
        // The fan direction that climbs it fastest, and where it arrives.
        let squarely = central * a + spread * b;
        let t = (plane_offset - plane_normal.dot(&origin)) / plane_normal.dot(&squarely);
        Some((origin + squarely * t, along))
    }

    /// Where its laser sits.
    #[must_use]
    pub fn emitter(&self) -> Vector3<f64> {
        self.laser.origin
    }

    /// Whether the stripe is scanned by rows (the fan opens more along the
    /// camera's vertical than its horizontal axis: a near-vertical stripe
    /// each row crosses once), else by columns.
    #[must_use]
    pub fn scans_rows(&self) -> bool {
        self.laser.spread.y.abs() >= self.laser.spread.x.abs()
    }
}

/// A sheet in a scenario file, with the keys of reachd's `[[servo.sheets]]`
/// (one head description serves both), read as how the laser is mounted.
pub use reach_config::SheetSpec;

/// The sheet of the laser a scenario entry describes: a plane is cast by
/// [`Laser::in_plane`], the paper's calibration read as [`Laser::mounted`];
/// `key` names the entry in errors.
pub fn build_sheet(spec: &SheetSpec, key: &str) -> Result<Sheet, ConfigError> {
    let laser = match spec.geometry(key)? {
        SheetGeometry::Plane { normal, z0_m } => Laser::in_plane(&Vector3::from(normal), z0_m)
            .ok_or_else(|| {
                ConfigError::new(format!("{key}.normal"), "no laser casts this plane")
            })?,
        SheetGeometry::Calibration {
            alpha_rad,
            beta_rad,
            baseline_m,
        } => Laser::mounted(alpha_rad, beta_rad, baseline_m),
    };
    Ok(laser.sheet())
}

/// The total-least-squares line through pixels, as a user's teach step fits
/// the stripe it sees; `None` with fewer than two distinct points.
#[must_use]
pub fn fit_line(points: &[(f64, f64)]) -> Option<PixelLine> {
    if points.len() < 2 {
        return None;
    }
    let n = points.len() as f64;
    let (su, sv) = points
        .iter()
        .fold((0.0, 0.0), |(a, b), &(u, v)| (a + u, b + v));
    let (mu, mv) = (su / n, sv / n);
    let (mut suu, mut suv, mut svv) = (0.0, 0.0, 0.0);
    for &(u, v) in points {
        let (du, dv) = (u - mu, v - mv);
        suu += du * du;
        suv += du * dv;
        svv += dv * dv;
    }
    if suu + svv < 1e-18 {
        return None;
    }
    // The normal is the scatter's minor axis: angle φ with tan 2φ = 2 suv / (suu − svv)
    // gives the major axis; the normal is perpendicular to it.
    let major = 0.5 * (2.0 * suv).atan2(suu - svv);
    let (a, b) = (-major.sin(), major.cos());
    PixelLine::from_coefficients(a, b, -(a * mu + b * mv))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_line_fitted_through_points_of_a_known_line_is_that_line() {
        for (theta, rho) in [(0.3, 120.0), (-2.0, 5.0), (1.2, 300.0), (3.0, 0.5)] {
            let (c, s) = (f64::cos(theta), f64::sin(theta));
            let points: Vec<(f64, f64)> = (0..50)
                .map(|i| {
                    let t = f64::from(i) * 7.0 - 150.0;
                    (rho * c - t * s, rho * s + t * c)
                })
                .collect();
            let fit = fit_line(&points).unwrap();
            assert!((fit.theta - theta).abs() < 1e-9, "{fit:?} vs θ {theta}");
            assert!((fit.rho - rho).abs() < 1e-9, "{fit:?} vs ρ {rho}");
        }
    }

    #[test]
    fn the_image_of_a_3d_line_passes_through_its_projected_points() {
        let camera = Camera::from_array([800.0, 780.0, 320.0, 240.0]);
        let (p, d) = (Vector3::new(0.05, -0.02, 0.4), Vector3::new(0.1, 1.0, 0.3));
        let line = camera.image_of_line(&p, &d).unwrap();
        for s in [-0.1, 0.0, 0.05, 0.2] {
            let (u, v) = camera.project(&(p + d * s)).unwrap();
            let residual = u * line.theta.cos() + v * line.theta.sin() - line.rho;
            assert!(residual.abs() < 1e-9, "s {s}: {residual}");
        }
        assert!(line.rho >= 0.0);
    }

    #[test]
    fn the_mounted_laser_lights_the_points_of_eq_5() {
        // method.md §2 as written: the points with z = y0 tan α + tan α (x +
        // y tan β) are lit, and the laser sits at the baseline on x.
        let (alpha, beta, y0) = (0.5f64, 0.1f64, 0.06);
        let spec = SheetSpec {
            alpha_rad: Some(alpha),
            beta_rad: Some(beta),
            baseline_m: Some(y0),
            ..SheetSpec::default()
        };
        let sheet = build_sheet(&spec, "sheets[0]").unwrap();
        for (x, y) in [(0.03, -0.07), (-0.2, 0.4), (0.0, 0.0)] {
            let z = y0 * alpha.tan() + alpha.tan() * (x + y * beta.tan());
            let residual = sheet.normal.dot(&Vector3::new(x, y, z)) - sheet.z0;
            assert!(residual.abs() < 1e-12, "({x}, {y}): {residual}");
        }
        assert_eq!(sheet.emitter(), Vector3::new(-y0, 0.0, 0.0));
        assert!(sheet.scans_rows());
        let bad = SheetSpec {
            alpha_rad: Some(2.0),
            baseline_m: Some(0.06),
            ..SheetSpec::default()
        };
        assert_eq!(
            build_sheet(&bad, "sheets[1]").unwrap_err().key,
            "sheets[1].alpha_rad"
        );
    }

    #[test]
    fn a_plane_sheet_has_its_laser_beside_the_lens_aimed_at_the_axis_crossing() {
        // The workcell's sheets: baseline 0.05 m, crossing the optical axis
        // at 0.3 m, one beside the lens horizontally, one vertically.
        for (normal, origin, rows) in [
            ([-6.0, 0.0, 1.0], Vector3::new(-0.05, 0.0, 0.0), true),
            ([0.0, -6.0, 1.0], Vector3::new(0.0, -0.05, 0.0), false),
        ] {
            let spec = SheetSpec {
                normal: Some(normal),
                z0_m: Some(0.3),
                ..SheetSpec::default()
            };
            let sheet = build_sheet(&spec, "sheets[0]").unwrap();
            assert!((sheet.emitter() - origin).norm() < 1e-15);
            assert_eq!(sheet.scans_rows(), rows);
            // The central ray reaches the optical axis at 0.3 m.
            let l = sheet.laser;
            let k = usize::from(l.origin.x == 0.0);
            let t = -l.origin[k] / l.central[k];
            let hit = l.origin + l.central * t;
            assert!((hit - Vector3::new(0.0, 0.0, 0.3)).norm() < 1e-12, "{hit}");
            // The plane's distance from the lens: 0.3 / |n|.
            let n = Vector3::from(normal);
            assert!((sheet.z0 - 0.3 / n.norm()).abs() < 1e-15);
        }
    }

    #[test]
    fn the_stripe_on_a_plane_lies_on_both_the_plane_and_the_fan() {
        let sheet = Laser::mounted(1.2, -0.3, 0.1).sheet();
        let face = Vector3::new(0.2, -0.1, 1.0).normalize();
        let (p, d) = sheet.meet(&face, 0.8).unwrap();
        for s in [-1.0, 0.0, 2.5] {
            let x = p + d * s;
            assert!((face.dot(&x) - 0.8).abs() < 1e-12);
            // On the fan: in the plane of origin, central and spread.
            let l = sheet.laser;
            let volume = (x - l.origin).dot(&l.central.cross(&l.spread));
            assert!(volume.abs() < 1e-12, "{volume}");
        }
        // A face the fan runs parallel to shows no stripe.
        assert!(sheet.meet(&sheet.normal, 1.0).is_none());
    }
}
