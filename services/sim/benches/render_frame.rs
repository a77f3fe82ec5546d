//! One 1536 x 864 frame of the default scene (0.35 m, turntable 30 deg), without and with
//! 4 x 4 supersampling.

// A benchmark states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use criterion::{criterion_group, criterion_main, Criterion};
use testbed_core::body::{Body, MarkerBitmap};
use testbed_core::Config;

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
    group.sample_size(20);
    for ss in [1u32, 4] {
        let mut cfg = config.clone();
        cfg.simulator.render.supersample = ss;
        let mut r = scene::renderer(&cfg, &body, bitmaps()).unwrap();
        let mut px = vec![0u8; r.width() * r.height()];
        let mut frame = 0;
        group.bench_function(format!("supersample_{ss}"), |b| {
            b.iter(|| {
                frame += 1;
                let sc = scene::scene(&cfg, 0.3, 30f64.to_radians(), 1.0, 1, frame);
                r.render(&sc, &mut px).unwrap();
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
