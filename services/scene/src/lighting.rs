//! The light as a sweep sets it, and the illumination geometry each frame records.

use nalgebra::Vector3;

use crate::body::Body;
use crate::camera::Camera;
use crate::ellipsoid::Ellipsoid;
use crate::geometry::Pose;
use crate::landmarks::{visibility, LandmarkMap, Visibility};
use crate::rig::Rig;
use testbed_config::Config;
use testbed_config::Light;

/// How a frame is lit, in the angles a small-body navigator reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Illumination {
    /// Light - body centre - camera (0: the light behind the camera, fully lit face).
    pub phase_rad: f64,
    /// Between the light and the surface normal at the sub-camera point (the bare
    /// ellipsoid's, where the line from the centre to the camera crosses it); above 90 deg
    /// that point is in the dark.
    pub incidence_rad: f64,
}

/// The illumination geometry of a camera and a light, both in the body frame (centre at the
/// origin).
pub fn illumination(
    ellipsoid: &Ellipsoid,
    light: &Vector3<f64>,
    camera: &Vector3<f64>,
) -> Illumination {
    let sub = ellipsoid.point_toward(camera);
    Illumination {
        phase_rad: angle(light, camera),
        incidence_rad: angle(&ellipsoid.normal(&sub), &(light - sub)),
    }
}

/// The angle between two vectors, exact near 0 and 180 deg too (acos of the cosine is not).
pub fn angle(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b))
}

/// A frame's illumination as the rig knows it: the light where the believed geometry puts
/// the arm, the camera at the stage's truth (body frame).
pub fn of_frame(
    config: &Config,
    light: &Light,
    turntable_rad: f64,
    camera: &Vector3<f64>,
) -> Illumination {
    let rig = Rig::from_config(&config.stage.geometry);
    let at = rig.light_position_body(light, config.light.distance_m, turntable_rad);
    illumination(&Ellipsoid::new(Vector3::from(config.body.semi_axes_m)), &at, camera)
}

/// Where the light is in the body frame and what casts its shadows: one frame's.
pub struct Shadows<'a> {
    body: &'a Body,
    setting: Light,
    light: Vector3<f64>,
    radius_m: f64,
}

impl Shadows<'_> {
    /// The light's setting.
    pub fn setting(&self) -> &Light {
        &self.setting
    }

    /// A surface point (a landmark) that at least half the LED panel reaches.
    pub fn lit(&self, x: &Vector3<f64>) -> bool {
        self.body.lit_fraction(x, &self.light, self.radius_m) >= 0.5
    }
}

/// Landmarks in view from a pose, told apart by the light: what the characterization counts
/// per frame. In view is what the simulated detector could see (`simulator.max_incidence_deg`,
/// `edge_margin_px`); in shadow is less than half the LED panel reaching the landmark.
pub struct InView {
    body: Body,
    camera: Camera,
    rig: Rig,
    distance_m: f64,
    radius_m: f64,
    max_incidence_rad: f64,
    margin_px: f64,
}

impl InView {
    /// `body` casts the shadows: give it its relief (`Body::with_relief`).
    pub fn new(config: &Config, body: Body) -> Self {
        InView {
            body,
            camera: Camera::from_config(&config.camera),
            // Where the rig believes the light is, as for the truth it reports.
            rig: Rig::from_config(&config.stage.geometry),
            distance_m: config.light.distance_m,
            radius_m: config.simulator.render.relief.light_radius_m,
            max_incidence_rad: config.simulator.max_incidence_deg.to_radians(),
            margin_px: config.simulator.edge_margin_px,
        }
    }

    /// The shadows of `light` at a turntable angle; None when the light's setting is
    /// unknown (a recording from before it was kept).
    pub fn shadows(&self, light: &Light, turntable_rad: f64) -> Option<Shadows<'_>> {
        (light.arm_rad.is_finite() && light.elevation_rad.is_finite()).then(|| Shadows {
            body: &self.body,
            setting: *light,
            light: self.rig.light_position_body(light, self.distance_m, turntable_rad),
            radius_m: self.radius_m,
        })
    }

    /// (lit, shadowed) landmarks of `map` in view from `pose` under `light` at a turntable
    /// angle; (0, 0) when the light's setting is unknown.
    pub fn count(
        &self,
        map: &LandmarkMap,
        pose: &Pose,
        light: &Light,
        turntable_rad: f64,
    ) -> (u32, u32) {
        let Some(shadows) = self.shadows(light, turntable_rad) else { return (0, 0) };
        let (mut lit, mut shadowed) = (0, 0);
        for l in map.iter() {
            let (v, _) = visibility(
                &self.camera,
                &self.body.ellipsoid,
                pose,
                l,
                self.max_incidence_rad,
                self.margin_px,
            );
            if v == Visibility::Visible {
                match shadows.lit(&l.position) {
                    true => lit += 1,
                    false => shadowed += 1,
                }
            }
        }
        (lit, shadowed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phase_and_incidence_on_a_sphere_and_off_its_axes() {
        let e = Ellipsoid::new(Vector3::new(0.05, 0.05, 0.05));
        let cam = Vector3::new(0.5, 0.0, 0.0);
        // Light behind the camera: zero phase, zero incidence.
        let i = illumination(&e, &Vector3::new(2.0, 0.0, 0.0), &cam);
        assert!(i.phase_rad.abs() < 1e-12 && i.incidence_rad.abs() < 1e-12);
        // Light 90 deg around: the phase is 90 deg; the incidence at the sub-camera point
        // (0.05, 0, 0) toward (0, 0.5, 0) is atan2(0.5, -0.05) from the normal +x: past 90 deg.
        let i = illumination(&e, &Vector3::new(0.0, 0.5, 0.0), &cam);
        assert!((i.phase_rad - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!((i.incidence_rad - 0.5f64.atan2(-0.05)).abs() < 1e-12);
        // On a flattened body the sub-camera point's normal is the ellipsoid's, not the
        // radial direction: a camera above 45 deg latitude sees a steeper normal.
        let flat = Ellipsoid::new(Vector3::new(0.06, 0.06, 0.03));
        let cam = Vector3::new(0.4, 0.0, 0.4);
        let i = illumination(&flat, &(cam * 3.0), &cam);
        let sub = flat.point_toward(&cam);
        assert!(i.phase_rad.abs() < 1e-12);
        assert!((i.incidence_rad - flat.normal(&sub).angle(&(cam * 3.0 - sub))).abs() < 1e-12);
        assert!(i.incidence_rad > 0.2, "{}", i.incidence_rad);
    }

    #[test]
    fn markers_in_view_are_lit_from_behind_the_camera_and_dark_from_behind_the_body() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml");
        let config = Config::load(&path).unwrap();
        let body = Body::from_config(&config.body).unwrap();
        let map = LandmarkMap::from_body(&body);
        let rig = Rig::from_config(&config.stage.geometry);
        let pose = rig.camera_pose(rig.rail_for_standoff(0.3), 0.0);
        let light = |arm: f64| Light { level: 1.0, arm_rad: arm.to_radians(), elevation_rad: 0.0 };
        // The bare ellipsoid: only the terminator shadows.
        let bare = InView::new(&config, body.clone());
        let (lit, shadowed) = bare.count(&map, &pose, &light(0.0), 0.0);
        assert!(lit >= 20 && shadowed == 0, "{lit} lit, {shadowed} shadowed");
        assert_eq!(bare.count(&map, &pose, &light(180.0), 0.0), (0, lit));
        // With the relief and the light beside the camera, the level pads stay lit; a light
        // of unknown setting counts nothing.
        let relief = InView::new(&config, body.with_relief(&config.body, &config.simulator.render));
        assert_eq!(relief.count(&map, &pose, &light(0.0), 0.0), (lit, 0));
        assert_eq!(relief.count(&map, &pose, &light(f64::NAN), 0.0), (0, 0));
    }
}
