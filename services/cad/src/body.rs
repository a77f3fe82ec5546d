//! The body and its prints, generated from config, so the printed body, the marker sheet, the
//! landmark map and the renderer cannot disagree (`testbed cad` writes them).
//!
//! - [`surface`]: the body's surface in millimetres as one closed shell: the relief of
//!   `simulator.render.relief` (craters and boulders, the renderer's own height field) when the
//!   body carries it, else the bare ellipsoid.
//! - [`scad`]: OpenSCAD source, that surface united with one boss per marker pad. A boss is
//!   the pad's square extruded from the pad plane into the body (past the ellipsoid's sag
//!   under the square), so its top face is exactly the flat pad of the landmark map, with a
//!   V-notch in the middle of the edge above the marker's top (its image's first row): glue
//!   the marker with the triangle the sheet prints above it at the notch, and its corner 0 is
//!   the map's. The relief is imported from `surface.stl` (OpenSCAD has no height field on a
//!   sphere).
//! - [`mesh`]: the surface and each boss as closed shells, overlapping, for STL (slicers merge
//!   overlapping shells; OpenSCAD renders the true union).
//! - [`marker_sheet`]: the markers at true scale on A4 pages (SVG), white quiet zone, id, cut
//!   marks at each pad's corners and the notch's triangle above each marker's top edge. Print
//!   at 100% and check the 50 mm scale bar.

use std::fmt::Write as _;

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use testbed_config::Config;
use testbed_scene::body::{Body, MarkerBitmap};
use testbed_scene::pads::Pad;

use crate::solid::{Solid, P2};

/// Facets of the bare ellipsoid: rings of latitude and meridians.
const RINGS: usize = 90;
const MERIDIANS: usize = 180;
/// The relief's shell has a meridian for every `RELIEF_TEXELS_PER_MERIDIAN` texels of its
/// height map: 1024 at the shipped 2048, 0.5 mm apart on the largest semi-axis (80 mm), about
/// a print's nozzle. The craters (1.5 to 24 mm across) print; the smallest boulders (0.6 mm)
/// are a vertex or two.
const RELIEF_TEXELS_PER_MERIDIAN: usize = 2;

/// The surface's file, which `body.scad` imports when the body has relief.
pub const SURFACE_STL: &str = "surface.stl";
/// How far each boss reaches into the body beyond the ellipsoid's sag under it (mm).
const BOSS_OVERLAP_MM: f64 = 1.0;

/// Depth (m) from the pad plane to the ellipsoid, along -normal, at the pad's corners (on a
/// quadric the sag under a square peaks at a corner).
fn sag(body: &Body, pad: &Pad) -> f64 {
    let h = pad.pad_side / 2.0;
    let a = body.ellipsoid.semi_axes;
    [(-h, -h), (h, -h), (h, h), (-h, h)]
        .iter()
        .map(|(du, dv)| {
            let c = pad.center + *du * pad.u + *dv * pad.v;
            // |(c - t n) / a|^2 = 1, the nearer root with t > 0.
            let (cs, ns) = (c.component_div(&a), pad.normal.component_div(&a));
            let (qa, qb, qc) = (ns.dot(&ns), -2.0 * cs.dot(&ns), cs.dot(&cs) - 1.0);
            (-qb - (qb * qb - 4.0 * qa * qc).max(0.0).sqrt()) / (2.0 * qa)
        })
        .fold(0.0, f64::max)
}

fn boss_depth_mm(body: &Body, pad: &Pad) -> f64 {
    sag(body, pad) * 1e3 + BOSS_OVERLAP_MM
}

/// The orientation notch: its depth into the pad and its width at the edge, as fractions of
/// the quiet zone (so it never reaches the black square).
const NOTCH_DEPTH: f64 = 0.5;
const NOTCH_WIDTH: f64 = 1.0;

/// A pad's outline in its boss frame (x along the marker's image rows downward `v`, y along
/// `u`), counter-clockwise, with the V-notch in the edge above the marker's top row (x = -h).
fn boss_outline(pad: &Pad, quiet_mm: f64) -> Vec<P2> {
    let h = pad.pad_side * 1e3 / 2.0;
    let (d, w) = (NOTCH_DEPTH * quiet_mm, NOTCH_WIDTH * quiet_mm / 2.0);
    vec![[-h, -h], [h, -h], [h, h], [-h, h], [-h, w], [-h + d, 0.0], [-h, -w]]
}

/// Each pad's boss: its outline extruded from `depth` inside the body up to the pad plane.
/// The frame (v, u, n) is proper (u x v is -n: the marker's image axes seen from outside).
pub fn bosses(config: &Config, body: &Body) -> Vec<Solid> {
    let quiet = quiet_zone_mm(config, body);
    body.pads
        .iter()
        .map(|pad| {
            let d = boss_depth_mm(body, pad);
            let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[
                pad.v, pad.u, pad.normal,
            ]));
            let place = Isometry3::from_parts(
                Translation3::from(pad.center * 1e3 - d * pad.normal),
                UnitQuaternion::from_rotation_matrix(&r),
            );
            Solid::prism(boss_outline(pad, quiet), vec![], d, place)
        })
        .collect()
}

/// The quiet zone's width (mm): the pad's margin around the black square.
fn quiet_zone_mm(config: &Config, body: &Body) -> f64 {
    let pad = body.pads.first().map_or(0.0, |p| p.pad_side);
    (pad - config.body.marker_size_m) * 1e3 / 2.0
}

pub fn scad(config: &Config, body: &Body) -> String {
    let a = body.ellipsoid.semi_axes * 1e3;
    let mut s = String::new();
    let _ = writeln!(s, "// Generated by `testbed cad` from config.yaml: do not edit; change the config and regenerate.");
    let _ = writeln!(s, "// Ellipsoid semi-axes {:.3} x {:.3} x {:.3} mm; {} pads of {:.3} mm for {} markers of {:.3} mm.", a.x, a.y, a.z, body.pads.len(), body.pads.first().map_or(0.0, |p| p.pad_side * 1e3), config.body.marker_dictionary, config.body.marker_size_m * 1e3);
    let _ = writeln!(
        s,
        "// Units: mm. Body frame: z is the turntable axis. Print in matte filament.\n"
    );
    if body.relief.is_some() {
        let (rings, meridians) = facets(body);
        let _ = writeln!(
            s,
            "union() {{\n    // The ellipsoid with its craters and boulders (simulator.render.relief, seed {}), {rings} x {meridians} facets: written beside this file.\n    import(\"{SURFACE_STL}\", convexity = 10);",
            config.simulator.render.surface_seed
        );
    } else {
        let _ = writeln!(
            s,
            "union() {{\n    scale([{:.4}, {:.4}, {:.4}]) sphere(r = 1, $fn = {MERIDIANS});",
            a.x, a.y, a.z
        );
    }
    for (pad, boss) in body.pads.iter().zip(bosses(config, body)) {
        let _ = writeln!(
            s,
            "    // marker {} (landmarks {}..{}); the notch is above its top row",
            pad.marker_id,
            pad.marker_id * 4,
            pad.marker_id * 4 + 3
        );
        let mut one = String::new();
        boss.scad(&mut one);
        s.push_str(&one);
    }
    s.push_str("}\n");
    s
}

fn tri(a: Vector3<f64>, b: Vector3<f64>, c: Vector3<f64>) -> stl_io::Triangle {
    let n = (b - a).cross(&(c - a)).normalize();
    let v = |p: Vector3<f64>| stl_io::Vertex::new([p.x as f32, p.y as f32, p.z as f32]);
    stl_io::Triangle {
        normal: stl_io::Normal::new([n.x as f32, n.y as f32, n.z as f32]),
        vertices: [v(a), v(b), v(c)],
    }
}

/// Rings of latitude and meridians of the surface's shell.
fn facets(body: &Body) -> (usize, usize) {
    match &body.relief {
        Some(r) => {
            let meridians = r.width() / RELIEF_TEXELS_PER_MERIDIAN;
            (meridians / 2, meridians)
        }
        None => (RINGS, MERIDIANS),
    }
}

/// The body's surface in mm as one closed shell: a UV sphere with triangle fans at the poles,
/// scaled to the ellipsoid and, with relief, each vertex moved along its radial line to the
/// relief's height (as the renderer's height field is defined), every triangle
/// counter-clockwise seen from outside.
pub fn surface(body: &Body) -> Vec<stl_io::Triangle> {
    let (rings, meridians) = facets(body);
    let a = body.ellipsoid.semi_axes;
    let on_surface = |s: Vector3<f64>| match &body.relief {
        Some(r) => r.point_toward(&a.component_mul(&s)) * 1e3,
        None => a.component_mul(&s) * 1e3,
    };
    // Shared vertices must be bit-identical for the shell to close: the poles exactly, and
    // the last meridian the first one again (sin(pi) and sin(2 pi) are not 0 in floating point).
    let poles = [on_surface(Vector3::z()), on_surface(-Vector3::z())];
    let point = |i: usize, j: usize| {
        if i == 0 || i == rings {
            return poles[(i == rings) as usize];
        }
        let theta = std::f64::consts::PI * i as f64 / rings as f64;
        let phi = 2.0 * std::f64::consts::PI * (j % meridians) as f64 / meridians as f64;
        on_surface(Vector3::new(theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos()))
    };
    let mut out = Vec::with_capacity(2 * meridians * (rings - 1));
    for i in 0..rings {
        let (mut p00, mut p10) = (point(i, 0), point(i + 1, 0));
        for j in 0..meridians {
            let (p01, p11) = (point(i, j + 1), point(i + 1, j + 1));
            if i > 0 {
                out.push(tri(p00, p10, p01));
            }
            if i + 1 < rings {
                out.push(tri(p01, p10, p11));
            }
            (p00, p10) = (p01, p11);
        }
    }
    out
}

/// The surface and each pad's boss, in mm, every triangle counter-clockwise seen from outside.
pub fn mesh(config: &Config, body: &Body) -> Vec<stl_io::Triangle> {
    let mut out = surface(body);
    for boss in bosses(config, body) {
        out.extend(boss.mesh().stl());
    }
    out
}

/// A4 pages of markers at true scale (mm units).
pub fn marker_sheet(config: &Config, body: &Body, bitmaps: &[MarkerBitmap]) -> String {
    let (page_w, page_h, margin, gap) = (210.0, 297.0, 15.0, 8.0);
    let pad = body.pads.first().map_or(0.0, |p| p.pad_side) * 1e3;
    let marker = config.body.marker_size_m * 1e3;
    let pitch = pad + gap;
    let cols = (((page_w - 2.0 * margin + gap) / pitch).floor() as usize).max(1);
    let rows = (((page_h - 2.0 * margin - 20.0 + gap) / pitch).floor() as usize).max(1);
    let per_page = cols * rows;
    let pages = body.pads.len().div_ceil(per_page).max(1);
    let mut s = String::new();
    let _ = writeln!(s, r#"<?xml version="1.0" encoding="UTF-8"?>"#);
    let total_h = page_h * pages as f64;
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{page_w}mm" height="{total_h}mm" viewBox="0 0 {page_w} {total_h}">"#
    );
    let _ = writeln!(s, "<!-- Generated by `testbed cad` from config.yaml ({}, marker {marker:.3} mm, pad {pad:.3} mm). Print at 100%. -->", config.body.marker_dictionary);
    for page in 0..pages {
        let y0 = page as f64 * page_h;
        let _ = writeln!(
            s,
            r#"<rect x="0" y="{y0}" width="{page_w}" height="{page_h}" fill="white" stroke="none"/>"#
        );
        let _ = writeln!(
            s,
            r#"<text x="{margin}" y="{:.1}" font-family="DejaVu Sans, sans-serif" font-size="4">testbed markers, page {} of {pages}: {} markers of {marker:.2} mm. The bar is 50 mm.</text>"#,
            y0 + margin,
            page + 1,
            body.pads.len()
        );
        let _ = writeln!(
            s,
            r#"<rect id="scale-bar-{page}" x="{margin}" y="{:.1}" width="50" height="2" fill="black"/>"#,
            y0 + margin + 3.0
        );
        for (k, (pad_k, bits)) in
            body.pads.iter().zip(bitmaps).enumerate().skip(page * per_page).take(per_page)
        {
            let slot = k - page * per_page;
            let x = margin + (slot % cols) as f64 * pitch;
            let y = y0 + margin + 15.0 + (slot / cols) as f64 * pitch;
            let cell = marker / bits.side as f64;
            let q = (pad - marker) / 2.0;
            let _ = writeln!(s, r#"<g id="marker-{}">"#, pad_k.marker_id);
            // The black square whole, then its white cells: no seams between black cells.
            let _ = writeln!(
                s,
                r#"<rect x="{:.4}" y="{:.4}" width="{marker:.4}" height="{marker:.4}" fill="black"/>"#,
                x + q,
                y + q
            );
            for (i, white) in bits.cells.iter().enumerate() {
                if *white {
                    let (cx, cy) = (
                        x + q + (i % bits.side) as f64 * cell,
                        y + q + (i / bits.side) as f64 * cell,
                    );
                    let _ = writeln!(
                        s,
                        r#"<rect x="{cx:.4}" y="{cy:.4}" width="{cell:.4}" height="{cell:.4}" fill="white"/>"#
                    );
                }
            }
            // Cut marks at the pad's corners (outside the quiet zone) and the id below.
            for (mx, my) in [(x, y), (x + pad, y), (x, y + pad), (x + pad, y + pad)] {
                let dx = if mx > x { 1.5 } else { -1.5 };
                let dy = if my > y { 1.5 } else { -1.5 };
                let _ = writeln!(
                    s,
                    r#"<path d="M {:.3} {my:.3} h {dx} M {mx:.3} {:.3} v {dy}" stroke="black" stroke-width="0.15" fill="none"/>"#,
                    mx, my
                );
            }
            // The boss's notch is in the middle of the edge above the top row: a triangle
            // pointing at it, outside the cut.
            let _ = writeln!(
                s,
                r#"<path d="M {:.3} {:.3} l -1 -1.6 h 2 z" fill="black"/>"#,
                x + pad / 2.0,
                y - 0.4
            );
            let _ = writeln!(
                s,
                r#"<text x="{:.3}" y="{:.3}" font-family="DejaVu Sans, sans-serif" font-size="2.5" text-anchor="middle">id {}</text>"#,
                x + pad / 2.0,
                y + pad + 3.5,
                pad_k.marker_id
            );
            s.push_str("</g>\n");
        }
    }
    s.push_str("</svg>\n");
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn config() -> Config {
        Config::load(Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../config.yaml"))).unwrap()
    }

    fn closed(triangles: &[stl_io::Triangle]) {
        let mut bytes = Vec::new();
        stl_io::write_stl(&mut std::io::Cursor::new(&mut bytes), triangles.iter()).unwrap();
        let indexed = stl_io::read_stl(&mut std::io::Cursor::new(&bytes)).unwrap();
        indexed.validate().unwrap();
    }

    fn centroid(t: &stl_io::Triangle) -> Vector3<f64> {
        t.vertices
            .iter()
            .map(|v| Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64))
            .sum::<Vector3<f64>>()
            / 3.0
    }

    /// The printed relief is the rendered one: each vertex of the shell is where a ray from
    /// outside along its radial line meets the renderer's surface, and the craters are cut
    /// (the shell reaches well below and above the bare ellipsoid).
    #[test]
    fn the_relief_shell_is_closed_and_is_the_renderers_surface() {
        let c = config();
        let body = Body::from_config(&c.body).unwrap().with_relief(&c.body, &c.simulator.render);
        let shell = surface(&body);
        closed(&shell);
        let (rings, meridians) = facets(&body);
        assert_eq!((rings, meridians), (512, 1024), "the shipped texture_px changed");
        assert_eq!(shell.len(), 2 * meridians * (rings - 1));
        let (mut below, mut above) = (0.0f64, 0.0f64);
        for t in shell.iter().step_by(101) {
            let n = Vector3::new(t.normal[0] as f64, t.normal[1] as f64, t.normal[2] as f64);
            let x = centroid(t) * 1e-3;
            assert!(n.dot(&body.ellipsoid.normal(&x)) > 0.0, "an inward-facing triangle at {x:?}");
            let v = t.vertices[0];
            let p = Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64) * 1e-3;
            let dir = -p.normalize();
            let origin = p - dir * 0.05;
            let (hit, _) = body.intersect(&origin, &dir).unwrap();
            let level = body.ellipsoid.level(&p).sqrt();
            (below, above) = (below.min(level - 1.0), above.max(level - 1.0));
            // Under a pad's boss the ray meets the boss first; everywhere else the surface.
            if body.pads.iter().all(|pad| (p - pad.center).norm() > pad.pad_side) {
                assert!(
                    (hit - 0.05).abs() < 2e-5,
                    "vertex {p:?}: the surface is {:.3} mm off",
                    (hit - 0.05) * 1e3
                );
            }
        }
        // Crater floors and rims: at least 1% of the radius (0.5 to 0.8 mm) each way.
        assert!(below < -0.01 && above > 0.005, "relief {below:.4} .. {above:.4} of the radius");
    }

    #[test]
    fn the_stl_is_closed_and_its_pad_faces_are_the_landmark_map() {
        let c = config();
        let body = Body::from_config(&c.body).unwrap();
        let triangles = mesh(&c, &body);
        closed(&triangles);
        let shell = surface(&body);
        assert_eq!(shell.len(), 2 * MERIDIANS * (RINGS - 1));
        for t in shell.iter().step_by(7) {
            let centroid = centroid(t);
            let n = Vector3::new(t.normal[0] as f64, t.normal[1] as f64, t.normal[2] as f64);
            let outward = body.ellipsoid.normal(&(centroid * 1e-3));
            assert!(n.dot(&outward) > 0.9, "an inward-facing triangle at {centroid:?}");
        }
        // Every boss is closed and outward; every marker corner of the landmark map lies on its
        // top face, inside its outline (the notch stays in the quiet zone); its bottom is inside.
        let map = testbed_scene::landmarks::LandmarkMap::from_body(&body);
        for (pad, boss) in body.pads.iter().zip(bosses(&c, &body)) {
            let m = boss.mesh();
            assert!(m.closed() && m.volume() > 0.0, "marker {}", pad.marker_id);
            let top: Vec<Vector3<f64>> =
                m.vertices[m.vertices.len() / 2..].iter().map(|p| p.coords * 1e-3).collect();
            for p in &top {
                assert!((p - pad.center).dot(&pad.normal).abs() < 1e-9);
            }
            for k in 0..4 {
                let l = map.get(pad.marker_id * 4 + k).unwrap().position;
                assert!((l - pad.center).dot(&pad.normal).abs() < 1e-9);
                let notch = top[5];
                assert!((l - notch).norm() > 1e-3, "the notch reaches corner {k}");
            }
            // The notch is on the edge above the marker's top row (-v).
            assert!((top[5] - pad.center).dot(&pad.v) < 0.0);
            let bottom = pad.center - (boss_depth_mm(&body, pad) * 1e-3) * pad.normal;
            assert!(body.ellipsoid.level(&bottom) < 1.0);
        }
    }

    #[test]
    fn the_marker_sheet_is_true_scale_with_every_marker() {
        let c = config();
        let body = Body::from_config(&c.body).unwrap();
        // Stand-in bit patterns (the real ones come from OpenCV in the vision crate): a
        // checkerboard of the dictionary's size, border included.
        let side = c.body.marker_dictionary.bits() as usize + 2;
        let cells: Vec<bool> = (0..side * side).map(|k| (k / side + k % side) % 2 == 1).collect();
        let bitmaps = vec![MarkerBitmap { side, cells }; body.pads.len()];
        let svg = marker_sheet(&c, &body, &bitmaps);
        assert!(svg.contains(r#"width="210mm""#) && svg.contains(r#"viewBox="0 0 210 "#));
        for pad in &body.pads {
            assert!(svg.contains(&format!(r#"<g id="marker-{}">"#, pad.marker_id)));
        }
        assert!(svg.contains(r#"width="50" height="2""#));
        // Marker 0: one black square of the marker's size, and its bitmap's white cells.
        let g = svg.split(r#"<g id="marker-0">"#).nth(1).unwrap().split("</g>").next().unwrap();
        let white = bitmaps[0].cells.iter().filter(|w| **w).count();
        assert_eq!(g.matches(r#"fill="white""#).count(), white);
        assert!(g.contains(&format!(
            r#"width="{:.4}" height="{:.4}" fill="black""#,
            c.body.marker_size_m * 1e3,
            c.body.marker_size_m * 1e3
        )));
        let scad = scad(&c, &body);
        assert_eq!(scad.matches("linear_extrude(").count(), body.pads.len());
        // Each marker has the notch's triangle above it.
        assert!(g.contains("l -1 -1.6 h 2 z"), "{g}");
    }
}
