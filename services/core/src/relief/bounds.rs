//! Local bounds on the relief for the ray march: over a coarse grid of directions, how high
//! the surface reaches and how steep it is near each cell. The march steps by what the
//! surface around a ray allows, not by the whole body's tallest boulder and steepest slope
//! (on the shipped body a slope of 2.1 at the steepest, below 0.1 over half the surface).

use nalgebra::Vector3;

use crate::surface::SphereMap;

/// Side of a grid cell (unit-direction units, about 1.8 deg): a cell and its neighbours
/// hold a few craters' worth of surface.
const CELL: f64 = 1.0 / 32.0;
/// The grid covers [-SPAN, SPAN] on each axis (unit directions, and a margin).
const SPAN: f64 = 1.0 + 2.0 * CELL;

/// The highest relief and the largest Lipschitz constant of F = |y| - 1 - eta(y / |y|) (y
/// space) over every direction within `Bounds::reach` of a cell's directions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bound {
    pub top: f64,
    pub lipschitz: f64,
}

#[derive(PartialEq)]
pub struct Bounds {
    n: usize,
    cells: Vec<(f32, f32)>,
    reach: f64,
}

impl Bounds {
    /// From the relief's height map and gradient map: each texel's height and slope (the
    /// larger of its baked gradient and its bilinear interpolant's, the differences to the
    /// next texels) go into its cell, then every cell takes the maximum of its 26 neighbours:
    /// a cell's bound holds over every texel less than a cell away from any of its
    /// directions. `margin` is added to every height; slopes get the factor and offset the
    /// whole-body bound uses (between texel centres, and the 1 / |y| inside the unit sphere).
    pub fn bake(height: &SphereMap<f32>, gradient: &SphereMap<[f32; 3]>, margin: f64) -> Self {
        let n = (2.0 * SPAN / CELL).ceil() as usize;
        let mut cells = vec![(f32::NEG_INFINITY, 0.0f32); n * n * n];
        let (h, g) = (height.texels(), gradient.texels());
        let mut spacing = 0.0f64;
        for i in 0..h.len() {
            let s = height.direction(i);
            let mut steep = Vector3::new(g[i][0], g[i][1], g[i][2]).norm() as f64;
            let mut across = 0.0;
            for j in height.next_texels(i) {
                let gap = (height.direction(j) - s).norm();
                spacing = spacing.max(gap);
                across += ((h[j] - h[i]) as f64 / gap).powi(2);
            }
            steep = steep.max(across.sqrt());
            let c = &mut cells[Self::index(n, &s)];
            c.0 = c.0.max(h[i]);
            c.1 = c.1.max(steep as f32);
        }
        for axis in 0..3 {
            cells = dilate(&cells, n, axis);
        }
        Bounds {
            n,
            cells: cells
                .into_iter()
                .map(|(top, steep)| (top + margin as f32, 1.0 + 1.25 * steep + 0.05))
                .collect(),
            // A point between texels blends texels up to one spacing away.
            reach: CELL - 2.0 * spacing,
        }
    }

    /// How far (unit-direction units) from a direction its cell's bound holds.
    pub fn reach(&self) -> f64 {
        self.reach
    }

    /// The bound that holds within `reach` of unit direction `s`.
    pub fn at(&self, s: &Vector3<f64>) -> Bound {
        let (top, lipschitz) = self.cells[Self::index(self.n, s)];
        Bound { top: top as f64, lipschitz: lipschitz as f64 }
    }

    fn index(n: usize, s: &Vector3<f64>) -> usize {
        let k = |x: f64| (((x + SPAN) / CELL) as usize).min(n - 1);
        (k(s.x) * n + k(s.y)) * n + k(s.z)
    }
}

/// Each cell takes the maximum of itself and its two neighbours along `axis`.
fn dilate(cells: &[(f32, f32)], n: usize, axis: usize) -> Vec<(f32, f32)> {
    let stride = [n * n, n, 1][axis];
    (0..cells.len())
        .map(|i| {
            let k = (i / stride) % n;
            let mut m = cells[i];
            for j in
                [(k > 0).then(|| i - stride), (k + 1 < n).then(|| i + stride)].into_iter().flatten()
            {
                m = (m.0.max(cells[j].0), m.1.max(cells[j].1));
            }
            m
        })
        .collect()
}
