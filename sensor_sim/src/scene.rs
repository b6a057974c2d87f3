//! The scene and the laser-stripe renderer (method.md §2; architecture.md, reach-sim).
//!
//! Faces are convex polygons (or one unbounded plane). Each light sheet's
//! stripe is rendered as a real head would see it: the 3D line where the
//! sheet meets each face's plane is clipped to the face polygon, projected,
//! and sampled once per image row (or column, for near-horizontal stripes)
//! at the sub-pixel position where it crosses that row. A candidate point is
//! kept only if the camera sees it (no face nearer along the pixel ray) and
//! the laser reaches it (no face between the emitter and the point); of the
//! visible candidates in a row the nearest wins, as the brightest peak would.
//!
//! This deliberately does not use the servo's line formula ℓ = r n_s − z0 n:
//! the renderer is the physics the servo's model is tested against.

use crate::head::{Camera, Sheet};
use crate::rng::Rng;
use nalgebra::{UnitQuaternion, Vector3};

/// A planar face: `normal · X = offset` (normal outward from the object),
/// bounded by a convex polygon whose vertices run counter-clockwise seen
/// from outside; no vertices means an unbounded plane.
#[derive(Debug, Clone, PartialEq)]
pub struct Face {
    /// Outward unit normal.
    pub normal: Vector3<f64>,
    /// Plane offset.
    pub offset: f64,
    /// Polygon vertices; empty for an unbounded plane.
    pub vertices: Vec<Vector3<f64>>,
}

impl Face {
    /// Whether `x` (on the plane) lies inside the polygon.
    #[must_use]
    pub fn contains(&self, x: &Vector3<f64>) -> bool {
        let n = self.vertices.len();
        if n == 0 {
            return true;
        }
        (0..n).all(|i| {
            let (a, b) = (self.vertices[i], self.vertices[(i + 1) % n]);
            (b - a).cross(&(x - a)).dot(&self.normal) >= -1e-12
        })
    }

    /// The same face expressed in a frame where points map by `x ↦ R (x − c)`.
    fn transformed(&self, to_frame: &UnitQuaternion<f64>, origin: &Vector3<f64>, out: &mut Self) {
        out.normal = to_frame * self.normal;
        out.offset = self.offset - self.normal.dot(origin);
        out.vertices.clear();
        out.vertices
            .extend(self.vertices.iter().map(|v| to_frame * (v - origin)));
    }
}

/// A box whose front face is the grasping face: centred at `centre`, front
/// face normal `-towards` (facing the camera), edge `size_m`, depth `depth_m`.
#[must_use]
pub fn box_faces(
    front_centre: &Vector3<f64>,
    inward: &Vector3<f64>,
    size_m: f64,
    depth_m: f64,
) -> Vec<Face> {
    let n = inward.normalize();
    let helper = if n.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let e1 = (helper - n * helper.dot(&n)).normalize();
    let e2 = n.cross(&e1);
    let h = 0.5 * size_m;
    let corner =
        |a: f64, b: f64, depth: f64| front_centre + e1 * (a * h) + e2 * (b * h) + n * depth;
    let quad = |vs: [Vector3<f64>; 4]| {
        // Outward normal from the winding; flip the winding if it points inward.
        let centre_of_box = front_centre + n * (0.5 * depth_m);
        let mut vertices = vs.to_vec();
        let mut normal = (vs[1] - vs[0]).cross(&(vs[2] - vs[0])).normalize();
        if normal.dot(&(vs[0] - centre_of_box)) < 0.0 {
            normal = -normal;
            vertices.reverse();
        }
        Face {
            normal,
            offset: normal.dot(&vs[0]),
            vertices,
        }
    };
    let (f, b) = (0.0, depth_m);
    vec![
        quad([
            corner(-1.0, -1.0, f),
            corner(1.0, -1.0, f),
            corner(1.0, 1.0, f),
            corner(-1.0, 1.0, f),
        ]),
        quad([
            corner(-1.0, -1.0, b),
            corner(-1.0, 1.0, b),
            corner(1.0, 1.0, b),
            corner(1.0, -1.0, b),
        ]),
        quad([
            corner(-1.0, -1.0, f),
            corner(-1.0, 1.0, f),
            corner(-1.0, 1.0, b),
            corner(-1.0, -1.0, b),
        ]),
        quad([
            corner(1.0, -1.0, f),
            corner(1.0, -1.0, b),
            corner(1.0, 1.0, b),
            corner(1.0, 1.0, f),
        ]),
        quad([
            corner(-1.0, -1.0, f),
            corner(-1.0, -1.0, b),
            corner(1.0, -1.0, b),
            corner(1.0, -1.0, f),
        ]),
        quad([
            corner(-1.0, 1.0, f),
            corner(1.0, 1.0, f),
            corner(1.0, 1.0, b),
            corner(-1.0, 1.0, b),
        ]),
    ]
}

/// Peak noise of the head.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NoiseConfig {
    /// Gaussian std of the peak position, pixels.
    pub peak_sigma_px: f64,
    /// Fraction of peaks replaced by a random position (specular spots).
    pub outlier_fraction: f64,
    /// Fraction of rows without a peak.
    pub dropout_fraction: f64,
}

/// One rendered peak.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Peak {
    /// Column, pixels.
    pub u: f64,
    /// Row, pixels.
    pub v: f64,
    /// Index of the face it lies on.
    pub face: usize,
}

/// A sheet ∩ face line `p + s d`, visible for s in [lo, hi].
type ClippedLine = (Vector3<f64>, Vector3<f64>, f64, f64);

/// The renderer's reusable buffers (one set per scene).
#[derive(Debug, Clone, Default)]
pub struct Renderer {
    faces_in_camera: Vec<Face>,
    /// Per face: clipped line parameters for the current sheet.
    segments: Vec<Option<ClippedLine>>,
}

/// Where the laser of `sheet` sits (see [`Sheet::emitter`]).
#[must_use]
pub fn emitter_of(sheet: &Sheet) -> Vector3<f64> {
    sheet.emitter()
}

/// Clips the line `p + s d` to a convex polygon on its plane: the s-interval inside.
fn clip_to_polygon(face: &Face, p: &Vector3<f64>, d: &Vector3<f64>) -> Option<(f64, f64)> {
    let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
    let n = face.vertices.len();
    for i in 0..n {
        let (a, b) = (face.vertices[i], face.vertices[(i + 1) % n]);
        // Inside when (b − a) × (x − a) · normal ≥ 0; linear in s.
        let edge = (b - a).cross(&face.normal);
        // (b−a)×(x−a)·n = (x−a)·(n×(b−a)) = −(x−a)·edge
        let c0 = -(p - a).dot(&edge);
        let c1 = -d.dot(&edge);
        if c1.abs() < 1e-15 {
            if c0 < -1e-12 {
                return None;
            }
        } else if c1 > 0.0 {
            lo = lo.max(-c0 / c1);
        } else {
            hi = hi.min(-c0 / c1);
        }
    }
    (lo <= hi).then_some((lo, hi))
}

/// Whether the open segment from `from` to `to` crosses a face other than `skip`.
fn blocked(faces: &[Face], skip: usize, from: &Vector3<f64>, to: &Vector3<f64>) -> bool {
    let dir = to - from;
    faces.iter().enumerate().any(|(g, face)| {
        if g == skip {
            return false;
        }
        let denom = face.normal.dot(&dir);
        if denom.abs() < 1e-15 {
            return false;
        }
        let t = (face.offset - face.normal.dot(from)) / denom;
        t > 1e-9 && t < 1.0 - 1e-9 && face.contains(&(from + dir * t))
    })
}

impl Renderer {
    /// Renders one sheet's profile into `out` (cleared first), seen from
    /// camera pose (R_WC, c) with the true intrinsics and image size.
    #[allow(clippy::too_many_arguments)]
    pub fn render(
        &mut self,
        faces: &[Face],
        camera_in_world: (&UnitQuaternion<f64>, &Vector3<f64>),
        intrinsics: &Camera,
        image_size: (u32, u32),
        sheet: &Sheet,
        noise: &NoiseConfig,
        rng: &mut Rng,
        out: &mut Vec<Peak>,
    ) {
        out.clear();
        let (rotation, centre) = camera_in_world;
        let to_camera = rotation.inverse();
        self.faces_in_camera.resize_with(faces.len(), || Face {
            normal: Vector3::z(),
            offset: 0.0,
            vertices: Vec::new(),
        });
        for (f, c) in faces.iter().zip(self.faces_in_camera.iter_mut()) {
            f.transformed(&to_camera, centre, c);
        }
        let emitter = sheet.emitter();
        // Per face: the sheet ∩ plane line, clipped to the polygon.
        self.segments.clear();
        for face in &self.faces_in_camera {
            // The camera must be in front of the face (n points out of the
            // object, so a visible face has n·c < offset: offset < 0 here).
            let meet = (face.offset < 0.0)
                .then(|| sheet.meet(&face.normal, face.offset))
                .flatten();
            let Some((p, d)) = meet else {
                self.segments.push(None);
                continue;
            };
            let clip = if face.vertices.is_empty() {
                Some((f64::NEG_INFINITY, f64::INFINITY))
            } else {
                clip_to_polygon(face, &p, &d)
            };
            self.segments.push(clip.map(|(lo, hi)| (p, d, lo, hi)));
        }
        let rows = sheet.scans_rows();
        let (width, height) = (f64::from(image_size.0), f64::from(image_size.1));
        let scans = if rows { image_size.1 } else { image_size.0 };
        for i in 0..scans {
            let fixed = f64::from(i);
            let mut best: Option<(f64, Peak)> = None;
            for (f, seg) in self.segments.iter().enumerate() {
                let Some((p, d, lo, hi)) = seg else { continue };
                // Solve the projection of p + s d onto the scan line.
                let (focal, principal, py, pz, dy, dz) = if rows {
                    (intrinsics.alpha_v, intrinsics.v0, p.y, p.z, d.y, d.z)
                } else {
                    (intrinsics.alpha_u, intrinsics.u0, p.x, p.z, d.x, d.z)
                };
                let denom = focal * dy + (principal - fixed) * dz;
                if denom.abs() < 1e-15 {
                    continue;
                }
                let s = -(focal * py + (principal - fixed) * pz) / denom;
                if s < *lo || s > *hi {
                    continue;
                }
                let x = p + d * s;
                if x.z <= 1e-9 {
                    continue;
                }
                let other = if rows {
                    intrinsics.alpha_u * x.x / x.z + intrinsics.u0
                } else {
                    intrinsics.alpha_v * x.y / x.z + intrinsics.v0
                };
                let limit = if rows { width } else { height };
                if !(0.0..=limit - 1.0).contains(&other) {
                    continue;
                }
                let depth = x.norm();
                if best.is_some_and(|(bd, _)| bd <= depth) {
                    continue;
                }
                if blocked(&self.faces_in_camera, f, &Vector3::zeros(), &x)
                    || blocked(&self.faces_in_camera, f, &emitter, &x)
                {
                    continue;
                }
                let peak = if rows {
                    Peak {
                        u: other,
                        v: fixed,
                        face: f,
                    }
                } else {
                    Peak {
                        u: fixed,
                        v: other,
                        face: f,
                    }
                };
                best = Some((depth, peak));
            }
            let Some((_, mut peak)) = best else { continue };
            if noise.dropout_fraction > 0.0 && rng.uniform() < noise.dropout_fraction {
                continue;
            }
            let limit = if rows { width - 1.0 } else { height - 1.0 };
            let mut along = if rows { peak.u } else { peak.v };
            if noise.outlier_fraction > 0.0 && rng.uniform() < noise.outlier_fraction {
                along = rng.range(0.0, limit);
            } else if noise.peak_sigma_px > 0.0 {
                along = (along + noise.peak_sigma_px * rng.gauss()).clamp(0.0, limit);
            }
            if rows {
                peak.u = along;
            } else {
                peak.v = along;
            }
            out.push(peak);
        }
    }
}
