//! The renderer's physics and bookkeeping: the cosine law, determinism, buffer checks.
//! (Geometry against the detector is in services/vision/tests/render_consistency.rs.)

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use testbed_config::Config;
use testbed_config::Light;
use testbed_scene::body::{Body, MarkerBitmap};
use testbed_scene::camera::Camera;
use testbed_scene::rig::Rig;
use testbed_sim::render::{RenderError, Renderer};
use testbed_sim::scene;

fn config() -> Config {
    Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml")).unwrap()
}

/// Stand-in bitmaps (a checker): the renderer does not care which code a pad carries.
fn bitmaps(n: usize) -> Vec<MarkerBitmap> {
    (0..n)
        .map(|i| MarkerBitmap { side: 6, cells: (0..36).map(|k| (k + i) % 3 == 0).collect() })
        .collect()
}

/// The body with its relief, baked once for the file when the relief is the shipped one (most
/// tests vary the light, the camera or the supersampling, never the relief; a bake is most of
/// a second).
fn body(of: &Config) -> Body {
    static SHIPPED: std::sync::OnceLock<(Config, Body)> = std::sync::OnceLock::new();
    let (shipped, body) = SHIPPED.get_or_init(|| {
        let c = config();
        let body = Body::from_config(&c.body).unwrap().with_relief(&c.body, &c.simulator.render);
        (c, body)
    });
    let relief = |c: &Config| {
        let r = &c.simulator.render;
        (
            c.body.clone(),
            r.relief.clone(),
            r.texture_px,
            r.surface_seed,
            r.crater_count,
            r.boulder_count,
        )
    };
    if relief(of) == relief(shipped) {
        body.clone()
    } else {
        Body::from_config(&of.body).unwrap().with_relief(&of.body, &of.simulator.render)
    }
}

fn render(config: &Config, rail: f64, tt_deg: f64, seed: u64) -> Vec<u8> {
    let body = body(config);
    let mut r = scene::renderer(config, &body, bitmaps(body.pads.len())).unwrap();
    let sc = scene::scene(config, rail, tt_deg.to_radians(), &config.run.first_light(), seed, 0);
    let mut px = vec![0u8; r.width() * r.height()];
    r.render(&sc, &mut px).unwrap();
    px
}

#[test]
fn lit_surface_brightness_follows_the_cosine_law() {
    let mut c = config();
    c.simulator.render.ambient = 0.0;
    c.simulator.render.read_noise_dn = 0.0;
    c.simulator.render.full_well_e = 1e12; // no shot noise: this tests shading alone
    c.simulator.render.exposure_dn = 150.0; // no pixel of the patch may saturate
    c.run.light_elevation_deg = vec![0.0];
    let rig = Rig::from_config(&c.stage.geometry);
    let rail = rig.rail_for_standoff(0.4);
    let pose = rig.camera_pose(rail, 0.0);
    let camera = Camera::from_config(&c.camera);
    // The sub-camera point of the body, where the normal is +x (toward the camera): a 9 x 9
    // patch around its pixel. The same pixels for every light angle, so albedo cancels.
    let x = nalgebra::Vector3::new(c.body.semi_axes_m[0], 0.0, 0.0);
    let p = camera.project(&pose.to_camera(&x)).unwrap();
    let patch: Vec<usize> = (-4..=4)
        .flat_map(|dy| (-4..=4).map(move |dx| (dx, dy)))
        .map(|(dx, dy)| {
            (p.y.round() as i64 + dy) as usize * camera.width as usize
                + (p.x.round() as i64 + dx) as usize
        })
        .collect();
    let mean = |img: &[u8]| patch.iter().map(|&i| img[i] as f64).sum::<f64>() / patch.len() as f64;
    let expected = |deg: f64| {
        let l = Light { arm_rad: f64::to_radians(deg), ..c.run.first_light() };
        let to_light = rig.light_position_body(&l, c.light.distance_m, 0.0) - x;
        nalgebra::Vector3::x().dot(&to_light.normalize())
            * (c.light.distance_m / to_light.norm()).powi(2)
    };
    let mut c0 = c.clone();
    c0.run.light_arm_deg = vec![0.0];
    let img0 = render(&c0, rail, 0.0, 1);
    let i0 = mean(&img0);
    assert!(
        i0 > 40.0 && patch.iter().all(|&i| img0[i] < 255),
        "the patch must be lit and not saturated: {i0}"
    );
    for deg in [20.0, 40.0, 60.0, 75.0] {
        let mut ci = c.clone();
        ci.run.light_arm_deg = vec![deg];
        let ratio = mean(&render(&ci, rail, 0.0, 1)) / i0;
        let want = expected(deg) / expected(0.0);
        assert!(
            (ratio - want).abs() < 0.02,
            "{deg} deg: brightness ratio {ratio:.4}, cosine law {want:.4}"
        );
    }
    // Past the terminator only the (zero) ambient remains.
    let mut cb = c.clone();
    cb.run.light_arm_deg = vec![120.0];
    assert!(mean(&render(&cb, rail, 0.0, 1)) < 1.0);
}

#[test]
fn same_seed_same_bytes_different_seed_different_noise() {
    let c = config();
    let a = render(&c, 0.25, 30.0, 7);
    let b = render(&c, 0.25, 30.0, 7);
    let d = render(&c, 0.25, 30.0, 8);
    assert!(a == b, "a frame must be a pure function of scene and seed");
    let differing = a.iter().zip(&d).filter(|(x, y)| x != y).count();
    assert!(
        differing > a.len() / 4,
        "different seeds must give different noise ({differing} pixels differ)"
    );
    // Only noise differs: the mean absolute difference is of the order of the read noise.
    let mad =
        a.iter().zip(&d).map(|(x, y)| (*x as f64 - *y as f64).abs()).sum::<f64>() / a.len() as f64;
    assert!(mad < 3.0, "{mad}");
}

#[test]
fn wrong_buffer_size_and_marker_count_are_errors() {
    let c = config();
    let body = Body::from_config(&c.body).unwrap();
    assert!(matches!(
        scene::renderer(&c, &body, bitmaps(3)),
        Err(RenderError::Markers { got: 3, want: 35 })
    ));
    let mut r: Renderer = scene::renderer(&c, &body, bitmaps(body.pads.len())).unwrap();
    let sc = scene::scene(&c, 0.25, 0.0, &c.run.first_light(), 1, 0);
    let mut small = vec![0u8; 100];
    assert!(matches!(r.render(&sc, &mut small), Err(RenderError::Buffer { got: 100, .. })));
}

#[test]
fn defocus_blurs_and_the_post_appears_only_when_asked() {
    let mut c = config();
    c.simulator.render.read_noise_dn = 0.0;
    c.simulator.render.full_well_e = 1e12;
    let sharp = render(&c, 0.35, 0.0, 1);
    c.simulator.render.defocus_sigma_px = 2.0;
    let blurred = render(&c, 0.35, 0.0, 1);
    // Blur lowers the gradient energy of the image.
    let energy =
        |img: &[u8]| img.windows(2).map(|w| (w[1] as f64 - w[0] as f64).powi(2)).sum::<f64>();
    assert!(energy(&blurred) < 0.5 * energy(&sharp));
    c.simulator.render.defocus_sigma_px = 0.0;
    c.simulator.render.post_in_view = true;
    let with_post = render(&c, 0.35, 0.0, 1);
    let changed = with_post.iter().zip(&sharp).filter(|(a, b)| a != b).count();
    assert!(changed > 1000, "the post must show in frame ({changed} pixels changed)");
}

/// The relief's shadows move with the light. At 12 deg elevation, with the
/// arm at 20 and at 80 deg, the share of the body facing both lights that is in shadow under
/// one and lit under the other.
#[test]
fn grazing_light_from_two_azimuths_casts_different_shadows() {
    let c = config();
    assert!(c.simulator.render.relief.enabled, "the shipped body has relief");
    let body = Body::from_config(&c.body).unwrap();
    let relief =
        testbed_scene::relief::Relief::from_config(&c.body, &c.simulator.render, &body.pads)
            .unwrap();
    let rig = Rig::from_config(&c.stage.geometry);
    let pose = rig.camera_pose(rig.rail_for_standoff(0.35), 0.0);
    let camera = Camera::from_config(&c.camera);
    let lights: Vec<_> = [20.0, 80.0]
        .map(|arm| {
            let light = Light {
                level: 1.0,
                arm_rad: f64::to_radians(arm),
                elevation_rad: 12f64.to_radians(),
            };
            let at = rig.light_position_body(&light, c.light.distance_m, 0.0);
            (at, relief.shadow_map(&at, c.simulator.render.relief.light_radius_m))
        })
        .into();
    let r_cb = pose.q.to_rotation_matrix().into_inner().transpose();
    let (mut facing, mut moved) = (0usize, 0usize);
    for v in (0..camera.height).step_by(2) {
        for u in (0..camera.width).step_by(2) {
            let Some(ray) = camera.ray(&nalgebra::Vector2::new(u as f64, v as f64)) else {
                continue;
            };
            let d = r_cb * ray;
            let Some(t) = relief.intersect(&pose.p, &d, None) else { continue };
            let x = pose.p + t * d;
            let l = relief.locate(&x);
            let n = relief.normal(&x, &l);
            if lights.iter().any(|(at, _)| n.dot(&(at - x)) <= 0.0) {
                continue;
            }
            facing += 1;
            let [a, b] = [&lights[0].1, &lights[1].1].map(|m| m.at(&l));
            if (a - b).abs() > 0.5 {
                moved += 1;
            }
        }
    }
    let share = moved as f64 / facing as f64;
    println!("{moved} of {facing} sampled pixels facing both lights change shadow: {share:.3}");
    assert!(facing > 10_000, "{facing}");
    assert!(share >= 0.03, "{share}");
}

/// Supersampling only where the centre rays say it matters gives the frame of supersampling
/// everywhere: over stand-offs, turntable angles and a grazing light, seen through the same
/// noise, the frames differ by more than a DN at a few pixels in ten thousand of the body.
#[test]
fn adaptive_supersampling_is_the_full_supersampling() {
    let shipped = config();
    assert!(shipped.simulator.render.supersample_contrast_dn > 0.0);
    let mut grazing = shipped.clone();
    (grazing.run.light_arm_deg, grazing.run.light_elevation_deg) = (vec![80.0], vec![12.0]);
    for (adaptive, rail, tt) in [
        (&shipped, 0.0, 0.0),
        (&shipped, 0.3, 30.0),
        (&shipped, 0.45, 220.0),
        (&grazing, 0.3, 120.0),
    ] {
        let mut full = adaptive.clone();
        full.simulator.render.supersample_contrast_dn = 0.0;
        let (a, b) = (render(adaptive, rail, tt, 7), render(&full, rail, tt, 7));
        // The body: pixels brighter than the backdrop in either.
        let body = a.iter().zip(&b).filter(|(x, y)| x.max(y) > &&3).count();
        let off = a.iter().zip(&b).filter(|(x, y)| x.abs_diff(**y) > 1).count();
        let bias = a.iter().zip(&b).map(|(x, y)| *x as f64 - *y as f64).sum::<f64>() / body as f64;
        println!("rail {rail} m, turntable {tt} deg: {off} of {body} body pixels off by more than 1 DN, mean {bias:+.4} DN");
        assert!(body > 10_000, "{body}");
        assert!((off as f64) < 1e-3 * body as f64, "{off} of {body}");
        assert!(bias.abs() < 0.01, "{bias}");
    }
}
