//! Solids a part is made of, each one closed shell, written the same way to both outputs:
//! OpenSCAD source (the union of the solids, for a person to open and change) and STL (the
//! solids as overlapping closed shells, which slicers merge; OpenSCAD renders the true union).
//!
//! - [`Solid::Prism`]: a 2D outline with holes, extruded (and optionally twisted, for a helical
//!   gear) and placed by a rigid transform: `linear_extrude` in OpenSCAD, walls and earcut
//!   caps in the mesh.
//! - [`Solid::Shell`]: a surface already meshed (the relief, a worm's thread):
//!   `polyhedron` in OpenSCAD.
//!
//! Units are millimetres.

use std::fmt::Write as _;

use nalgebra::{Isometry3, Point3, Vector3};

pub type P2 = [f64; 2];

/// An indexed triangle mesh; a solid's shell is closed when every edge is used once in each
/// direction (consistent winding, counter-clockwise seen from outside, and no hole).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<Point3<f64>>,
    pub triangles: Vec<[u32; 3]>,
}

impl Mesh {
    pub fn vertex(&mut self, p: Point3<f64>) -> u32 {
        self.vertices.push(p);
        (self.vertices.len() - 1) as u32
    }

    /// Whether every directed edge has exactly one opposite (a closed, consistently wound
    /// shell), and no triangle repeats a vertex.
    pub fn closed(&self) -> bool {
        let mut edges = std::collections::HashMap::new();
        for t in &self.triangles {
            if t[0] == t[1] || t[1] == t[2] || t[0] == t[2] {
                return false;
            }
            for k in 0..3 {
                *edges.entry((t[k], t[(k + 1) % 3])).or_insert(0u32) += 1;
            }
        }
        edges.iter().all(|(&(a, b), &n)| n == 1 && edges.get(&(b, a)) == Some(&1))
    }

    /// The enclosed volume (mm^3): positive for an outward-wound shell.
    pub fn volume(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| self.vertices[i as usize].coords);
                a.dot(&b.cross(&c)) / 6.0
            })
            .sum()
    }

    pub fn stl(&self) -> Vec<stl_io::Triangle> {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| self.vertices[i as usize]);
                let n = (b - a).cross(&(c - a)).try_normalize(0.0).unwrap_or_else(Vector3::z);
                let v = |p: Point3<f64>| stl_io::Vertex::new([p.x as f32, p.y as f32, p.z as f32]);
                stl_io::Triangle {
                    normal: stl_io::Normal::new([n.x as f32, n.y as f32, n.z as f32]),
                    vertices: [v(a), v(b), v(c)],
                }
            })
            .collect()
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum Solid {
    Prism {
        /// Outline and holes in the prism's own x-y plane (any orientation).
        outline: Vec<P2>,
        holes: Vec<Vec<P2>>,
        /// Extruded along its own +z from 0 to `height`, turning by `twist_deg` (clockwise
        /// seen from +z, as OpenSCAD's `linear_extrude` twists) over it.
        height: f64,
        twist_deg: f64,
        place: Isometry3<f64>,
    },
    Shell(Mesh),
}

/// A named part: what `testbed cad` writes as `<name>.scad` and `<name>.stl`.
#[derive(Debug, Clone, PartialEq)]
pub struct Part {
    pub name: &'static str,
    /// A line for the file's header: what the part is and what it is generated from.
    pub about: String,
    pub solids: Vec<Solid>,
}

/// Layers of a twisted extrusion: each turns by at most 10 deg, within 0.03 mm of the helix
/// at 7 mm from the axis (a worm's tip).
fn twist_layers(twist_deg: f64) -> usize {
    ((twist_deg.abs() / 10.0).ceil() as usize).max(1)
}

fn signed_area(ring: &[P2]) -> f64 {
    (0..ring.len())
        .map(|i| {
            let (a, b) = (ring[i], ring[(i + 1) % ring.len()]);
            a[0] * b[1] - b[0] * a[1]
        })
        .sum::<f64>()
        / 2.0
}

/// `ring` with the orientation asked for (counter-clockwise when `ccw`).
fn oriented(ring: &[P2], ccw: bool) -> Vec<P2> {
    let mut r = ring.to_vec();
    if (signed_area(&r) > 0.0) != ccw {
        r.reverse();
    }
    r
}

/// A circle of `n` points (counter-clockwise).
pub fn circle(centre: P2, radius: f64, n: usize) -> Vec<P2> {
    (0..n)
        .map(|k| {
            let a = std::f64::consts::TAU * k as f64 / n as f64;
            [centre[0] + radius * a.cos(), centre[1] + radius * a.sin()]
        })
        .collect()
}

/// A rectangle centred at `centre` (counter-clockwise).
pub fn rect(centre: P2, w: f64, h: f64) -> Vec<P2> {
    let (x, y) = (w / 2.0, h / 2.0);
    [[-x, -y], [x, -y], [x, y], [-x, y]].map(|p| [centre[0] + p[0], centre[1] + p[1]]).to_vec()
}

impl Solid {
    /// An extruded outline placed at `place`.
    pub fn prism(
        outline: Vec<P2>,
        holes: Vec<Vec<P2>>,
        height: f64,
        place: Isometry3<f64>,
    ) -> Self {
        Solid::Prism { outline, holes, height, twist_deg: 0.0, place }
    }

    /// A box `[w, d, h]` with its bottom face's centre at `at`, axes as the rig's.
    pub fn cuboid(at: Vector3<f64>, w: f64, d: f64, h: f64) -> Self {
        Solid::prism(rect([0.0, 0.0], w, d), vec![], h, Isometry3::translation(at.x, at.y, at.z))
    }

    /// The solid as a closed mesh in the part's frame.
    pub fn mesh(&self) -> Mesh {
        match self {
            Solid::Shell(m) => m.clone(),
            Solid::Prism { outline, holes, height, twist_deg, place } => {
                let outer = oriented(outline, true);
                let holes: Vec<Vec<P2>> = holes.iter().map(|h| oriented(h, false)).collect();
                let rings: Vec<&[P2]> = std::iter::once(outer.as_slice())
                    .chain(holes.iter().map(Vec::as_slice))
                    .collect();
                let flat: Vec<P2> = rings.iter().flat_map(|r| r.iter().copied()).collect();
                let n = flat.len() as u32;
                let layers = twist_layers(*twist_deg);
                let mut m = Mesh::default();
                for l in 0..=layers {
                    let f = l as f64 / layers as f64;
                    let turn = -(twist_deg * f).to_radians();
                    let (s, c) = turn.sin_cos();
                    for p in &flat {
                        let local =
                            Point3::new(c * p[0] - s * p[1], s * p[0] + c * p[1], height * f);
                        m.vertex(place * local);
                    }
                }
                // Walls: each ring's edges between consecutive layers, outward.
                let mut start = 0u32;
                for r in &rings {
                    let len = r.len() as u32;
                    for l in 0..layers as u32 {
                        for k in 0..len {
                            let (a, b) = (start + k, start + (k + 1) % len);
                            let (lo, hi) = (l * n, (l + 1) * n);
                            m.triangles.push([lo + a, lo + b, hi + b]);
                            m.triangles.push([lo + a, hi + b, hi + a]);
                        }
                    }
                    start += len;
                }
                // Caps: earcut on the outline and holes; the bottom faces -z, the top +z.
                let mut hole_starts = Vec::new();
                let mut at = outer.len();
                for h in &holes {
                    hole_starts.push(at as u32);
                    at += h.len();
                }
                let mut cap: Vec<u32> = Vec::new();
                earcut::Earcut::new().earcut(flat.iter().copied(), &hole_starts, &mut cap);
                let top = layers as u32 * n;
                for t in cap.chunks_exact(3) {
                    // earcut returns triangles with the outline's orientation (ccw).
                    let ccw = {
                        let [a, b, c] = [t[0], t[1], t[2]].map(|i| flat[i as usize]);
                        (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]) > 0.0
                    };
                    let (a, b, c) = if ccw { (t[0], t[1], t[2]) } else { (t[0], t[2], t[1]) };
                    m.triangles.push([top + a, top + b, top + c]);
                    m.triangles.push([a, c, b]);
                }
                m
            }
        }
    }

    pub(crate) fn scad(&self, s: &mut String) {
        let pts = |ring: &[P2]| {
            ring.iter()
                .map(|p| format!("[{:.4}, {:.4}]", p[0], p[1]))
                .collect::<Vec<_>>()
                .join(", ")
        };
        match self {
            Solid::Prism { outline, holes, height, twist_deg, place } => {
                let m = place.to_homogeneous();
                let rows: Vec<String> = (0..4)
                    .map(|i| {
                        format!(
                            "[{:.6}, {:.6}, {:.6}, {:.4}]",
                            m[(i, 0)],
                            m[(i, 1)],
                            m[(i, 2)],
                            m[(i, 3)]
                        )
                    })
                    .collect();
                let mut points = pts(outline);
                let mut paths = vec![format!(
                    "[{}]",
                    (0..outline.len()).map(|i| i.to_string()).collect::<Vec<_>>().join(", ")
                )];
                let mut at = outline.len();
                for h in holes {
                    points += &format!(", {}", pts(h));
                    paths.push(format!(
                        "[{}]",
                        (at..at + h.len()).map(|i| i.to_string()).collect::<Vec<_>>().join(", ")
                    ));
                    at += h.len();
                }
                let twist = if *twist_deg != 0.0 {
                    format!(", twist = {twist_deg:.4}, slices = {}", twist_layers(*twist_deg))
                } else {
                    String::new()
                };
                let _ = writeln!(
                    s,
                    "    multmatrix([{}])\n        linear_extrude(height = {height:.4}{twist})\n            polygon(points = [{points}], paths = [{}]);",
                    rows.join(", "),
                    paths.join(", ")
                );
            }
            Solid::Shell(m) => {
                let points: Vec<String> = m
                    .vertices
                    .iter()
                    .map(|p| format!("[{:.4}, {:.4}, {:.4}]", p.x, p.y, p.z))
                    .collect();
                // OpenSCAD wants faces clockwise seen from outside.
                let faces: Vec<String> =
                    m.triangles.iter().map(|t| format!("[{}, {}, {}]", t[0], t[2], t[1])).collect();
                let _ = writeln!(
                    s,
                    "    polyhedron(points = [{}], faces = [{}], convexity = 4);",
                    points.join(", "),
                    faces.join(", ")
                );
            }
        }
    }
}

impl Part {
    /// OpenSCAD source: the union of the solids.
    pub fn scad(&self) -> String {
        let mut s = format!(
            "// Generated by `testbed cad` from config.yaml: do not edit; change the config and regenerate.\n// {}\n// Units: mm.\n\nunion() {{\n",
            self.about
        );
        for solid in &self.solids {
            solid.scad(&mut s);
        }
        s.push_str("}\n");
        s
    }

    /// Every solid as its own closed mesh.
    pub fn meshes(&self) -> Vec<Mesh> {
        self.solids.iter().map(Solid::mesh).collect()
    }

    /// The solids' shells together, for STL.
    pub fn stl(&self) -> Vec<stl_io::Triangle> {
        self.meshes().iter().flat_map(Mesh::stl).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plate_with_holes_is_closed_and_holds_its_volume() {
        let plate = Solid::prism(
            rect([0.0, 0.0], 40.0, 20.0),
            vec![circle([-10.0, 0.0], 2.0, 64), circle([10.0, 0.0], 2.0, 64)],
            5.0,
            Isometry3::translation(1.0, 2.0, 3.0),
        )
        .mesh();
        assert!(plate.closed());
        let holes = 2.0 * 64.0 / 2.0 * 4.0 * (std::f64::consts::TAU / 64.0).sin();
        assert!((plate.volume() - (800.0 - holes) * 5.0).abs() < 1e-6, "{}", plate.volume());
    }

    #[test]
    fn a_twisted_prism_is_closed_whichever_way_its_outline_runs() {
        let mut outline = rect([0.0, 0.0], 10.0, 6.0);
        outline.reverse();
        let twisted = Solid::Prism {
            outline,
            holes: vec![circle([0.0, 0.0], 1.0, 12)],
            height: 8.0,
            twist_deg: 12.0,
            place: Isometry3::identity(),
        }
        .mesh();
        assert!(twisted.closed());
        assert!(twisted.volume() > 0.0);
    }

    #[test]
    fn an_open_or_inconsistent_mesh_is_not_closed() {
        let mut m = Solid::cuboid(Vector3::zeros(), 1.0, 1.0, 1.0).mesh();
        assert!(m.closed());
        m.triangles[0].swap(1, 2);
        assert!(!m.closed());
        m.triangles.remove(0);
        assert!(!m.closed());
    }
}
