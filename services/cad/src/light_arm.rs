//! The light arm: a post beside and behind the body, outside the view, a beam from it to a hub
//! above the body on the table's axis (an azimuth protractor), a boom that turns on the hub to
//! the sweep's arm azimuths, and a drop rod down the boom to the LED panel, tilted on an
//! elevation quadrant to face the body's centre from `light.distance_m`. The members are 10 mm
//! rods cut to the lengths `testbed cad` prints; the hub's protractor and the quadrant are
//! printed.
//!
//! Where every member goes is computed from config (the light's distance, the sweep's azimuths
//! and elevations, the camera and the stations), and [`sightings`] checks that no point of any
//! member, nor the panel, falls in the image at any station under any of the sweep's light
//! settings. The arm stands on the rig, not on the table: turning the body moves nothing of it.

use std::f64::consts::TAU;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector2, Vector3};
use testbed_config::Config;
use testbed_scene::camera::Camera;
use testbed_scene::rig::Rig;

use crate::solid::{circle, rect, Part, Solid};

/// The members' radius (m): 10 mm rods.
pub const ROD_RADIUS_M: f64 = 0.005;
/// Where the post stands in the rig frame (m): behind the body, on the side away from the
/// lights (they sit at positive azimuths).
const POST_XY_M: [f64; 2] = [-0.30, -0.75];
/// How far below the body's centre the post stands on the rig's base (m).
const FLOOR_M: f64 = 0.30;
/// Pixels of margin around the image a member must keep out of.
const MARGIN_PX: f64 = 20.0;

/// A straight member of the arm: from `a` to `b` in the rig frame (m).
#[derive(Debug, Clone, PartialEq)]
pub struct Member {
    pub name: String,
    pub a: Vector3<f64>,
    pub b: Vector3<f64>,
    pub radius: f64,
}

/// One light setting of the sweep (deg).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setting {
    pub arm_deg: f64,
    pub elevation_deg: f64,
}

fn settings(config: &Config) -> Vec<Setting> {
    let r = &config.run;
    r.light_arm_deg
        .iter()
        .flat_map(|&arm_deg| {
            r.light_elevation_deg.iter().map(move |&e| Setting { arm_deg, elevation_deg: e })
        })
        .collect()
}

/// The LED panel's centre for a setting, in the rig frame (m), as the renderer places it.
pub fn panel(config: &Config, s: Setting) -> Vector3<f64> {
    let (a, e) = (s.arm_deg.to_radians(), s.elevation_deg.to_radians());
    config.light.distance_m * Vector3::new(e.cos() * a.cos(), e.cos() * a.sin(), e.sin())
}

/// The arm's members for one setting, with the hub at `hub_m` above the body's centre.
pub fn members(config: &Config, s: Setting, hub_m: f64) -> Vec<Member> {
    let led = panel(config, s);
    let hub = Vector3::new(0.0, 0.0, hub_m);
    let over = Vector3::new(led.x, led.y, hub_m);
    let post_top = Vector3::new(POST_XY_M[0], POST_XY_M[1], hub_m);
    let m = |name: &str, a, b| Member { name: name.into(), a, b, radius: ROD_RADIUS_M };
    vec![
        m("post", Vector3::new(POST_XY_M[0], POST_XY_M[1], -FLOOR_M), post_top),
        m("beam", post_top, hub),
        m("boom", hub, over),
        m("drop rod", over, led),
    ]
}

/// Where a point, a member's or the panel's, shows in the image at a station.
#[derive(Debug, Clone, PartialEq)]
pub struct Sighting {
    pub what: String,
    pub station_m: f64,
    pub setting: Setting,
    pub pixel: Vector2<f64>,
}

/// Points on a member's surface every 5 mm along it, eight around.
fn samples(m: &Member) -> Vec<Vector3<f64>> {
    let axis = m.b - m.a;
    let n = ((axis.norm() / 0.005).ceil() as usize).max(1);
    let d = axis.normalize();
    let seed = if d.z.abs() < 0.9 { Vector3::z() } else { Vector3::x() };
    let (u, v) = (d.cross(&seed).normalize(), d.cross(&d.cross(&seed)).normalize());
    (0..=n)
        .flat_map(|i| {
            let c = m.a + axis * (i as f64 / n as f64);
            (0..8).map(move |k| {
                let t = TAU * k as f64 / 8.0;
                c + m.radius * (t.cos() * u + t.sin() * v)
            })
        })
        .collect()
}

/// Every point of the arm (and of the panel, `light_radius_m` across) that the camera sees at
/// any station of `config`'s sweep under any of its light settings, with the hub at `hub_m`.
pub fn sightings(config: &Config, hub_m: f64) -> Vec<Sighting> {
    let camera = Camera::from_config(&config.camera);
    let rig = Rig::from_config(&config.stage.geometry);
    // Beyond this slope from the optical axis a polynomial lens model folds points back in.
    let tan_edge = 1.2 * (config.camera.width_px as f64 / 2.0) / config.camera.fx_px;
    let mut out = Vec::new();
    for s in settings(config) {
        let led = panel(config, s);
        let toward = -led.normalize();
        let seed = if toward.z.abs() < 0.9 { Vector3::z() } else { Vector3::x() };
        let (u, v) =
            (toward.cross(&seed).normalize(), toward.cross(&toward.cross(&seed)).normalize());
        let r = config.simulator.render.relief.light_radius_m;
        let panel_points: Vec<Vector3<f64>> = std::iter::once(led)
            .chain((0..16).map(|k| {
                let t = TAU * k as f64 / 16.0;
                led + r * (t.cos() * u + t.sin() * v)
            }))
            .collect();
        let things: Vec<(String, Vec<Vector3<f64>>)> = members(config, s, hub_m)
            .iter()
            .map(|m| (m.name.clone(), samples(m)))
            .chain([("LED panel".to_string(), panel_points)])
            .collect();
        for &station in &config.run.stations_m {
            // The arm stands in the rig frame, which is the body frame at turntable 0.
            let pose = rig.camera_pose(rig.rail_for_standoff(station), 0.0);
            for (what, points) in &things {
                for p in points {
                    let x = pose.to_camera(p);
                    if x.z <= 0.0 || (x.x / x.z).abs() > tan_edge || (x.y / x.z).abs() > tan_edge {
                        continue;
                    }
                    if let Some(px) =
                        camera.project(&x).filter(|px| camera.in_image(px, -MARGIN_PX))
                    {
                        out.push(Sighting {
                            what: what.clone(),
                            station_m: station,
                            setting: s,
                            pixel: px,
                        });
                        break;
                    }
                }
            }
        }
    }
    out
}

/// The lowest hub height (m, in 10 mm steps) at which nothing of the arm is in view; `None`
/// if no height up to a metre clears it (a setting puts the panel itself in view).
pub fn hub_height(config: &Config) -> Option<f64> {
    (10..=100).map(|k| k as f64 * 0.01).find(|&h| sightings(config, h).is_empty())
}

/// The printed parts: the hub's azimuth protractor (a tick every 5 deg, long every 10, longer
/// at each of the sweep's azimuths, toward +x at 0) and the panel's elevation quadrant (a tick
/// every 5 deg, longer at the sweep's elevations).
pub fn parts(config: &Config) -> Vec<Part> {
    let ticks = |marked: &[f64], radius: f64, up_to: f64, place: &dyn Fn(f64) -> Isometry3<f64>| {
        (0..)
            .map(|k| k as f64 * 5.0)
            .take_while(|a| *a < up_to)
            .map(|a| {
                let long = marked.iter().any(|m| (m.rem_euclid(360.0) - a).abs() < 1e-9);
                let len = if long {
                    8.0
                } else if (a % 10.0).abs() < 1e-9 {
                    5.0
                } else {
                    3.0
                };
                let r = place(a);
                Solid::prism(rect([radius - len / 2.0, 0.0], len, 0.8), vec![], 0.6, r)
            })
            .collect::<Vec<_>>()
    };
    let hub_r = 45.0;
    let mut hub = vec![Solid::prism(
        circle([0.0, 0.0], hub_r, 180),
        vec![circle([0.0, 0.0], 5.2, 48)],
        4.0,
        Isometry3::identity(),
    )];
    hub.extend(ticks(&config.run.light_arm_deg, hub_r - 1.0, 360.0, &|a| {
        Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 4.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), a.to_radians()),
        )
    }));
    let quad_r = 40.0;
    let quarter: Vec<[f64; 2]> = std::iter::once([0.0, 0.0])
        .chain((0..=45).map(|k| {
            let a = (k as f64 * 2.0).to_radians();
            [quad_r * a.cos(), quad_r * a.sin()]
        }))
        .collect();
    let mut quadrant =
        vec![Solid::prism(quarter, vec![circle([6.0, 6.0], 2.6, 32)], 4.0, Isometry3::identity())];
    quadrant.extend(ticks(&config.run.light_elevation_deg, quad_r - 1.0, 90.1, &|a| {
        Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 4.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), a.to_radians()),
        )
    }));
    let arms =
        config.run.light_arm_deg.iter().map(|a| format!("{a}")).collect::<Vec<_>>().join(", ");
    let els = config
        .run
        .light_elevation_deg
        .iter()
        .map(|a| format!("{a}"))
        .collect::<Vec<_>>()
        .join(", ");
    vec![
        Part {
            name: "hub",
            about: format!("The light arm's hub: an azimuth protractor of {hub_r} mm on the 10 mm bolt of the table's axis, 0 deg along the rail toward the camera, long ticks at the sweep's azimuths ({arms} deg)."),
            solids: hub,
        },
        Part {
            name: "quadrant",
            about: format!("The LED panel's elevation quadrant on the drop rod's foot: the panel faces the body at the elevation the ticks mark (long at {els} deg)."),
            solids: quadrant,
        },
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> Config {
        Config::load(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config.yaml"
        )))
        .unwrap()
    }

    /// The check can fail: a light straight along the rail is in view, and so is a hub low
    /// enough to be seen over the body from the far station.
    #[test]
    fn a_light_or_a_hub_in_view_is_seen() {
        let mut c = config();
        let h = hub_height(&c).expect("the shipped arm clears the view");
        assert!(sightings(&c, h).is_empty());
        let low = sightings(&c, 0.1);
        assert!(low.iter().any(|s| s.what == "boom" || s.what == "beam"), "{low:?}");
        c.run.light_arm_deg = vec![0.0];
        c.run.light_elevation_deg = vec![5.0];
        assert!(sightings(&c, h).iter().any(|s| s.what == "LED panel"));
    }
}
