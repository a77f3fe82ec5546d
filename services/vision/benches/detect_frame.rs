//! ArUco detection on one rendered 1536 x 864 frame (0.35 m, turntable 30 deg), through a Mat
//! borrowed over the frame's bytes (what the detect daemon does with the shared-memory sample)
//! against a Mat copied from them (what a copying pipeline would do per frame).

// A benchmark states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use criterion::{criterion_group, criterion_main, Criterion};
use opencv::core::{Mat, MatTraitConst};
use testbed_config::Config;
use testbed_scene::body::Body;

use testbed_sim::scene;
use testbed_vision::aruco::ArucoDetector;
use testbed_vision::frame::borrow_mono8;
use testbed_vision::markers::marker_bitmaps;

fn bench(c: &mut Criterion) {
    let config =
        Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml")).unwrap();
    let body = Body::from_config(&config.body).unwrap();
    let mut r = scene::renderer(
        &config,
        &body,
        marker_bitmaps(config.body.marker_dictionary, body.pads.len()).unwrap(),
    )
    .unwrap();
    let (w, h) = (r.width(), r.height());
    let mut px = vec![0u8; w * h];
    r.render(
        &scene::scene(&config, 0.3, 30f64.to_radians(), &config.run.first_light(), 1, 0),
        &mut px,
    )
    .unwrap();
    let mut detector = ArucoDetector::new(config.body.marker_dictionary, &config.detector).unwrap();
    let mut found = Vec::new();
    detector.detect(&borrow_mono8(&px, w, h).unwrap(), &mut found).unwrap();
    assert!(found.len() >= 5, "the bench frame shows {} markers", found.len());
    println!("{} markers in the bench frame", found.len());

    let mut group = c.benchmark_group("aruco_1536x864");
    group.sample_size(20);
    group.bench_function("borrowed_mat", |b| {
        b.iter(|| {
            let mat = borrow_mono8(&px, w, h).unwrap();
            detector.detect(&mat, &mut found).unwrap();
        })
    });
    group.bench_function("copied_mat", |b| {
        b.iter(|| {
            let mat: Mat = borrow_mono8(&px, w, h).unwrap().try_clone().unwrap();
            detector.detect(&mat, &mut found).unwrap();
        })
    });
    // The copy alone, for scale.
    group.bench_function("copy_only", |b| {
        b.iter(|| borrow_mono8(&px, w, h).unwrap().try_clone().unwrap())
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
