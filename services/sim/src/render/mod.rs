//! The scene renderer: real 8-bit images of the body, ray-cast per pixel, so the real
//! detectors run on them exactly as on the rig.
//!
//! Per ray: the undistorted camera ray (from the ray table) is carried into the body frame
//! and intersected with the surface (the relief, marched; or the bare ellipsoid, analytic)
//! and the marker pads (analytic), nearest hit. A pixel is the mean of `supersample` x
//! `supersample` rays where that differs from its centre ray: a first pass casts the centre
//! rays, a second supersamples the pixels at an object's edge or whose centre differs from a
//! neighbour's by more than `supersample_contrast_dn` (elsewhere the radiance is smooth at
//! the pixel's scale, and the mean of a smooth function over the pixel is its centre value
//! to second order; about 1 in 5 body pixels is supersampled, 1.3 to 1.5 times faster than
//! all of them). The hit is shaded Lambertian under the LED panel (inverse-square falloff,
//! terminator, ambient fill, optional Blinn-Phong specular) with the relief's normal,
//! darkened by the panel's cast shadows (a map baked per light position: the light stays put
//! in the body frame for a station's frames); the matte black backdrop takes what misses.
//! Then exposure, gain, optional defocus blur, shot and read noise, and 8-bit quantization,
//! written straight into the caller's buffer (the loaned shared-memory sample in the
//! pipeline). Nothing is allocated per frame; everything is a pure function of (scene, seed,
//! frame).

pub mod albedo;
pub mod noise;
pub mod rays;

use std::mem::MaybeUninit;
use std::sync::Arc;

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

use testbed_config::{BodyConfig, RenderConfig};
use testbed_scene::body::{Body, Hit, MarkerBitmap, PAD_TIE_M};
use testbed_scene::camera::Camera;
use testbed_scene::geometry::Pose;
use testbed_scene::pads::Pad;
use testbed_scene::relief::{Relief, SurfaceHit};
use testbed_scene::surface::{Features, SphereMap};

use albedo::AlbedoMap;
use rays::{RayError, RayTable};

/// Albedo of the marker print and of the backdrop.
const WHITE: f32 = 0.9;
const BLACK: f32 = 0.04;
const BACKDROP: f32 = 0.01;
/// The clutter post: a vertical cylinder in the body frame at turntable 0 (m), bright paint.
const POST_RADIUS: f64 = 0.006;
const POST_ALBEDO: f32 = 0.8;

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error(transparent)]
    Rays(#[from] RayError),
    #[error("{got} marker bitmaps for {want} pads")]
    Markers { got: usize, want: usize },
    #[error("output buffer holds {got} bytes, the frame needs {want} ({width} x {height} Mono8)")]
    Buffer { got: usize, want: usize, width: usize, height: usize },
}

/// What changes from frame to frame.
#[derive(Debug, Clone, Copy)]
pub struct Scene {
    /// Camera pose in the body frame (the turntable angle is part of it).
    pub pose: Pose,
    /// LED panel position in the body frame and its PWM level in [0, 1].
    pub light_body: Vector3<f64>,
    pub light_level: f64,
    /// Post position in the body frame (it stands in the rig, so it turns with the table
    /// relative to the body), used when `post_in_view` is set.
    pub post_body: Vector3<f64>,
    pub seed: u64,
    pub frame: u64,
}

pub struct Renderer {
    camera: Camera,
    rays: RayTable,
    body: Body,
    markers: Vec<MarkerBitmap>,
    albedo: AlbedoMap,
    relief: Option<Arc<Relief>>,
    /// The light position the shadow map was baked for, and the map.
    shadow: Option<(Vector3<f64>, SphereMap<f32>)>,
    params: RenderConfig,
    /// Light distance at which a level-1 light gives `exposure_dn` on a white facing surface.
    light_ref_m: f64,
    /// Linear radiance (DN before noise), and a second plane for the separable blur.
    radiance: Vec<f32>,
    blurred: Vec<f32>,
    /// The supersampled radiance, and what each pixel's centre ray met.
    refined: Vec<f32>,
    tags: Vec<Tag>,
    /// The relief hit's ray parameter of each pixel's centre ray (NaN if it met none).
    centre_t: Vec<f32>,
    /// Per frame: image-space bounding boxes of the pads that face the camera, and of the
    /// whole body (pixels outside it see only the backdrop and the post).
    boxes: Vec<PadBox>,
    body_box: PadBox,
}

#[derive(Clone, Copy)]
struct PadBox {
    pad: usize,
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
}

impl PadBox {
    const EMPTY: PadBox = PadBox { pad: 0, x0: 0.0, x1: -1.0, y0: 0.0, y1: -1.0 };

    /// Whether the box reaches pixel row `y` (rows are a pixel high).
    fn spans_row(&self, y: f64) -> bool {
        self.y0 <= y + 0.5 && self.y1 >= y - 0.5
    }

    fn spans(&self, x: f64, y: f64) -> bool {
        self.spans_row(y) && self.x0 <= x + 0.5 && self.x1 >= x - 0.5
    }
}

/// Pads a row can list on the stack (the rest of a crowded row falls back to all pads).
const ROW_PADS: usize = 64;

/// The pads whose box spans row `y`, listed in `local`; all of them if too many.
fn row_pads<'a>(boxes: &'a [PadBox], y: f64, local: &'a mut [PadBox; ROW_PADS]) -> &'a [PadBox] {
    let mut n = 0;
    for b in boxes.iter().filter(|b| b.spans_row(y)) {
        if n < ROW_PADS {
            local[n] = *b;
        }
        n += 1;
    }
    if n <= ROW_PADS {
        &local[..n]
    } else {
        boxes
    }
}

/// The pads of a row's list whose box spans column `x`.
fn pads_at(row: &[PadBox], x: f64) -> impl Iterator<Item = usize> + '_ {
    row.iter().filter(move |b| b.x0 <= x + 0.5 && b.x1 >= x - 0.5).map(|b| b.pad)
}

/// What a pixel's centre ray met: the backdrop, the surface, the post or a pad. Neighbours
/// that met different objects have an edge between them.
#[derive(Clone, Copy, PartialEq, Eq)]
struct Tag(u16);

impl Tag {
    const BACKDROP: Tag = Tag(0);
    const SURFACE: Tag = Tag(1);
    const POST: Tag = Tag(2);

    fn pad(i: usize) -> Tag {
        Tag(3u16.saturating_add(i.min(u16::MAX as usize) as u16))
    }
}

/// Whether pixel (x, y) needs its supersamples: its centre ray met another object than a
/// neighbour's (an edge crosses it), or differs from a neighbour's by more than `contrast`
/// DN. Otherwise the radiance is smooth across it, and the mean of its samples is its centre
/// value (to second order in the pixel's size). `contrast` 0 refines every pixel.
fn needs_samples(
    centre: &[f32],
    tags: &[Tag],
    w: usize,
    x: usize,
    y: usize,
    contrast: f32,
) -> bool {
    if contrast <= 0.0 {
        return true;
    }
    let h = centre.len() / w;
    let i = y * w + x;
    let (v, t) = (centre[i], tags[i]);
    for ny in y.saturating_sub(1)..(y + 2).min(h) {
        for nx in x.saturating_sub(1)..(x + 2).min(w) {
            let j = ny * w + nx;
            if tags[j] != t || (centre[j] - v).abs() > contrast {
                return true;
            }
        }
    }
    false
}

/// Where sample (sx, sy) of a pixel's `ss` x `ss` lies in it: in cell (sx, sy) of the
/// regular grid, offset inside it so that every sample has a column and a row of the
/// ss^2 x ss^2 grid of its own (the n-rooks "canonical arrangement" of multi-jittered
/// sampling, Chiu, Shirley and Wang 1994, unshuffled so a frame stays a pure function of its
/// scene). On the regular grid an edge along a pixel row or column is seen in steps of 1 /
/// ss of a pixel, which moved a face-on marker's corners together by up to a tenth of a
/// pixel; here in steps of 1 / ss^2. For odd `ss` the middle sample is the centre ray.
fn sample_offset(ss: usize, sx: usize, sy: usize) -> (f32, f32) {
    let n = (ss * ss) as f32;
    (((sx * ss + sy) as f32 + 0.5) / n, ((sy * ss + sx) as f32 + 0.5) / n)
}

/// Per pixel, what its centre ray gave: radiance, what it met, the relief hit's parameter.
type Centres<'a> = (&'a [f32], &'a [Tag], &'a [f32]);

/// One frame's ray casting, in two passes over the image.
struct Pass<'a> {
    shade: &'a Shader<'a>,
    rays: &'a RayTable,
    boxes: &'a [PadBox],
    body_box: PadBox,
    post: bool,
}

impl Pass<'_> {
    /// The ray through each pixel's centre: its radiance, and what it met.
    fn centres(&self, radiance: &mut [f32], tags: &mut [Tag], relief_t: &mut [f32]) {
        let w = self.rays.width();
        let backdrop = self.shade.backdrop();
        let rows = radiance.par_chunks_mut(w).zip(tags.par_chunks_mut(w));
        rows.zip(relief_t.par_chunks_mut(w)).enumerate().for_each(|(y, ((row, tag), rt))| {
            let (yc, mut local) = (y as f64, [PadBox::EMPTY; ROW_PADS]);
            if !self.post && !self.body_box.spans_row(yc) {
                row.fill(backdrop);
                tag.fill(Tag::BACKDROP);
                rt.fill(f32::NAN);
                return;
            }
            let row_boxes = row_pads(self.boxes, yc, &mut local);
            // The last surface hit: the relief's march starts near it on the next ray.
            let mut hint: Option<SurfaceHit> = None;
            for (x, ((v, t), rt)) in row.iter_mut().zip(tag.iter_mut()).zip(rt).enumerate() {
                let xc = x as f64;
                (*v, *t) = if !self.post && !self.body_box.spans(xc, yc) {
                    (backdrop, Tag::BACKDROP)
                } else {
                    let ray = self.rays.centre(x, y);
                    let (v, t, hit) =
                        self.shade.radiance(&ray, hint.as_ref(), pads_at(row_boxes, xc));
                    // A miss (past the limb) predicts nothing: the rays after it in the row
                    // skip the neighbour's plane, which could only fail, and march.
                    hint = hit;
                    (v, t)
                };
                *rt = match (hint, *t == Tag::SURFACE) {
                    (Some(h), true) => h.t as f32,
                    _ => f32::NAN,
                };
            }
        });
    }

    /// The mean of `ss` x `ss` rays over each pixel that `needs_samples`; the others keep
    /// their centre ray.
    fn supersample(&self, ss: usize, contrast: f32, centres: Centres, out: &mut [f32]) {
        let (w, (centre, tags, relief_t)) = (self.rays.width(), centres);
        let odd = ss % 2 == 1;
        out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            let (yc, mut local) = (y as f64, [PadBox::EMPTY; ROW_PADS]);
            let row_boxes = row_pads(self.boxes, yc, &mut local);
            let mut hint = None;
            for (x, v) in row.iter_mut().enumerate() {
                let (i, xc) = (y * w + x, x as f64);
                // Outside the body's box (its margin included) everything is backdrop.
                if (!self.post && !self.body_box.spans(xc, yc))
                    || !needs_samples(centre, tags, w, x, y, contrast)
                {
                    *v = centre[i];
                    // A hit pixels away predicts nothing (its tangent plane can meet the
                    // surface behind a crest): the next supersampled pixel marches afresh.
                    hint = None;
                    continue;
                }
                if hint.is_none() && relief_t[i].is_finite() {
                    // A run of supersampled pixels starts from its first centre's hit.
                    hint = self.shade.relief_hit(&self.rays.centre(x, y), relief_t[i]);
                }
                let mut sum = 0.0f32;
                for sy in 0..ss {
                    for sx in 0..ss {
                        if odd && 2 * sx + 1 == ss && 2 * sy + 1 == ss {
                            // The centre ray is one of the samples: pass 1 cast it.
                            sum += centre[i];
                            continue;
                        }
                        let (fx, fy) = sample_offset(ss, sx, sy);
                        let ray = self.rays.ray(x, y, fx, fy);
                        let (v, _, hit) =
                            self.shade.radiance(&ray, hint.as_ref(), pads_at(row_boxes, xc));
                        // A pixel's samples zig-zag across its edge: past a miss, the last hit
                        // (a fraction of a pixel away) still predicts the next sample's.
                        hint = hit.or(hint);
                        sum += v;
                    }
                }
                *v = sum / (ss * ss) as f32;
            }
        });
    }
}

impl Renderer {
    pub fn new(
        camera: &Camera,
        body: &Body,
        body_config: &BodyConfig,
        markers: Vec<MarkerBitmap>,
        params: &RenderConfig,
        light_ref_m: f64,
    ) -> Result<Self, RenderError> {
        if markers.len() != body.pads.len() {
            return Err(RenderError::Markers { got: markers.len(), want: body.pads.len() });
        }
        let rays = RayTable::new(camera)?;
        let n = rays.width() * rays.height();
        let features = Features::new(body_config, params);
        Ok(Renderer {
            camera: camera.clone(),
            rays,
            body: body.clone(),
            markers,
            albedo: AlbedoMap::new(body_config, params, &features),
            // The body's relief when it carries one (baked once), else the config's.
            relief: body
                .relief
                .clone()
                .or_else(|| Relief::from_config(body_config, params, &body.pads).map(Arc::new)),
            shadow: None,
            params: params.clone(),
            light_ref_m,
            radiance: vec![0.0; n],
            blurred: vec![0.0; n],
            refined: vec![0.0; n],
            tags: vec![Tag::BACKDROP; n],
            centre_t: vec![f32::NAN; n],
            boxes: Vec::with_capacity(body.pads.len()),
            body_box: PadBox::EMPTY,
        })
    }

    pub fn width(&self) -> usize {
        self.rays.width()
    }

    pub fn height(&self) -> usize {
        self.rays.height()
    }

    /// Render one Mono8 frame into `out` (width x height bytes, row-major): an ordinary byte
    /// buffer, or uninitialized memory such as a loaned shared-memory sample, every byte of
    /// which is written when this returns `Ok`.
    pub fn render<P: OutPixel>(&mut self, scene: &Scene, out: &mut [P]) -> Result<(), RenderError> {
        let (w, h) = (self.width(), self.height());
        if out.len() != w * h {
            return Err(RenderError::Buffer { got: out.len(), want: w * h, width: w, height: h });
        }
        self.cull(&scene.pose);
        if let Some(relief) = &self.relief {
            if self.shadow.as_ref().is_none_or(|(at, _)| *at != scene.light_body) {
                let map = relief.shadow_map(&scene.light_body, self.params.relief.light_radius_m);
                self.shadow = Some((scene.light_body, map));
            }
        }
        // The scaled sphere every surface hit lies in (the bare ellipsoid's, or the relief's).
        let top = self.relief.as_ref().map_or(0.0, |r| r.top());
        let r_cb = scene.pose.q.to_rotation_matrix().into_inner().transpose();
        let shade = Shader {
            relief: self.relief.as_deref().zip(self.shadow.as_ref().map(|(_, m)| m)),
            r_cb,
            scene,
            body: &self.body,
            markers: &self.markers,
            albedo: &self.albedo,
            params: &self.params,
            light_ref_m: self.light_ref_m,
            gain: (self.params.exposure_dn * self.params.gain) as f32,
            inv_axes2: self.body.ellipsoid.semi_axes.map(|a| 1.0 / (a * a)),
            shell: Shell::new(&r_cb, &scene.pose.p, &self.body.ellipsoid.semi_axes, top),
        };
        let pass = Pass {
            shade: &shade,
            rays: &self.rays,
            boxes: &self.boxes,
            body_box: self.body_box,
            post: self.params.post_in_view,
        };
        pass.centres(&mut self.radiance, &mut self.tags, &mut self.centre_t);
        let ss = self.params.supersample.max(1) as usize;
        if ss > 1 {
            let contrast = self.params.supersample_contrast_dn as f32;
            let centre = (&self.radiance[..], &self.tags[..], &self.centre_t[..]);
            pass.supersample(ss, contrast, centre, &mut self.refined);
            std::mem::swap(&mut self.radiance, &mut self.refined);
        }
        let sigma = self.params.defocus_sigma_px as f32;
        if sigma > 0.0 {
            gaussian_blur(&mut self.radiance, &mut self.blurred, w, sigma);
        }
        let src = &self.radiance;
        let shot = (255.0 * self.params.gain / self.params.full_well_e) as f32;
        let read2 = (self.params.read_noise_dn * self.params.read_noise_dn) as f32;
        let key =
            noise::splitmix64(scene.seed) ^ noise::splitmix64(scene.frame.wrapping_add(0x5eed));
        out.par_chunks_mut(w).zip(src.par_chunks(w)).enumerate().for_each(|(y, (o, s))| {
            let mut draws = noise::RowNormals::new(key, y);
            for (o, &signal) in o.iter_mut().zip(s) {
                // Shot noise (Poisson in electrons, Gaussian at these counts) plus read noise.
                let sd = (signal.max(0.0) * shot + read2).sqrt();
                let v = signal + sd * draws.draw();
                // Round half up by truncation (v + 0.5 >= 0 after the clamp): no libm call.
                *o = P::from_u8((v + 0.5).clamp(0.0, 255.0) as u8);
            }
        });
        Ok(())
    }

    /// Image-space bounding boxes of the pads facing the camera (a 2 px margin covers the
    /// supersamples and the distortion's curvature between corners).
    fn cull(&mut self, pose: &Pose) {
        self.boxes.clear();
        let full = PadBox {
            pad: 0,
            x0: -1.0,
            x1: self.width() as f64,
            y0: -1.0,
            y1: self.height() as f64,
        };
        // The body's box: the silhouette of a sphere around it, bounded through the ray table's
        // field (a point outside the model's field could fold back, so such poses get the full
        // image). The sphere's radius covers the ellipsoid and the pads floating above it.
        let relief = self.relief.as_ref().map_or(0.0, |r| r.top());
        let radius = self.body.ellipsoid.semi_axes.max() * (1.0 + relief)
            + self.body.pads.iter().map(|p| p.pad_side).fold(0.0, f64::max);
        self.body_box = self.sphere_box(pose, radius).unwrap_or(full);
        for (i, pad) in self.body.pads.iter().enumerate() {
            if pad.normal.dot(&(pose.p - pad.center)) <= 0.0 {
                continue;
            }
            let h = pad.pad_side / 2.0;
            let corners = [(-h, -h), (h, -h), (h, h), (-h, h)]
                .map(|(a, b)| pad.center + a * pad.u + b * pad.v);
            let pixels = corners.map(|c| self.camera.project(&pose.to_camera(&c)));
            let b = if let [Some(a), Some(b), Some(c), Some(d)] = pixels {
                let (xs, ys) = ([a.x, b.x, c.x, d.x], [a.y, b.y, c.y, d.y]);
                let lo = |v: [f64; 4]| v.into_iter().fold(f64::INFINITY, f64::min);
                let hi = |v: [f64; 4]| v.into_iter().fold(f64::NEG_INFINITY, f64::max);
                PadBox {
                    pad: i,
                    x0: lo(xs) - 2.0,
                    x1: hi(xs) + 2.0,
                    y0: lo(ys) - 2.0,
                    y1: hi(ys) + 2.0,
                }
            } else {
                // Partly outside the model's field: test it everywhere rather than miss it.
                PadBox { pad: i, ..full }
            };
            self.boxes.push(b);
        }
    }
}

/// What the renderer writes a pixel into: a byte, or a byte of uninitialized memory (a
/// loaned sample). Writing through either keeps it initialized, so no cast is needed.
pub trait OutPixel: Send {
    fn from_u8(v: u8) -> Self;
}

impl OutPixel for u8 {
    fn from_u8(v: u8) -> Self {
        v
    }
}

impl OutPixel for MaybeUninit<u8> {
    fn from_u8(v: u8) -> Self {
        MaybeUninit::new(v)
    }
}

impl Renderer {
    /// Image box of a sphere of `radius` about the body origin: its silhouette is a cone of
    /// half-angle asin(r / d) about the line of sight; the box of that cone's 8 extreme rays,
    /// projected, plus a 2 px margin. `None` when the cone reaches behind the camera or out of
    /// the model's field.
    fn sphere_box(&self, pose: &Pose, radius: f64) -> Option<PadBox> {
        let c = pose.to_camera(&Vector3::zeros());
        let d = c.norm();
        if d <= radius * 1.01 {
            return None;
        }
        let axis = c / d;
        let half = (radius / d).asin() * 1.02;
        let e1 =
            axis.cross(&if axis.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() }).normalize();
        let e2 = axis.cross(&e1);
        let (mut x0, mut x1, mut y0, mut y1) =
            (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
        for k in 0..16 {
            let phi = k as f64 * std::f64::consts::TAU / 16.0;
            // Rays at the cone's edge; 16 of them, widened by 1/cos(pi/16) to bound the circle.
            let off = (half.tan() / (std::f64::consts::PI / 16.0).cos())
                * (phi.cos() * e1 + phi.sin() * e2);
            let ray = axis + off;
            if ray.z <= 0.0 {
                return None;
            }
            let p = self.camera.project(&ray)?;
            x0 = x0.min(p.x);
            x1 = x1.max(p.x);
            y0 = y0.min(p.y);
            y1 = y1.max(p.y);
        }
        Some(PadBox { pad: 0, x0: x0 - 2.0, x1: x1 + 2.0, y0: y0 - 2.0, y1: y1 + 2.0 })
    }
}

struct Shader<'a> {
    /// Camera -> body rotation, R(q)^T.
    r_cb: Matrix3<f64>,
    scene: &'a Scene,
    body: &'a Body,
    markers: &'a [MarkerBitmap],
    albedo: &'a AlbedoMap,
    /// The relief and the shadow map of this frame's light.
    relief: Option<(&'a Relief, &'a SphereMap<f32>)>,
    params: &'a RenderConfig,
    light_ref_m: f64,
    gain: f32,
    /// 1 / semi_axes^2: the ellipsoid's normal is the gradient x / a^2.
    inv_axes2: Vector3<f64>,
    shell: Shell,
}

/// The body's bounding shell (the ellipsoid scaled by `1 + top`) as a quadric cone in the
/// camera frame: whether a camera ray can meet the surface, in a dozen products of the ray,
/// before it is carried into the body frame. Of a one-ray frame's 506k rays inside the
/// body's box, 366k pass beside it.
struct Shell {
    /// In the scaled space y = S x (S = 1 / semi_axes) a camera ray r runs along d = M r,
    /// M = S R_cb, from o = S p: it meets the sphere |y| = R iff o.d < 0 and
    /// (o.d)^2 >= |d|^2 (|o|^2 - R^2). Here o.d = a.r (a = M^T o) and |d|^2 = r^T G r.
    a: Vector3<f64>,
    g: Matrix3<f64>,
    /// |o|^2 - R^2; not positive when the camera is inside the shell (every ray may meet it).
    c: f64,
}

impl Shell {
    /// The shell seen from a camera at `p` (body frame) whose rays `r_cb` carries into the
    /// body frame.
    fn new(r_cb: &Matrix3<f64>, p: &Vector3<f64>, semi_axes: &Vector3<f64>, top: f64) -> Shell {
        let s = Matrix3::from_diagonal(&semi_axes.map(|a| 1.0 / a));
        let m = s * r_cb;
        let o = s * p;
        // A hair wider than the shell: a ray it rules out misses it beyond rounding.
        let r = (1.0 + top) * (1.0 + 1e-6);
        Shell { a: m.transpose() * o, g: m.transpose() * m, c: o.norm_squared() - r * r }
    }

    /// Whether the camera ray `r` may meet the shell (false: it surely passes beside).
    #[inline]
    fn may_meet(&self, r: &Vector3<f64>) -> bool {
        let b = self.a.dot(r);
        self.c <= 0.0 || (b < 0.0 && b * b >= self.c * r.dot(&(self.g * r)))
    }
}

impl Shader<'_> {
    /// Radiance (DN before noise) along one camera ray, testing only the listed pads, what
    /// it met, and the relief's hit. `hint`, a neighbouring ray's hit, predicts this one's.
    fn radiance(
        &self,
        ray_cam: &Vector3<f64>,
        hint: Option<&SurfaceHit>,
        pads: impl Iterator<Item = usize>,
    ) -> (f32, Tag, Option<SurfaceHit>) {
        let mut pads = pads.peekable();
        if !self.params.post_in_view && pads.peek().is_none() && !self.shell.may_meet(ray_cam) {
            return (self.backdrop(), Tag::BACKDROP, None);
        }
        let o = self.scene.pose.p;
        let d = self.r_cb * ray_cam;
        let mut relief_hit = None;
        let surface = match self.relief {
            Some((relief, _)) => {
                relief_hit = relief.intersect_from(&o, &d, hint);
                relief_hit.map(|h| h.t)
            }
            None => self.body.ellipsoid.intersect(&o, &d),
        };
        let mut best: Option<(f64, Hit)> = surface.map(|t| (t, Hit::Surface));
        for i in pads {
            if let Some(t) = self.body.pads[i].intersect(&o, &d) {
                // Pads win the tie at their tangent point (see Body::intersect), within the
                // relief march's tolerance.
                if best
                    .is_none_or(|(tb, hit)| t < tb || (hit == Hit::Surface && t < tb + PAD_TIE_M))
                {
                    best = Some((t, Hit::Pad(i)));
                }
            }
        }
        if self.params.post_in_view {
            if let Some(t) = post_hit(&o, &d, &self.scene.post_body) {
                if best.is_none_or(|(tb, _)| t < tb) {
                    let x = o + t * d;
                    let n = Vector3::new(
                        x.x - self.scene.post_body.x,
                        x.y - self.scene.post_body.y,
                        0.0,
                    )
                    .normalize();
                    return (self.shade(&x, &n, &d, POST_ALBEDO, 1.0), Tag::POST, relief_hit);
                }
            }
        }
        match best {
            None => (self.backdrop(), Tag::BACKDROP, relief_hit),
            Some((t, Hit::Surface)) => {
                let x = o + t * d;
                let v = match (self.relief, relief_hit) {
                    (Some((relief, shadow)), Some(hit)) => {
                        // The albedo, relief and shadow maps share one width: the hit's lookup
                        // serves all three.
                        let (n, l) = (relief.hit_normal(&hit), &hit.lookup);
                        self.shade(&x, &n, &d, self.albedo.at(l), shadow.at(l))
                    }
                    _ => {
                        let n = x.component_mul(&self.inv_axes2).normalize();
                        self.shade(&x, &n, &d, self.albedo.sample(&x), 1.0)
                    }
                };
                (v, Tag::SURFACE, relief_hit)
            }
            Some((t, Hit::Pad(i))) => {
                let x = o + t * d;
                let pad = &self.body.pads[i];
                let lit = self.relief.map_or(1.0, |(relief, shadow)| shadow.at(&relief.locate(&x)));
                let albedo = marker_albedo(pad, &self.markers[i], &x);
                (self.shade(&x, &pad.normal, &d, albedo, lit), Tag::pad(i), relief_hit)
            }
        }
    }

    /// The relief's hit of a camera ray at parameter `t` (found by an earlier march).
    fn relief_hit(&self, ray_cam: &Vector3<f64>, t: f32) -> Option<SurfaceHit> {
        let (relief, _) = self.relief?;
        Some(relief.hit_along(&self.scene.pose.p, &(self.r_cb * ray_cam), t as f64))
    }

    /// The matte black backdrop, lit diffusely.
    fn backdrop(&self) -> f32 {
        self.gain * BACKDROP * (self.params.ambient as f32 + self.scene.light_level as f32 * 0.5)
    }

    /// Lambertian with inverse-square falloff, ambient fill and optional Blinn-Phong; `lit`
    /// is the fraction of the panel not hidden by a cast shadow.
    fn shade(
        &self,
        x: &Vector3<f64>,
        n: &Vector3<f64>,
        view_dir: &Vector3<f64>,
        albedo: f32,
        lit: f32,
    ) -> f32 {
        let to_light = self.scene.light_body - x;
        let dist = to_light.norm();
        let l = to_light / dist;
        let falloff = (self.light_ref_m / dist).powi(2);
        let cos = n.dot(&l).max(0.0);
        let key = self.scene.light_level * falloff * lit as f64;
        let mut r = albedo as f64 * (self.params.ambient + key * cos);
        if self.params.specular > 0.0 && cos > 0.0 {
            let half = (l - view_dir).normalize();
            r += self.params.specular * key * n.dot(&half).max(0.0).powf(self.params.shininess);
        }
        self.gain * r as f32
    }
}

/// Albedo on a pad: the marker's cells inside `marker_side`, white quiet zone around them.
fn marker_albedo(pad: &Pad, m: &MarkerBitmap, x: &Vector3<f64>) -> f32 {
    let (a, b) = pad.local(x);
    let h = pad.marker_side / 2.0;
    if a.abs() >= h || b.abs() >= h {
        return WHITE;
    }
    let cell = pad.marker_side / m.side as f64;
    let col = (((a + h) / cell) as usize).min(m.side - 1);
    let row = (((b + h) / cell) as usize).min(m.side - 1);
    if m.cells[row * m.side + col] {
        WHITE
    } else {
        BLACK
    }
}

/// Nearest hit of a ray with a vertical (body z) cylinder through `c`.
fn post_hit(o: &Vector3<f64>, d: &Vector3<f64>, c: &Vector3<f64>) -> Option<f64> {
    let (ox, oy) = (o.x - c.x, o.y - c.y);
    let a = d.x * d.x + d.y * d.y;
    let b = ox * d.x + oy * d.y;
    let cc = ox * ox + oy * oy - POST_RADIUS * POST_RADIUS;
    let disc = b * b - a * cc;
    if a < 1e-12 || disc < 0.0 {
        return None;
    }
    let t = (-b - disc.sqrt()) / a;
    (t > 0.0).then_some(t)
}

/// Separable Gaussian blur of `img` in place, using `tmp` as the intermediate plane.
fn gaussian_blur(img: &mut [f32], tmp: &mut [f32], w: usize, sigma: f32) {
    let r = (3.0 * sigma).ceil() as isize;
    let mut k = [0.0f32; 128];
    let r = r.min(63);
    let norm: f32 = (-r..=r).map(|i| (-(i * i) as f32 / (2.0 * sigma * sigma)).exp()).sum();
    for i in -r..=r {
        k[(i + r) as usize] = (-(i * i) as f32 / (2.0 * sigma * sigma)).exp() / norm;
    }
    let h = img.len() / w;
    tmp.par_chunks_mut(w).zip(img.par_chunks(w)).for_each(|(o, s)| {
        for (x, v) in o.iter_mut().enumerate() {
            *v = (-r..=r)
                .map(|i| {
                    k[(i + r) as usize] * s[(x as isize + i).clamp(0, w as isize - 1) as usize]
                })
                .sum();
        }
    });
    let tmp = &*tmp;
    img.par_chunks_mut(w).enumerate().for_each(|(y, o)| {
        for (x, v) in o.iter_mut().enumerate() {
            *v = (-r..=r)
                .map(|i| {
                    k[(i + r) as usize]
                        * tmp[(y as isize + i).clamp(0, h as isize - 1) as usize * w + x]
                })
                .sum();
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    use std::path::Path;
    use testbed_config::Config;

    /// Every sample of a pixel has its own column and row of the ss^2 x ss^2 grid, so the share
    /// of samples on one side of an edge along a pixel row or column is its true share of the
    /// pixel to within half a step of 1 / ss^2 (on the regular grid, of 1 / ss); for odd ss the
    /// middle sample is the pixel's centre (pass 1's ray).
    #[test]
    fn samples_see_an_axis_aligned_edge_in_steps_of_one_over_ss_squared() {
        for ss in 2..=5usize {
            let n = ss * ss;
            let samples: Vec<(f32, f32)> =
                (0..ss).flat_map(|sy| (0..ss).map(move |sx| sample_offset(ss, sx, sy))).collect();
            for axis in 0..2 {
                let mut bins: Vec<usize> =
                    samples.iter().map(|&(x, y)| ([x, y][axis] * n as f32) as usize).collect();
                bins.sort_unstable();
                assert_eq!(bins, (0..n).collect::<Vec<_>>(), "ss {ss}, axis {axis}");
            }
            for k in 0..=1000 {
                let edge = k as f32 / 1000.0;
                let share = samples.iter().filter(|s| s.0 < edge).count() as f32 / n as f32;
                assert!((share - edge).abs() <= 0.5 / n as f32 + 1e-6, "ss {ss}, edge {edge}");
            }
            if ss % 2 == 1 {
                assert_eq!(sample_offset(ss, ss / 2, ss / 2), (0.5, 0.5));
            }
        }
    }

    /// The shell rules out only rays that miss the body (relief and bare ellipsoid alike), and
    /// most of those that do: it is what lets them skip the march, never a change of image.
    #[test]
    fn the_shell_rules_out_rays_that_miss_the_body_and_only_those() {
        let config =
            Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml")).unwrap();
        let body = Body::from_config(&config.body).unwrap();
        let relief =
            Relief::from_config(&config.body, &config.simulator.render, &body.pads).unwrap();
        let camera = Camera::from_config(&config.camera);
        let light = config.run.first_light();
        let axes = body.ellipsoid.semi_axes;
        for (rail, tt) in [(0.05, 0.0), (0.3, 30.0), (0.45, 200.0)] {
            let pose = crate::scene::scene(&config, rail, f64::to_radians(tt), &light, 1, 0).pose;
            let r_cb = pose.q.to_rotation_matrix().into_inner().transpose();
            for (top, bare) in [(relief.top(), false), (0.0, true)] {
                let shell = Shell::new(&r_cb, &pose.p, &axes, top);
                let (mut misses, mut ruled_out) = (0usize, 0usize);
                for v in (0..camera.height).step_by(3) {
                    for u in (0..camera.width).step_by(3) {
                        let ray = camera.ray(&nalgebra::Vector2::new(u as f64, v as f64)).unwrap();
                        let d = r_cb * ray;
                        let hit = if bare {
                            body.ellipsoid.intersect(&pose.p, &d)
                        } else {
                            relief.intersect(&pose.p, &d, None)
                        };
                        misses += usize::from(hit.is_none());
                        if !shell.may_meet(&ray) {
                            ruled_out += 1;
                            assert!(hit.is_none(), "rail {rail}, tt {tt}: ({u}, {v}) hits");
                        }
                    }
                }
                // The shell is the body's bounding ellipsoid: beside the limb of a body that
                // fills a good part of the image most misses are ruled out.
                assert!(
                    ruled_out as f64 >= 0.8 * misses as f64 && misses > 1000,
                    "rail {rail}, tt {tt}, bare {bare}: {ruled_out} of {misses} misses"
                );
            }
        }
    }
}
