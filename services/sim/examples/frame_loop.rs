//! The render bench's scene (0.3 m, turntable 30 deg, the shipped body and light) rendered
//! frame after frame, without criterion's sampling: the milliseconds a frame, to pair two
//! builds of the renderer run in turn (BENCHMARKS.md, "Renderer").
//!
//! `cargo run --release -p testbed-sim --example frame_loop -- [RAYS_PER_SIDE] [FRAMES]`

// An example states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use testbed_config::Config;
use testbed_scene::body::{Body, MarkerBitmap};
use testbed_sim::scene;

fn main() {
    let arg =
        |i: usize, default: u64| std::env::args().nth(i).map_or(default, |s| s.parse().unwrap());
    let (rays, frames) = (arg(1, 1) as u32, arg(2, 10));
    let mut config =
        Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml")).unwrap();
    config.simulator.render.supersample = rays;
    let body = Body::from_config(&config.body).unwrap();
    let bitmaps = (0..body.pads.len())
        .map(|i| MarkerBitmap { side: 6, cells: (0..36).map(|k| (k * 7 + i) % 3 == 0).collect() })
        .collect();
    let mut renderer = scene::renderer(&config, &body, bitmaps).unwrap();
    let mut pixels = vec![0u8; renderer.width() * renderer.height()];
    let light = config.run.first_light();
    let at = |frame| scene::scene(&config, 0.3, 30f64.to_radians(), &light, 1, frame);
    // The first frame bakes the shadow map, as a station's first does: not timed.
    renderer.render(&at(0), &mut pixels).unwrap();
    let start = std::time::Instant::now();
    for frame in 1..=frames {
        renderer.render(&at(frame), &mut pixels).unwrap();
    }
    println!("{:.2} ms per frame", start.elapsed().as_secs_f64() * 1e3 / frames as f64);
}
