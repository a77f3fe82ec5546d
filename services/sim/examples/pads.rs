use std::path::Path;
fn main() {
    let config = testbed_core::Config::load(Path::new("config.yaml")).unwrap();
    let body = testbed_core::body::Body::from_config(&config.body).unwrap();
    let mut n = 0;
    for p in &body.pads { if p.normal.x > 0.26 { n += 1; } println!("{:6.2} {:6.2} {:6.2}", p.normal.x, p.normal.y, p.normal.z); }
    println!("facing +x: {n}");
}
