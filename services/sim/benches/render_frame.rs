//! One 1536 x 864 frame of the default scene (0.35 m, turntable 30 deg) at one ray per pixel
//! and at the default 3 x 3 (where it changes the pixel, as shipped, and everywhere), with the
//! relief (the shipped body) and without it (painted features on the bare ellipsoid), and the
//! shadow map the relief bakes per light position.

// A benchmark states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use criterion::{criterion_group, criterion_main, Criterion};
use testbed_config::Config;
use testbed_scene::body::{Body, MarkerBitmap};
use testbed_scene::relief::Relief;

use testbed_sim::scene;

fn bench(c: &mut Criterion) {
    let config =
        Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml")).unwrap();
    let body = Body::from_config(&config.body).unwrap();
    let bitmaps = || {
        (0..body.pads.len())
            .map(|i| MarkerBitmap {
                side: 6,
                cells: (0..36).map(|k| (k * 7 + i) % 3 == 0).collect(),
            })
            .collect::<Vec<_>>()
    };
    let mut group = c.benchmark_group("render_1536x864");
    group.sample_size(10);
    let adaptive = config.simulator.render.supersample_contrast_dn;
    // (relief, rays per pixel side, supersampling everywhere rather than where it matters)
    let cases = [
        (true, 1u32, false),
        (true, 3, false),
        (true, 3, true),
        (false, 1, false),
        (false, 3, false),
    ];
    for (relief, ss, everywhere) in cases {
        let mut cfg = config.clone();
        cfg.simulator.render.supersample = ss;
        cfg.simulator.render.supersample_contrast_dn = if everywhere { 0.0 } else { adaptive };
        cfg.simulator.render.relief.enabled = relief;
        let mut r = scene::renderer(&cfg, &body, bitmaps()).unwrap();
        let mut px = vec![0u8; r.width() * r.height()];
        let mut frame = 0;
        let name = if relief { "relief" } else { "bare" };
        let everywhere = if everywhere { "_everywhere" } else { "" };
        group.bench_function(format!("{name}_supersample_{ss}{everywhere}"), |b| {
            b.iter(|| {
                // Frames of one station: the shadow map is baked once, as at a station.
                frame += 1;
                let sc =
                    scene::scene(&cfg, 0.3, 30f64.to_radians(), &cfg.run.first_light(), 1, frame);
                r.render(&sc, &mut px).unwrap();
            })
        });
    }
    let relief = Relief::from_config(&config.body, &config.simulator.render, &body.pads).unwrap();
    let light =
        scene::scene(&config, 0.3, 30f64.to_radians(), &config.run.first_light(), 1, 0).light_body;
    group.bench_function("relief_shadow_map", |b| {
        b.iter(|| relief.shadow_map(&light, config.simulator.render.relief.light_radius_m))
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
