//! Direct alignment of a natural landmark: its surveyed patch, warped into the current view by
//! the plane tangent to the body at the landmark, is aligned to the frame by Gauss-Newton on
//! the image shift with a gain and an offset (Lucas-Kanade with an affine brightness model).
//! The result is where the landmark itself lies in the frame, to a small part of a pixel,
//! rather than where ORB placed a keypoint on one of its pyramid levels: that placement moves
//! with scale and viewpoint between the survey and the run by 0.4 to 0.8 px, the same for
//! neighbouring landmarks, and it is what bounded the natural path's precision.
//!
//! Written by hand: OpenCV's `findTransformECC` aligns a whole image with one warp and no
//! brightness offset, and its KLT cannot take a template from another image warped by an
//! affine map; this is 13 x 13 samples a landmark and a 4 x 4 solve an iteration.

use nalgebra::{Matrix2, Matrix4, Vector2, Vector4};

use testbed_config::DirectAlignConfig;
use testbed_scene::natural_map::{Patch, PATCH_PX};
use testbed_scene::patch_views::Part;

/// A borrowed Mono8 image.
#[derive(Debug, Clone, Copy)]
pub struct Gray<'a> {
    pub pixels: &'a [u8],
    pub width: usize,
    pub height: usize,
    /// Bytes from one row to the next.
    pub stride: usize,
}

impl Gray<'_> {
    /// The bilinear interpolation at (x, y) (pixel centres at integers); `None` within a pixel
    /// of the border.
    pub fn sample(&self, x: f64, y: f64) -> Option<f64> {
        let (x0, y0) = (x.floor(), y.floor());
        if !(x0 >= 0.0
            && y0 >= 0.0
            && x0 + 1.0 < self.width as f64
            && y0 + 1.0 < self.height as f64)
        {
            return None;
        }
        let (fx, fy) = (x - x0, y - y0);
        let k = y0 as usize * self.stride + x0 as usize;
        let p = |i: usize| self.pixels[i] as f64;
        let top = p(k) * (1.0 - fx) + p(k + 1) * fx;
        let bottom = p(k + self.stride) * (1.0 - fx) + p(k + self.stride + 1) * fx;
        Some(top * (1.0 - fy) + bottom * fy)
    }

    /// The bilinear samples of the square window of half-side `half` around (x, y), row-major,
    /// into `out`; `None` when it reaches within a pixel of the border. Every sample of the
    /// window shares one fractional offset, so the weights are computed once.
    pub fn window(&self, x: f64, y: f64, half: i32, out: &mut [f64]) -> Option<()> {
        let (x0, y0) = ((x - half as f64).floor(), (y - half as f64).floor());
        let side = (2 * half + 1) as usize;
        let fits = x0 >= 0.0
            && y0 >= 0.0
            && x0 as usize + side < self.width
            && y0 as usize + side < self.height;
        if !fits || out.len() != side * side {
            return None;
        }
        let (fx, fy) = (x - half as f64 - x0, y - half as f64 - y0);
        let w = [(1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy];
        let s = self.stride;
        for (r, row) in out.chunks_exact_mut(side).enumerate() {
            let start = (y0 as usize + r) * s + x0 as usize;
            let (top, bottom) = (
                &self.pixels[start..start + side + 1],
                &self.pixels[start + s..start + s + side + 1],
            );
            for (c, v) in row.iter_mut().enumerate() {
                *v = w[0] * top[c] as f64
                    + w[1] * top[c + 1] as f64
                    + w[2] * bottom[c] as f64
                    + w[3] * bottom[c + 1] as f64;
            }
        }
        Some(())
    }
}

/// The `PATCH_PX` x `PATCH_PX` samples of `image` centred on `centre` (row-major); `None` when
/// part of it falls off the image.
pub fn sample_patch(image: &Gray, centre: &Vector2<f64>) -> Option<Vec<f64>> {
    let c = (PATCH_PX / 2) as f64;
    let mut out = Vec::with_capacity(PATCH_PX * PATCH_PX);
    for r in 0..PATCH_PX {
        for col in 0..PATCH_PX {
            out.push(image.sample(centre.x + col as f64 - c, centre.y + r as f64 - c)?);
        }
    }
    Some(out)
}

/// A patch warped into the current view: the samples of an alignment window and their
/// gradients, in the current image's pixel offsets from the landmark.
#[derive(Debug, Clone)]
pub struct Template {
    half: i32,
    values: Vec<f64>,
    gradients: Vec<Vector2<f64>>,
}

impl Template {
    /// The window of `window_px` (odd) around the landmark, sampled from `patch` through `a`
    /// (current offsets -> patch offsets); `None` when the window reaches past the patch.
    pub fn warp(patch: &Patch, a: &Matrix2<f64>, window_px: u32) -> Option<Template> {
        let half = (window_px / 2) as i32;
        let image =
            Gray { pixels: &patch.pixels, width: PATCH_PX, height: PATCH_PX, stride: PATCH_PX };
        let c = (PATCH_PX / 2) as f64;
        // One sample beyond the window on every side, for the central differences.
        let reach = (half + 1) as f64;
        // The farthest a window pixel lands from the patch's centre, per axis, and a pixel
        // more for the bilinear interpolation.
        if (a.abs() * Vector2::new(reach, reach)).max() >= c - 1.0 {
            return None;
        }
        let at = |dx: f64, dy: f64| {
            let o = a * Vector2::new(dx, dy);
            image.sample(c + o.x, c + o.y)
        };
        let side = (2 * half + 1) as usize;
        let mut values = Vec::with_capacity(side * side);
        let mut gradients = Vec::with_capacity(side * side);
        for dy in -half..=half {
            for dx in -half..=half {
                let (x, y) = (dx as f64, dy as f64);
                values.push(at(x, y)?);
                gradients.push(Vector2::new(
                    (at(x + 1.0, y)? - at(x - 1.0, y)?) / 2.0,
                    (at(x, y + 1.0)? - at(x, y - 1.0)?) / 2.0,
                ));
            }
        }
        Some(Template { half, values, gradients })
    }

    /// The blend of a landmark's patches (`testbed_scene::patch_views::blend`), each warped
    /// into the current view and weighted; a part whose patch the window reaches past is left
    /// out and the others weighed up. `None` when the first (the nearest) cannot be warped.
    pub fn blend(patches: &[Patch], parts: &[Part], window_px: u32) -> Option<Template> {
        let warped =
            |p: &Part| Some((p.weight, Template::warp(patches.get(p.view)?, &p.warp, window_px)?));
        let (first, rest) = parts.split_first()?;
        let mut blend = vec![warped(first)?];
        blend.extend(rest.iter().filter_map(warped));
        let total: f64 = blend.iter().map(|(w, _)| w).sum();
        let mut blend = blend.into_iter().map(|(w, t)| (w / total, t));
        let (w, mut out) = blend.next()?;
        out.values.iter_mut().for_each(|v| *v *= w);
        out.gradients.iter_mut().for_each(|g| *g *= w);
        for (w, t) in blend {
            out.values.iter_mut().zip(&t.values).for_each(|(o, v)| *o += w * v);
            out.gradients.iter_mut().zip(&t.gradients).for_each(|(o, g)| *o += w * g);
        }
        Some(out)
    }
}

/// Where an alignment put the landmark, and how well the window matched (normalized cross
/// correlation, 1 for a perfect match up to gain and offset).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aligned {
    pub pixel: Vector2<f64>,
    pub ncc: f64,
}

/// Align `template` to `image` from `start`: Gauss-Newton on the shift, gain and offset that
/// minimize `sum (I(u + w) - gain T(w) - offset)^2`, the shift's Jacobian taken from the
/// template's gradients (constant, so an iteration samples the image once per window pixel).
/// `None` when it does not converge within `max_shift_px` of `start`, leaves the image, or the
/// template has too little texture to fix a shift.
pub fn align(
    image: &Gray,
    template: &Template,
    start: &Vector2<f64>,
    c: &DirectAlignConfig,
) -> Option<Aligned> {
    let h = template.half;
    let mut u = *start;
    let (mut gain, mut offset) = (1.0, 0.0);
    let mut seen = vec![0.0; template.values.len()];
    for _ in 0..MAX_ITERATIONS {
        let mut jtj = Matrix4::zeros();
        let mut jtr = Vector4::zeros();
        image.window(u.x, u.y, h, &mut seen)?;
        for ((&v, &t), g) in seen.iter().zip(&template.values).zip(&template.gradients) {
            let g = g * gain;
            let r = v - gain * t - offset;
            let j = Vector4::new(g.x, g.y, -t, -1.0);
            jtj += j * j.transpose();
            jtr += j * r;
        }
        let step = -jtj.cholesky()?.solve(&jtr);
        u += Vector2::new(step[0], step[1]);
        gain += step[2];
        offset += step[3];
        if (u - start).norm() > c.max_shift_px || gain <= 0.0 {
            return None;
        }
        if step.fixed_rows::<2>(0).norm() < CONVERGED_PX {
            return Some(Aligned { pixel: u, ncc: ncc(&seen, &template.values) });
        }
    }
    None
}

/// Gauss-Newton stops when the shift moves less than this (px).
const CONVERGED_PX: f64 = 1e-3;
const MAX_ITERATIONS: usize = 20;

fn ncc(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        ab += (x - ma) * (y - mb);
        aa += (x - ma).powi(2);
        bb += (y - mb).powi(2);
    }
    ab / (aa * bb).sqrt().max(1e-12)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use testbed_scene::geometry::Pose;

    fn config() -> DirectAlignConfig {
        DirectAlignConfig { enabled: true, window_px: 13, max_shift_px: 3.0, min_ncc: 0.8 }
    }

    /// Smooth texture: a sum of blobs, value at (x, y).
    fn texture(x: f64, y: f64) -> f64 {
        110.0
            + 50.0 * (x * 0.31).sin() * (y * 0.23).cos()
            + 30.0 * ((x + 2.0 * y) * 0.13).sin()
            + 20.0 * ((x - y) * 0.41).cos()
    }

    fn image(w: usize, h: usize, f: impl Fn(f64, f64) -> f64) -> Vec<u8> {
        (0..h)
            .flat_map(|y| (0..w).map(move |x| (x, y)))
            .map(|(x, y)| f(x as f64, y as f64).round().clamp(0.0, 255.0) as u8)
            .collect()
    }

    fn patch_of(f: impl Fn(f64, f64) -> f64) -> Patch {
        let c = (PATCH_PX / 2) as f64;
        let pixels = image(PATCH_PX, PATCH_PX, |x, y| f(x - c, y - c));
        Patch::new(
            &Pose::new(Vector3::zeros(), nalgebra::UnitQuaternion::identity()),
            &Default::default(),
            None,
            pixels,
        )
    }

    /// A template of the texture around (0, 0), found in an image where that point lies at
    /// (40.37, 31.81), under another gain and offset, from a start 1.4 px off.
    #[test]
    fn finds_the_shift_under_another_gain_and_offset() {
        let (px, py) = (40.37, 31.81);
        let pixels = image(96, 64, |x, y| 0.8 * texture(x - px, y - py) + 12.0);
        let gray = Gray { pixels: &pixels, width: 96, height: 64, stride: 96 };
        let t = Template::warp(&patch_of(texture), &Matrix2::identity(), 13).unwrap();
        let r = align(&gray, &t, &Vector2::new(41.2, 30.7), &config()).unwrap();
        assert!((r.pixel - Vector2::new(px, py)).norm() < 0.03, "{:?}", r.pixel);
        assert!(r.ncc > 0.99);
    }

    /// The current view at 1.3 times the patch's scale, rotated by 0.2 rad: the warp carries
    /// the template into it, and the identity does not.
    #[test]
    fn the_warp_carries_the_patch_into_another_scale_and_rotation() {
        let (s, th) = (1.3, 0.2f64);
        // current offset w -> patch offset a w: the current image shows texture(a (x - p)).
        let a = Matrix2::new(th.cos(), -th.sin(), th.sin(), th.cos()) / s;
        let (px, py) = (48.6, 40.2);
        let pixels = image(96, 80, |x, y| {
            let o = a * Vector2::new(x - px, y - py);
            texture(o.x, o.y)
        });
        let gray = Gray { pixels: &pixels, width: 96, height: 80, stride: 96 };
        let patch = patch_of(texture);
        let start = Vector2::new(49.5, 39.5);
        let warped = Template::warp(&patch, &a, 13).unwrap();
        let r = align(&gray, &warped, &start, &config()).unwrap();
        assert!((r.pixel - Vector2::new(px, py)).norm() < 0.05, "{:?}", r.pixel);
        let plain = Template::warp(&patch, &Matrix2::identity(), 13).unwrap();
        let worse = align(&gray, &plain, &start, &config());
        assert!(worse.is_none_or(|w| w.ncc < r.ncc - 0.05), "{worse:?} vs {r:?}");
    }

    /// Two patches whose features sit 0.3 px either side of the landmark, blended half and
    /// half, align on the landmark; either alone is its 0.3 px off.
    #[test]
    fn a_blend_of_two_views_cancels_what_each_moves() {
        let (px, py) = (40.37, 31.81);
        let pixels = image(96, 64, |x, y| texture(x - px, y - py));
        let gray = Gray { pixels: &pixels, width: 96, height: 64, stride: 96 };
        let patches = [patch_of(|x, y| texture(x - 0.3, y)), patch_of(|x, y| texture(x + 0.3, y))];
        let part = |view, weight| Part { view, weight, warp: Matrix2::identity() };
        let start = Vector2::new(41.0, 31.0);
        let at = |parts: &[Part]| {
            let t = Template::blend(&patches, parts, 13).unwrap();
            align(&gray, &t, &start, &config()).unwrap().pixel
        };
        let both = at(&[part(0, 0.5), part(1, 0.5)]);
        assert!((both - Vector2::new(px, py)).norm() < 0.03, "{both:?}");
        let one = at(&[part(0, 1.0)]);
        assert!((one - Vector2::new(px - 0.3, py)).norm() < 0.03, "{one:?}");
        // A part that cannot be warped is left out; without the nearest, no template.
        let past = Part { warp: Matrix2::identity() * 2.0, ..part(1, 0.5) };
        assert!((at(&[part(0, 0.5), past]) - one).norm() < 1e-9);
        assert!(Template::blend(&patches, &[part(2, 1.0)], 13).is_none());
        assert!(Template::blend(&patches, &[past, part(0, 0.5)], 13).is_none());
    }

    /// A window sampled at once is the pixel-by-pixel interpolation, and stops at the border.
    #[test]
    fn a_window_is_its_samples() {
        let pixels = image(40, 30, texture);
        let gray = Gray { pixels: &pixels, width: 40, height: 30, stride: 40 };
        let mut out = vec![0.0; 49];
        gray.window(20.37, 11.81, 3, &mut out).unwrap();
        for (k, v) in out.iter().enumerate() {
            let (dx, dy) = ((k % 7) as f64 - 3.0, (k / 7) as f64 - 3.0);
            let one = gray.sample(20.37 + dx, 11.81 + dy).unwrap();
            assert!((v - one).abs() < 1e-9, "{k}: {v} {one}");
        }
        assert!(gray.window(36.5, 11.0, 3, &mut out).is_none());
        assert!(gray.window(3.0, 11.0, 3, &mut out).is_some());
        assert!(gray.window(2.9, 11.0, 3, &mut out).is_none());
    }

    /// A flat window fixes no shift; a window past the patch is refused.
    #[test]
    fn refuses_what_cannot_be_aligned() {
        let flat = image(64, 64, |_, _| 90.0);
        let gray = Gray { pixels: &flat, width: 64, height: 64, stride: 64 };
        let t = Template::warp(&patch_of(|_, _| 90.0), &Matrix2::identity(), 13).unwrap();
        assert!(align(&gray, &t, &Vector2::new(30.0, 30.0), &config()).is_none());
        assert!(Template::warp(&patch_of(texture), &(Matrix2::identity() * 2.0), 13).is_none());
    }
}
