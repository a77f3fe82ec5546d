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

use nalgebra::{Matrix2, Matrix4, Vector2, Vector3, Vector4};

use testbed_config::DirectAlignConfig;
use testbed_scene::camera::Camera;
use testbed_scene::geometry::Pose;
use testbed_scene::natural_map::{Patch, PATCH_PX};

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

/// The linear map from pixel offsets around the landmark `x` (normal `n`, body frame) in the
/// view from `current` to pixel offsets around it in the view from `reference`, through the
/// plane tangent there (the local homography, by central differences of half a pixel).
pub fn affine(
    camera: &Camera,
    current: &Pose,
    reference: &Pose,
    x: &Vector3<f64>,
    n: &Vector3<f64>,
) -> Option<Matrix2<f64>> {
    let at = camera.project(&current.to_camera(x))?;
    let onto_reference = |pixel: Vector2<f64>| {
        let dir = current.q.inverse() * camera.ray(&pixel)?;
        let t = n.dot(&(x - current.p)) / n.dot(&dir);
        (t > 0.0).then_some(())?;
        camera.project(&reference.to_camera(&(current.p + t * dir)))
    };
    let mut a = Matrix2::zeros();
    for k in 0..2 {
        let mut e = Vector2::zeros();
        e[k] = 0.5;
        a.set_column(k, &(onto_reference(at + e)? - onto_reference(at - e)?));
    }
    Some(a)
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

/// A landmark's patch nearest the current view: the one whose warp is nearest the identity
/// (scale, foreshortening and rotation), with that warp.
pub fn nearest_patch<'a>(
    camera: &Camera,
    current: &Pose,
    x: &Vector3<f64>,
    n: &Vector3<f64>,
    patches: &'a [Patch],
) -> Option<(&'a Patch, Matrix2<f64>)> {
    patches.iter().filter_map(|p| Some((p, affine(camera, current, &p.camera(), x, n)?))).min_by(
        |a, b| {
            let d = |m: &Matrix2<f64>| (m - Matrix2::identity()).norm();
            d(&a.1).total_cmp(&d(&b.1))
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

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

    /// The tangent plane's map between two views of a point: the identity from the same pose,
    /// twice the scale from half the distance.
    #[test]
    fn the_affine_map_follows_distance() {
        let camera = Camera::from_config(
            &testbed_config::Config::load(
                &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml"),
            )
            .unwrap()
            .camera,
        );
        // Cameras on the +z axis looking down -z at the origin (body frame).
        let look =
            nalgebra::UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        let far = Pose::new(Vector3::new(0.0, 0.0, 0.6), look);
        let near = Pose::new(Vector3::new(0.0, 0.0, 0.3), look);
        let (x, n) = (Vector3::zeros(), Vector3::z());
        let same = affine(&camera, &far, &far, &x, &n).unwrap();
        assert!((same - Matrix2::identity()).norm() < 1e-6, "{same}");
        let closer = affine(&camera, &far, &near, &x, &n).unwrap();
        assert!((closer - Matrix2::identity() * 2.0).norm() < 0.02, "{closer}");
    }
}
