//! Data association on the natural path: which map landmark a keypoint is.
//!
//! With a prior (the filter's estimate carried to this frame): predict which landmarks face
//! the camera and fall in the image, each with a search window from the predicted innovation
//! covariance `S = H P H^T + R`, and match descriptors inside it (Lowe's ratio test, then one
//! landmark per keypoint). Without one: match against the whole map and let PnP with RANSAC
//! sort the matches (`testbed_vision::pnp`). The filter's chi-square gate is the last check.

use nalgebra::{Matrix2, Vector2, Vector3};

use crate::mekf::Mat9;
use testbed_config::AssociationConfig;
use testbed_scene::body::{Body, Hit};
use testbed_scene::camera::Camera;
use testbed_scene::ellipsoid::Ellipsoid;
use testbed_scene::geometry::Pose;
use testbed_scene::landmarks::{visibility, Landmark, LandmarkMap, Visibility};
use testbed_scene::lighting::Shadows;
use testbed_scene::natural_map::{hamming, Descriptor};

/// A keypoint of this frame: sub-pixel position and ORB descriptor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Feature {
    pub pixel: Vector2<f64>,
    pub descriptor: Descriptor,
}

/// A landmark predicted in view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Predicted {
    pub id: u32,
    pub pixel: Vector2<f64>,
    /// Search radius (px): `window_sigma` sigmas of the largest axis of `S`, clamped.
    pub window_px: f64,
    /// The same radius before clamping: how much the prior really knows.
    pub raw_window_px: f64,
}

/// The visibility prediction of one frame. `visible` face the camera within the incidence
/// limit, project inside the image, are not hidden by the body and (given the light) are lit;
/// every other landmark of
/// the map is `not_predicted` (back-facing, occluded, out of view or in shadow).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Prediction {
    pub visible: Vec<Predicted>,
    pub not_predicted: u32,
}

impl Prediction {
    /// The prior is too weak to guide matching when the typical window exceeds `max_px`.
    pub fn too_uncertain(&self, max_px: f64) -> bool {
        let mut w: Vec<f64> = self.visible.iter().map(|p| p.raw_window_px).collect();
        if w.is_empty() {
            return false;
        }
        let mid = w.len() / 2;
        let (_, median, _) = w.select_nth_unstable_by(mid, f64::total_cmp);
        *median > max_px
    }
}

/// Where a pixel's ray from `pose` lands on the body.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Cast {
    /// The ray misses the body.
    Miss,
    /// On a marker pad, or within `margin_m` of one: the fiducials are not natural features.
    Marker,
    /// On the bare surface, seen more obliquely than the limit.
    Oblique,
    /// A surface point (body frame) and its outward normal.
    Surface(Vector3<f64>, Vector3<f64>),
}

pub fn cast(
    camera: &Camera,
    body: &Body,
    pose: &Pose,
    pixel: &Vector2<f64>,
    margin_m: f64,
    max_incidence_rad: f64,
) -> Cast {
    let Some(ray) = camera.ray(pixel) else { return Cast::Miss };
    let dir = (pose.q.inverse() * ray).normalize();
    let Some((t, hit)) = body.intersect(&pose.p, &dir) else { return Cast::Miss };
    if let Hit::Pad(_) = hit {
        return Cast::Marker;
    }
    let x = pose.p + t * dir;
    let near_pad = body.pads.iter().any(|pad| {
        let (a, b) = pad.local(&x);
        let reach = pad.pad_side / 2.0 + margin_m;
        a.abs() <= reach && b.abs() <= reach && (x - pad.center).dot(&pad.normal).abs() < reach
    });
    if near_pad {
        return Cast::Marker;
    }
    let n = body.normal(&x);
    if -n.dot(&dir) < max_incidence_rad.cos() {
        return Cast::Oblique;
    }
    Cast::Surface(x, n)
}

/// The pixel noise of a natural landmark seen at `depth` (m): detector noise plus the map's
/// position error projected (`f sigma_map / depth`).
pub fn landmark_sigma_px(camera: &Camera, sigma_px: f64, map_sigma_m: f64, depth: f64) -> f64 {
    let s_map = camera.fx.max(camera.fy) * map_sigma_m / depth.max(1e-3);
    (sigma_px * sigma_px + s_map * s_map).sqrt()
}

/// Which of `landmarks` are in view from the prior `pose`, with their search windows. With
/// `shadows`, a landmark in shadow is not predicted (nobody looks for it, so it is not missed).
#[allow(clippy::too_many_arguments)]
pub fn predict<'a>(
    camera: &Camera,
    ellipsoid: &Ellipsoid,
    landmarks: impl IntoIterator<Item = &'a Landmark>,
    pose: &Pose,
    cov: &Mat9,
    sigma_px: f64,
    cfg: &AssociationConfig,
    max_incidence_rad: f64,
    margin_px: f64,
    shadows: Option<&Shadows>,
) -> Prediction {
    let mut out = Prediction::default();
    for l in landmarks {
        let (vis, _) = visibility(camera, ellipsoid, pose, l, max_incidence_rad, margin_px);
        // (The shadow march only for landmarks in view: most of the map is not.)
        let lit = || shadows.is_none_or(|s| s.lit(&l.position));
        let obs = (vis == Visibility::Visible && lit())
            .then(|| camera.observe(pose, &l.position))
            .flatten();
        let Some(o) = obs else {
            out.not_predicted += 1;
            continue;
        };
        let s_px = landmark_sigma_px(camera, sigma_px, cfg.map_sigma_m, o.depth);
        let s = o.h * cov * o.h.transpose() + Matrix2::identity() * (s_px * s_px);
        let largest = s.symmetric_eigenvalues().max().max(0.0);
        let raw = cfg.window_sigma * largest.sqrt();
        out.visible.push(Predicted {
            id: l.id,
            pixel: o.pixel,
            window_px: raw.clamp(cfg.min_window_px, cfg.max_window_px),
            raw_window_px: raw,
        });
    }
    out
}

/// Best and second-best Hamming distance, and the best's index.
fn two_best(
    d: &Descriptor,
    candidates: impl Iterator<Item = (usize, Descriptor)>,
) -> Option<(usize, u32, u32)> {
    let mut best: Option<(usize, u32)> = None;
    let mut second = u32::MAX;
    for (i, c) in candidates {
        let h = hamming(d, &c);
        match best {
            Some((_, b)) if h >= b => second = second.min(h),
            _ => {
                if let Some((_, b)) = best {
                    second = b;
                }
                best = Some((i, h));
            }
        }
    }
    best.map(|(i, b)| (i, b, second))
}

fn passes(best: u32, second: u32, cfg: &AssociationConfig) -> bool {
    best <= cfg.max_hamming && (second == u32::MAX || (best as f64) < cfg.ratio * second as f64)
}

/// Keep one pairing per keypoint and per landmark, the closest in descriptor space.
fn unique(mut pairs: Vec<(usize, u32, u32)>) -> Vec<(usize, u32)> {
    pairs.sort_by_key(|&(_, _, h)| h);
    let mut kp_used = std::collections::HashSet::new();
    let mut lm_used = std::collections::HashSet::new();
    pairs
        .into_iter()
        .filter(|&(k, id, _)| kp_used.insert(k) && lm_used.insert(id))
        .map(|(k, id, _)| (k, id))
        .collect()
}

/// Guided matching: each predicted landmark against the keypoints inside its window.
/// `descriptors[id]` is landmark `id`'s. Returns (keypoint index, landmark id).
pub fn guided_match(
    features: &[Feature],
    predicted: &[Predicted],
    descriptors: &[Descriptor],
    cfg: &AssociationConfig,
) -> Vec<(usize, u32)> {
    // Bucket the keypoints on a coarse grid so a window visits only its neighbourhood.
    const CELL: f64 = 32.0;
    let key = |p: &Vector2<f64>| ((p.x / CELL).floor() as i64, (p.y / CELL).floor() as i64);
    let mut grid: std::collections::HashMap<(i64, i64), Vec<usize>> =
        std::collections::HashMap::new();
    for (i, f) in features.iter().enumerate() {
        grid.entry(key(&f.pixel)).or_default().push(i);
    }
    let mut pairs = Vec::new();
    for p in predicted {
        let Some(d) = descriptors.get(p.id as usize) else { continue };
        let r = p.window_px;
        let (x0, y0) = key(&(p.pixel - Vector2::new(r, r)));
        let (x1, y1) = key(&(p.pixel + Vector2::new(r, r)));
        let inside = (x0..=x1)
            .flat_map(|x| (y0..=y1).map(move |y| (x, y)))
            .filter_map(|c| grid.get(&c))
            .flatten()
            .copied()
            .filter(|&i| (features[i].pixel - p.pixel).norm() <= r)
            .map(|i| (i, features[i].descriptor));
        if let Some((i, best, second)) = two_best(d, inside) {
            if passes(best, second, cfg) {
                pairs.push((i, p.id, best));
            }
        }
    }
    unique(pairs)
}

/// Matching without a prior: every keypoint against every landmark of `map` (ratio test over
/// all of them). `descriptors[id]` is landmark `id`'s. Expect outliers; PnP with RANSAC
/// decides.
pub fn global_match(
    features: &[Feature],
    map: &LandmarkMap,
    descriptors: &[Descriptor],
    cfg: &AssociationConfig,
) -> Vec<(usize, u32)> {
    let candidates =
        || map.iter().filter_map(|l| descriptors.get(l.id as usize).map(|d| (l.id as usize, *d)));
    let pairs = features
        .iter()
        .enumerate()
        .filter_map(|(k, f)| {
            let (id, best, second) = two_best(&f.descriptor, candidates())?;
            passes(best, second, cfg).then_some((k, id as u32, best))
        })
        .collect();
    unique(pairs)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> AssociationConfig {
        AssociationConfig {
            ratio: 0.8,
            max_hamming: 64,
            window_sigma: 3.0,
            min_window_px: 4.0,
            max_window_px: 150.0,
            map_sigma_m: 0.0,
            truth_tolerance_m: 0.002,
        }
    }

    fn desc(seed: u8) -> Descriptor {
        let mut d = [0u8; 32];
        for (i, b) in d.iter_mut().enumerate() {
            *b = (seed as u32 * 73 + i as u32 * 151).wrapping_mul(2_654_435_761) as u8
                ^ seed.rotate_left(i as u32);
        }
        d
    }

    #[test]
    fn guided_matching_respects_windows_ratio_and_uniqueness() {
        let map = [desc(1), desc(2), desc(3)];
        let at = |x: f64, y: f64| Vector2::new(x, y);
        let (mut five, mut six) = (desc(1), desc(1));
        five[0] ^= 0b1_1111; // 5 bits off landmark 0's descriptor
        six[1] ^= 0b11_1111; // 6 bits off
        let features = vec![
            Feature { pixel: at(100.0, 100.0), descriptor: five },
            Feature { pixel: at(400.0, 100.0), descriptor: desc(2) }, // far outside 1's window
            Feature { pixel: at(103.0, 100.0), descriptor: six },
        ];
        let predicted = vec![
            Predicted { id: 0, pixel: at(101.0, 100.0), window_px: 5.0, raw_window_px: 5.0 },
            Predicted { id: 1, pixel: at(200.0, 100.0), window_px: 5.0, raw_window_px: 5.0 },
        ];
        // Landmark 0 sees two candidates, 5 and 6 bits off: 5/6 > 0.8, the ratio test refuses
        // the ambiguity.
        assert!(guided_match(&features, &predicted, &map, &cfg()).is_empty());
        let mut c = cfg();
        c.ratio = 1.0;
        // Without the ratio test the closer one wins; landmark 1 finds nothing in its window.
        assert_eq!(guided_match(&features, &predicted, &map, &c), vec![(0, 0)]);
        // Globally, the keypoint far away is landmark 1; the two near landmark 0 both prefer
        // it, and only the closer descriptor keeps it.
        let all = LandmarkMap::new(
            (0..3)
                .map(|id| Landmark {
                    id,
                    marker: None,
                    position: Vector3::zeros(),
                    normal: Vector3::z(),
                })
                .collect(),
        )
        .unwrap();
        let g = global_match(&features, &all, &map, &c);
        assert!(g.contains(&(1, 1)) && g.contains(&(0, 0)) && g.len() == 2, "{g:?}");
    }

    #[test]
    fn two_best_tracks_the_runner_up() {
        let d = desc(9);
        let mut a = d;
        a[0] ^= 1;
        let mut b = d;
        b[1] ^= 0b11;
        assert_eq!(two_best(&d, [(0, b), (1, a), (2, desc(4))].into_iter()), Some((1, 1, 2)));
    }
}
