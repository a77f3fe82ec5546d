#![allow(clippy::unwrap_used, clippy::expect_used)]
use std::path::Path;
use std::time::Instant;
use testbed_core::body::{Body, MarkerBitmap};
use testbed_core::relief::Relief;
use testbed_core::Config;
use testbed_sim::scene;

fn main() {
    let mut config =
        Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml")).unwrap();
    let flat = std::env::var("FLAT").is_ok();
    let body = Body::from_config(&config.body).unwrap();
    let t = Instant::now();
    let relief = Relief::from_config(&config.body, &config.simulator.render, &body.pads).unwrap();
    println!("relief bake {:?} {:?}", t.elapsed(), relief.stats());
    let sc = scene::scene(&config, 0.3, 30f64.to_radians(), 1.0, 1, 1);
    let t = Instant::now();
    let _m = relief.shadow_map(&sc.light_body, 0.025);
    println!("shadow bake {:?}", t.elapsed());
    let bitmaps = (0..body.pads.len())
        .map(|i| MarkerBitmap { side: 6, cells: (0..36).map(|k| (k * 7 + i) % 3 == 0).collect() })
        .collect::<Vec<_>>();
    config.simulator.render.relief.enabled = !flat;
    let t = Instant::now();
    let mut r = scene::renderer(&config, &body, bitmaps).unwrap();
    println!("renderer new {:?}", t.elapsed());
    let mut px = vec![0u8; r.width() * r.height()];
    for frame in 0..6 {
        let sc = scene::scene(&config, 0.3, 30f64.to_radians(), 1.0, 1, frame);
        let t = Instant::now();
        r.render(&sc, &mut px).unwrap();
        println!("frame {frame} {:?}", t.elapsed());
    }
}
