//! Corner refinement by edge-line intersection.
//!
//! cornerSubPix on the convex corner of a black square converges slightly inside the marker
//! (blur rounds the corner and its gradients pull the solution inward): 0.15 to 0.35 px on
//! rendered frames, which the filter turns into a range bias that grows with stand-off. Here
//! each of the marker's four outer edges is located at sub-pixel accuracy along its length,
//! away from the corners, fitted with a line, and the corners are the lines' intersections.
//! The distortion's curvature over one marker is negligible.

use nalgebra::{Matrix2, Vector2};

/// Fraction of each side used (the ends, near the corners, are left out).
const SPAN: (f64, f64) = (0.2, 0.8);
/// Profile step along the edge normal (px).
const STEP: f64 = 0.25;
/// Weakest edge worth a point: bright minus dark across the window (DN).
const MIN_CONTRAST: f64 = 20.0;
/// A refined corner farther than this from its initial position is not trusted (px).
const MAX_MOVE: f64 = 1.5;
/// Most re-centrings of an edge profile's window (`edge_point`).
const RECENTRE: usize = 4;
/// Most points located along one edge: one a pixel up to this many. A line through more does
/// not locate the edge better (the points' own noise is a few hundredths of a pixel, the
/// edge's held error a tenth), and a near marker's edges are a hundred pixels long.
const MAX_POINTS: usize = 32;

/// A Mono8 image, row-major, pixel (0, 0) centred at (0, 0).
pub struct Gray<'a> {
    pub bytes: &'a [u8],
    pub width: usize,
    pub height: usize,
}

impl Gray<'_> {
    /// Bilinear intensity; `None` outside the image.
    pub fn at(&self, p: &Vector2<f64>) -> Option<f64> {
        let (x0, y0) = (p.x.floor(), p.y.floor());
        if x0 < 0.0 || y0 < 0.0 || x0 + 1.0 >= self.width as f64 || y0 + 1.0 >= self.height as f64 {
            return None;
        }
        let (fx, fy) = (p.x - x0, p.y - y0);
        let i = y0 as usize * self.width + x0 as usize;
        let v = |k: usize| self.bytes[k] as f64;
        let top = v(i) + (v(i + 1) - v(i)) * fx;
        let bottom = v(i + self.width) + (v(i + self.width + 1) - v(i + self.width)) * fx;
        Some(top + (bottom - top) * fy)
    }
}

/// Refined corners (OpenCV order) from initial ones and the number of cells across the
/// marker (border included); `None` when an edge is too weak or too short to fit, or a corner
/// would move farther than `MAX_MOVE` (the detector then leaves the marker out).
pub fn refine(img: &Gray, corners: &[Vector2<f64>; 4], cells: f64) -> Option<[Vector2<f64>; 4]> {
    let mut lines = [(Vector2::zeros(), Vector2::zeros()); 4];
    for (k, line) in lines.iter_mut().enumerate() {
        let (a, b) = (corners[k], corners[(k + 1) % 4]);
        let len = (b - a).norm();
        let d = (b - a) / len;
        // Corners run clockwise in the image (y down), so the outward normal is (d.y, -d.x):
        // dark inside, bright outside.
        let n = Vector2::new(d.y, -d.x);
        // Search the normal within less than half a cell either side: one cell in is the
        // data, one cell out the quiet zone's edge. The cell is measured across this edge (the
        // distance to the opposite side): a marker seen obliquely is foreshortened across
        // some edges only, and a reach from its mean size lands in the data there.
        let across = n.dot(&(a - 0.5 * (corners[(k + 2) % 4] + corners[(k + 3) % 4]))).abs();
        let reach = (0.45 * across / cells).max(1.0);
        let mut pts: Vec<Vector2<f64>> = Vec::with_capacity(64);
        let count = (((SPAN.1 - SPAN.0) * len).floor().max(4.0) as usize).min(MAX_POINTS);
        for j in 0..count {
            let t = SPAN.0 + (SPAN.1 - SPAN.0) * (j as f64 + 0.5) / count as f64;
            if let Some(p) = edge_point(img, &(a + t * len * d), &n, reach) {
                pts.push(p);
            }
        }
        if pts.len() < 4 {
            return None;
        }
        *line = fit_line(&pts);
    }
    let mut out = [Vector2::zeros(); 4];
    for k in 0..4 {
        let (p1, d1) = lines[(k + 3) % 4];
        let (p2, d2) = lines[k];
        // p1 + s d1 = p2 + t d2.
        let m = Matrix2::new(d1.x, -d2.x, d1.y, -d2.y);
        let st = m.try_inverse()? * (p2 - p1);
        out[k] = p1 + st.x * d1;
        if (out[k] - corners[k]).norm() > MAX_MOVE {
            return None;
        }
    }
    Some(out)
}

/// The sub-pixel position of the dark-to-bright edge along `n` near `p`: `edge_step` from `p`,
/// then again from each result. A window off the edge sees the step's profile cut on one
/// side, and the area then pulls toward the window's centre (the initial corner, which is
/// itself biased); re-centred, a profile symmetric about the edge gives the edge exactly. This
/// matters where the window is not much wider than the blur, on markers a few pixels across.
fn edge_point(img: &Gray, p: &Vector2<f64>, n: &Vector2<f64>, reach: f64) -> Option<Vector2<f64>> {
    let mut at = *p;
    for _ in 0..RECENTRE {
        let next = edge_step(img, &at, n, reach)?;
        let moved = (next - at).norm();
        at = next;
        if moved < 0.01 {
            break;
        }
    }
    Some(at)
}

/// One estimate of the edge along `n` through `p`, by the area (first moment) of the step:
/// with darkness `(I_b - I(s)) / (I_b - I_d)` over the window `[-r, r]`, the edge sits at
/// `integral(darkness) - r`. Exact for an area-sampled step, and unlike the gradient maximum
/// it does not snap to pixel boundaries when the edge is sharper than a pixel.
fn edge_step(img: &Gray, p: &Vector2<f64>, n: &Vector2<f64>, reach: f64) -> Option<Vector2<f64>> {
    let steps = (reach / STEP).ceil() as i32;
    let r = steps as f64 * STEP;
    let at = |i: i32| img.at(&(p + (i as f64 * STEP) * n));
    let (dark, bright) = (at(-steps)?, at(steps)?);
    if bright - dark < MIN_CONTRAST {
        return None;
    }
    let darkness = |v: f64| ((bright - v) / (bright - dark)).clamp(0.0, 1.0);
    // Every sample lies between the window's ends, which are in the image: no sample is
    // missing, and nothing needs storing.
    let sum = (-steps..=steps).filter_map(at).map(darkness).sum::<f64>();
    // Trapezoid rule over the samples.
    let area = STEP * (sum - 0.5 * (darkness(dark) + darkness(bright)));
    Some(p + (area - r) * n)
}

/// Total least squares line through points: (centroid, unit direction).
fn fit_line(pts: &[Vector2<f64>]) -> (Vector2<f64>, Vector2<f64>) {
    let c = pts.iter().sum::<Vector2<f64>>() / pts.len() as f64;
    let m = pts.iter().fold(Matrix2::zeros(), |acc, p| acc + (p - c) * (p - c).transpose());
    let eig = m.symmetric_eigen();
    let k = if eig.eigenvalues[0] > eig.eigenvalues[1] { 0 } else { 1 };
    (c, eig.eigenvectors.column(k).into_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A blurred black square on white, drawn analytically (area coverage per pixel).
    #[test]
    fn recovers_the_corners_of_a_blurred_square_without_inward_bias() {
        let (w, h) = (80usize, 80usize);
        let (x0, y0, x1, y1) = (20.3, 25.7, 55.6, 60.1);
        let cover =
            |a: f64, lo: f64, hi: f64| ((a + 0.5).min(hi) - (a - 0.5).max(lo)).clamp(0.0, 1.0);
        let mut img = vec![0u8; w * h];
        for y in 0..h {
            for x in 0..w {
                let inside = cover(x as f64, x0, x1) * cover(y as f64, y0, y1);
                img[y * w + x] = (230.0 - 220.0 * inside).round() as u8;
            }
        }
        let gray = Gray { bytes: &img, width: w, height: h };
        let truth = [
            Vector2::new(x0, y0),
            Vector2::new(x1, y0),
            Vector2::new(x1, y1),
            Vector2::new(x0, y1),
        ];
        let start = truth.map(|c| c + Vector2::new(0.4, -0.3));
        let got = refine(&gray, &start, 6.0).unwrap();
        for (g, t) in got.iter().zip(&truth) {
            assert!((g - t).norm() < 0.05, "{g} vs {t}");
        }
    }
}
