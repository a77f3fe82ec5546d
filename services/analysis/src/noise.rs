//! Pixel noise measured, not guessed (calibration step 3): from many frames of a parked stage,
//! each landmark's standard deviation of u and v, and the pooled per-axis value that
//! `estimator.sigma_pixel` means.

use std::collections::BTreeMap;

/// Landmarks seen in fewer than this fraction of the frames are left out (their spread would
/// rest on a handful of samples, and flickering detections are not noise).
pub const MIN_SEEN: f64 = 0.8;

/// Every detection of each landmark over a set of frames at rest.
#[derive(Debug, Clone, Default)]
pub struct Tracks {
    frames: u32,
    by_id: BTreeMap<u32, (Vec<f64>, Vec<f64>)>,
}

impl Tracks {
    /// One frame's detections (landmark id, u, v).
    pub fn add_frame(&mut self, detections: impl IntoIterator<Item = (u32, f64, f64)>) {
        self.frames += 1;
        for (id, u, v) in detections {
            let t = self.by_id.entry(id).or_default();
            t.0.push(u);
            t.1.push(v);
        }
    }

    pub fn frames(&self) -> u32 {
        self.frames
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct PixelNoise {
    /// Landmarks kept (seen in at least `MIN_SEEN` of the frames), and those left out.
    pub landmarks: usize,
    pub left_out: usize,
    /// Per-landmark spread `sqrt((sd_u^2 + sd_v^2) / 2)` (px): median, 90th percentile, max.
    pub median_px: f64,
    pub p90_px: f64,
    pub max_px: f64,
    /// The RMS of every kept landmark's u and v standard deviations (px): per axis, pooled.
    pub pooled_px: f64,
}

fn std_dev(x: &[f64]) -> f64 {
    let m = x.iter().sum::<f64>() / x.len() as f64;
    (x.iter().map(|a| (a - m).powi(2)).sum::<f64>() / (x.len() as f64 - 1.0)).sqrt()
}

impl PixelNoise {
    /// `None` when no landmark was seen often enough.
    pub fn of(tracks: &Tracks) -> Option<PixelNoise> {
        let need = MIN_SEEN * tracks.frames as f64;
        let steady: Vec<(f64, f64)> = tracks
            .by_id
            .values()
            .filter(|(u, _)| u.len() >= 2 && u.len() as f64 >= need)
            .map(|(u, v)| (std_dev(u), std_dev(v)))
            .collect();
        if steady.is_empty() {
            return None;
        }
        let pooled = (steady.iter().map(|(su, sv)| su * su + sv * sv).sum::<f64>()
            / (2 * steady.len()) as f64)
            .sqrt();
        let mut per: Vec<f64> =
            steady.iter().map(|(su, sv)| ((su * su + sv * sv) / 2.0).sqrt()).collect();
        per.sort_by(f64::total_cmp);
        Some(PixelNoise {
            landmarks: steady.len(),
            left_out: tracks.by_id.len() - steady.len(),
            median_px: per[per.len() / 2],
            p90_px: per[(per.len() * 9 / 10).min(per.len() - 1)],
            max_px: per[per.len() - 1],
            pooled_px: pooled,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pooled_noise_is_the_rms_of_the_per_axis_spreads_and_rare_landmarks_are_left_out() {
        let mut t = Tracks::default();
        for k in 0..10 {
            let s = if k % 2 == 0 { 1.0 } else { -1.0 };
            // Landmark 1: u alternates +-1 (sd 1.054), v constant; landmark 2: both +-0.5.
            let mut frame = vec![(1, 100.0 + s, 50.0), (2, 10.0 + 0.5 * s, 20.0 - 0.5 * s)];
            if k == 0 {
                frame.push((3, 0.0, 0.0)); // seen once: left out
            }
            t.add_frame(frame);
        }
        let n = PixelNoise::of(&t).unwrap();
        assert_eq!((n.landmarks, n.left_out), (2, 1));
        let sd1 = (10.0f64 / 9.0).sqrt();
        let sd2 = 0.5 * sd1;
        let want = ((sd1 * sd1 + 2.0 * sd2 * sd2) / 4.0).sqrt();
        assert!((n.pooled_px - want).abs() < 1e-12, "{} vs {want}", n.pooled_px);
        assert!(PixelNoise::of(&Tracks::default()).is_none());
    }
}
