//! The rig as a 3D scene: the body (the mesh `testbed cad` prints, without the relief's fine
//! shell), the rail and the turntable, and where the turntable and the light put them on a
//! frame. Schematic where the config does not say a size (the table's disc).

use std::collections::HashMap;

use foxglove::messages::{
    line_primitive, CylinderPrimitive, FrameTransform, LinePrimitive, Point3, Pose, SceneEntity,
    SpherePrimitive, Timestamp, TriangleListPrimitive,
};
use nalgebra::{UnitQuaternion, Vector3};
use testbed_config::{Config, Light};
use testbed_scene::body::Body;
use testbed_scene::rig::Rig;

use crate::messages::{point, quaternion, rgba, BODY, RIG};

fn p3(v: &Vector3<f64>) -> Point3 {
    Point3 { x: v.x, y: v.y, z: v.z }
}

/// The body's printed mesh in metres, its vertices shared (an STL repeats each per triangle).
pub fn body_mesh(config: &Config, body: &Body, t: Timestamp) -> SceneEntity {
    let mut index: HashMap<[u32; 3], u32> = HashMap::new();
    let (mut points, mut indices) = (Vec::new(), Vec::new());
    for tri in testbed_cad::body::mesh(config, body) {
        for v in tri.vertices {
            let key = v.0.map(f32::to_bits);
            let i = *index.entry(key).or_insert_with(|| {
                points.push(Point3 {
                    x: v.0[0] as f64 * 1e-3,
                    y: v.0[1] as f64 * 1e-3,
                    z: v.0[2] as f64 * 1e-3,
                });
                points.len() as u32 - 1
            });
            indices.push(i);
        }
    }
    SceneEntity {
        timestamp: Some(t),
        frame_id: BODY.into(),
        id: "body".into(),
        triangles: vec![TriangleListPrimitive {
            pose: Some(identity()),
            points,
            color: Some(rgba(0.75, 0.72, 0.65, 1.0)),
            indices,
            ..Default::default()
        }],
        ..Default::default()
    }
}

fn identity() -> Pose {
    Pose {
        position: Some(point(&Vector3::zeros())),
        orientation: Some(quaternion(&UnitQuaternion::identity())),
    }
}

/// The rail (the optical centre's line over its travel) and the turntable's disc under the
/// body, in the rig frame.
pub fn rig_entity(config: &Config, t: Timestamp) -> SceneEntity {
    let rig = Rig::from_config(&config.stage.geometry);
    let travel = config.stage.rail.travel;
    let rail = LinePrimitive {
        r#type: line_primitive::Type::LineStrip as i32,
        pose: Some(identity()),
        thickness: 4.0,
        scale_invariant: true,
        points: vec![p3(&rig.camera_center_rig(0.0)), p3(&rig.camera_center_rig(travel))],
        color: Some(rgba(0.8, 0.8, 0.8, 1.0)),
        ..Default::default()
    };
    let axis = rig.turntable_axis();
    let reach = Vector3::from(config.body.semi_axes_m).max();
    let thickness = 0.005;
    let centre = rig.pivot() - axis * (reach + thickness);
    let tilt = UnitQuaternion::rotation_between(&Vector3::z(), &axis)
        .unwrap_or_else(UnitQuaternion::identity);
    let table = CylinderPrimitive {
        pose: Some(Pose { position: Some(point(&centre)), orientation: Some(quaternion(&tilt)) }),
        size: Some(point(&Vector3::new(2.4 * reach, 2.4 * reach, thickness))),
        bottom_scale: 1.0,
        top_scale: 1.0,
        color: Some(rgba(0.35, 0.35, 0.4, 1.0)),
    };
    SceneEntity {
        timestamp: Some(t),
        frame_id: RIG.into(),
        id: "rig".into(),
        lines: vec![rail],
        cylinders: vec![table],
        ..Default::default()
    }
}

/// Where the rig frame is in the body frame at a turntable angle: `x_body = pivot +
/// R_k^-1 (x_rig - pivot)` (as `Rig::camera_pose` puts the camera).
pub fn rig_transform(config: &Config, turntable_rad: f64, t: Timestamp) -> FrameTransform {
    let rig = Rig::from_config(&config.stage.geometry);
    let r = rig.table_rotation(turntable_rad).inverse();
    let pivot = rig.pivot();
    FrameTransform {
        timestamp: Some(t),
        parent_frame_id: BODY.into(),
        child_frame_id: RIG.into(),
        translation: Some(point(&(pivot - r * pivot))),
        rotation: Some(quaternion(&r)),
    }
}

/// The LED where the stage's light setting puts it (body frame), `None` when unknown.
pub fn light_entity(
    config: &Config,
    light: &Light,
    turntable_rad: f64,
    t: Timestamp,
) -> Option<SceneEntity> {
    if !(light.arm_rad.is_finite() && light.elevation_rad.is_finite()) {
        return None;
    }
    let rig = Rig::from_config(&config.stage.geometry);
    let at = rig.light_position_body(light, config.light.distance_m, turntable_rad);
    Some(SceneEntity {
        timestamp: Some(t),
        frame_id: BODY.into(),
        id: "light".into(),
        spheres: vec![SpherePrimitive {
            pose: Some(Pose {
                position: Some(point(&at)),
                orientation: Some(quaternion(&UnitQuaternion::identity())),
            }),
            size: Some(point(&Vector3::repeat(0.02))),
            color: Some(rgba(1.0, 0.95, 0.6, light.level.clamp(0.2, 1.0))),
        }],
        ..Default::default()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> Config {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml");
        Config::load(&path).unwrap()
    }

    #[test]
    fn the_body_mesh_shares_its_vertices_and_lies_on_the_body() {
        let c = config();
        let body = Body::from_config(&c.body).unwrap();
        let e = body_mesh(&c, &body, crate::messages::stamp(0));
        let tri = &e.triangles[0];
        assert_eq!(tri.indices.len() % 3, 0);
        assert!(tri.points.len() * 4 < tri.indices.len(), "vertices are shared");
        assert!(tri.indices.iter().all(|&i| (i as usize) < tri.points.len()));
        // Every vertex within the pads' height of the ellipsoid (a metre-scale mistake shows).
        let a = Vector3::from(c.body.semi_axes_m);
        for p in &tri.points {
            let r = (p.x / a.x).powi(2) + (p.y / a.y).powi(2) + (p.z / a.z).powi(2);
            assert!((0.8..1.3).contains(&r), "{p:?}: {r}");
        }
    }

    #[test]
    fn the_rig_transform_puts_the_camera_where_the_rig_does() {
        let c = config();
        let rig = Rig::from_config(&c.stage.geometry);
        let turn = 0.7;
        let tf = rig_transform(&c, turn, crate::messages::stamp(0));
        let (t, q) = (tf.translation.unwrap(), tf.rotation.unwrap());
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z));
        let x_rig = rig.camera_center_rig(0.25);
        let x_body = Vector3::new(t.x, t.y, t.z) + q * x_rig;
        assert!((x_body - rig.camera_pose(0.25, turn).p).norm() < 1e-12);
    }
}
