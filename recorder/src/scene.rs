//! The 3D scene for Foxglove (`/scene`, foxglove.SceneUpdate): the object's
//! faces, the light sheets fixed to the camera frame, the stripe in 3D, and
//! the camera's path so far.

use foxglove::messages::{
    Color, LinePrimitive, Point3, Pose, Quaternion, SceneEntity, SceneUpdate,
    TriangleListPrimitive, Vector3, line_primitive,
};
use nalgebra::Vector3 as V3;
use reach_core::camera::Intrinsics;
use reach_sim::scenario::{Scenario, World};
use reach_sim::scene::emitter_of;

/// The identity pose.
#[must_use]
pub fn identity() -> Pose {
    Pose {
        position: Some(Vector3 {
            x: 0.0,
            y: 0.0,
            z: 0.0,
        }),
        orientation: Some(Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }),
    }
}

fn p3(v: &V3<f64>) -> Point3 {
    Point3 {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

fn color(r: f64, g: f64, b: f64, a: f64) -> Color {
    Color { r, g, b, a }
}

fn entity(id: &str, frame: &str, stamp: foxglove::messages::Timestamp) -> SceneEntity {
    SceneEntity {
        timestamp: Some(stamp),
        frame_id: frame.into(),
        id: id.into(),
        ..SceneEntity::default()
    }
}

/// The static part: faces (object frame) and light sheets (camera frame).
#[must_use]
pub fn static_scene(scenario: &Scenario, world: &World, stamp_ns: u64) -> SceneUpdate {
    let stamp = crate::encode::timestamp(stamp_ns);
    // In the object's frame (`/tf` world → object: the object's
    // displacement, the identity for one at rest), so a moving part moves.
    let mut faces = entity("faces", "object", stamp);
    faces.frame_locked = true;
    for (i, face) in world.faces.iter().enumerate() {
        let vertices: Vec<V3<f64>> = if face.vertices.is_empty() {
            // An unbounded plane: draw 2 m around the goal's foot point.
            let n = -face.normal;
            let foot = n * world.face_offset;
            let helper = if n.x.abs() < 0.9 { V3::x() } else { V3::y() };
            let e1 = (helper - n * helper.dot(&n)).normalize();
            let e2 = n.cross(&e1);
            [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
                .iter()
                .map(|(a, b)| foot + e1 * *a + e2 * *b)
                .collect()
        } else {
            face.vertices.clone()
        };
        let mut points = Vec::new();
        for k in 1..vertices.len().saturating_sub(1) {
            points.extend([p3(&vertices[0]), p3(&vertices[k]), p3(&vertices[k + 1])]);
        }
        let c = if i == 0 {
            color(0.2, 0.8, 0.3, 0.7)
        } else {
            color(0.6, 0.6, 0.65, 0.5)
        };
        faces.triangles.push(TriangleListPrimitive {
            pose: Some(identity()),
            points,
            color: Some(c),
            ..TriangleListPrimitive::default()
        });
    }
    let mut sheets = entity("light_sheets", "camera", stamp);
    sheets.frame_locked = true;
    let k = Intrinsics::from_array(scenario.camera.nominal_intrinsics);
    let (w, h) = (
        f64::from(scenario.camera.image_size[0]),
        f64::from(scenario.camera.image_size[1]),
    );
    let far = scenario.goal.distance_m * scenario.start.tau.max(1.0) * 1.3;
    for sheet in &world.sheets {
        let e = emitter_of(sheet);
        let n = sheet.normal;
        let ends: Vec<V3<f64>> = if n.x.abs() >= n.y.abs() {
            [-k.v0 / k.alpha_v, (h - k.v0) / k.alpha_v]
                .iter()
                .map(|t| {
                    let y = t * far;
                    V3::new((sheet.z0 - n.y * y - n.z * far) / n.x, y, far)
                })
                .collect()
        } else {
            [-k.u0 / k.alpha_u, (w - k.u0) / k.alpha_u]
                .iter()
                .map(|t| {
                    let x = t * far;
                    V3::new(x, (sheet.z0 - n.x * x - n.z * far) / n.y, far)
                })
                .collect()
        };
        sheets.triangles.push(TriangleListPrimitive {
            pose: Some(identity()),
            points: vec![p3(&e), p3(&ends[0]), p3(&ends[1])],
            color: Some(color(1.0, 0.2, 0.1, 0.25)),
            ..TriangleListPrimitive::default()
        });
    }
    SceneUpdate {
        deletions: Vec::new(),
        entities: vec![faces, sheets],
    }
}

/// The moving part: the stripe (camera frame) and the camera path (world).
#[must_use]
pub fn dynamic_scene(stripe: &[Vec<V3<f64>>], path: &[V3<f64>], stamp_ns: u64) -> SceneUpdate {
    let stamp = crate::encode::timestamp(stamp_ns);
    let mut s = entity("stripe", "camera", stamp);
    s.frame_locked = true;
    for points in stripe {
        s.lines.push(LinePrimitive {
            r#type: line_primitive::Type::LineStrip as i32,
            pose: Some(identity()),
            thickness: 3.0,
            scale_invariant: true,
            points: points.iter().map(p3).collect(),
            color: Some(color(1.0, 0.1, 0.1, 1.0)),
            ..LinePrimitive::default()
        });
    }
    let mut p = entity("camera_path", "world", stamp);
    p.lines.push(LinePrimitive {
        r#type: line_primitive::Type::LineStrip as i32,
        pose: Some(identity()),
        thickness: 2.0,
        scale_invariant: true,
        points: path.iter().map(p3).collect(),
        color: Some(color(0.2, 0.5, 1.0, 1.0)),
        ..LinePrimitive::default()
    });
    SceneUpdate {
        deletions: Vec::new(),
        entities: vec![s, p],
    }
}
