//! Where an estimator stopped: its last published estimate (state, the full covariance, the
//! frame it belongs to, and how many it had published), as JSON. The supervisor writes one
//! from the estimates it receives, so a restarted estimate daemon (or a resumed run) goes on
//! from it instead of from the initial prior.

use std::path::Path;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use testbed_estimator::estimator::{Belief, FrameMeta};
use testbed_ipc_types::{PoseEstimate, WirePose};

use crate::wire;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Checkpoint {
    /// The frame of the estimate: sequence number, station, capture stamp, the stage's pose.
    pub seq: u64,
    pub station: u32,
    pub captured_ns: u64,
    pub stage_p: [f64; 3],
    pub stage_q: [f64; 4],
    /// The estimate: position, velocity, attitude (w, x, y, z), and the 9 x 9 error-state
    /// covariance row-major.
    pub p: [f64; 3],
    pub v: [f64; 3],
    pub q: [f64; 4],
    pub covariance: Vec<f64>,
    /// The index the next published estimate takes (`PoseEstimate::index`).
    pub next_index: u64,
}

impl Checkpoint {
    pub fn of(e: &PoseEstimate) -> Self {
        let h = &e.header;
        Checkpoint {
            seq: h.seq,
            station: h.station,
            captured_ns: h.stamps.captured_ns,
            stage_p: h.truth.p,
            stage_q: h.truth.q,
            p: e.estimate.p,
            v: e.velocity,
            q: e.estimate.q,
            covariance: e.covariance.to_vec(),
            next_index: e.index + 1,
        }
    }

    /// The estimate as the filter holds it, and the frame it belongs to.
    pub fn belief(&self) -> (Belief, FrameMeta) {
        let mut e = PoseEstimate {
            estimate: WirePose { p: self.p, q: self.q },
            velocity: self.v,
            ..PoseEstimate::default()
        };
        e.covariance.copy_from_slice(&self.covariance);
        e.header.seq = self.seq;
        e.header.station = self.station;
        e.header.stamps.captured_ns = self.captured_ns;
        e.header.truth = WirePose { p: self.stage_p, q: self.stage_q };
        (wire::belief(&e), wire::frame_meta(&e.header))
    }

    /// Written whole or not at all (a temporary file renamed into place).
    pub fn write(&self, path: &Path) -> Result<()> {
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_string_pretty(self)? + "\n")
            .with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
    }

    /// Read and check: every value finite, a full covariance.
    pub fn read(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let c: Checkpoint = serde_json::from_str(&text)
            .with_context(|| format!("{}: not an estimator checkpoint", path.display()))?;
        c.check().with_context(|| format!("{}", path.display()))?;
        Ok(c)
    }

    fn check(&self) -> Result<()> {
        if self.covariance.len() != 81 {
            bail!("covariance: {} values, 81 expected (9 x 9)", self.covariance.len());
        }
        let values = [&self.stage_p[..], &self.stage_q, &self.p, &self.v, &self.q];
        if let Some(x) =
            values.iter().flat_map(|v| v.iter()).chain(&self.covariance).find(|x| !x.is_finite())
        {
            bail!("a value is not finite ({x})");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_checkpoint_gives_back_the_estimate_it_was_taken_from() {
        let mut e = PoseEstimate::default();
        e.header.seq = 41;
        e.header.station = 2;
        e.header.stamps.captured_ns = 1_500_000_000;
        e.header.truth = WirePose { p: [0.0, 0.0, -0.4], q: [1.0, 0.0, 0.0, 0.0] };
        e.estimate = WirePose { p: [0.001, -0.002, -0.401], q: [0.0, 1.0, 0.0, 0.0] };
        e.velocity = [1e-4, 0.0, -2e-4];
        for (k, c) in e.covariance.iter_mut().enumerate() {
            *c = if k % 10 == 0 { 1e-6 * (1 + k) as f64 } else { 1e-9 };
        }
        e.index = 99;
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("estimate.checkpoint.json");
        Checkpoint::of(&e).write(&path).unwrap();
        let c = Checkpoint::read(&path).unwrap();
        assert_eq!(c.next_index, 100);
        let (belief, frame) = c.belief();
        assert_eq!(belief, wire::belief(&e));
        assert_eq!(frame, wire::frame_meta(&e.header));
        // A damaged one is refused, naming the file.
        std::fs::write(&path, std::fs::read_to_string(&path).unwrap().replace("1e-9", "NaN"))
            .unwrap();
        let err = format!("{:#}", Checkpoint::read(&path).unwrap_err());
        assert!(err.contains("estimate.checkpoint.json"), "{err}");
    }
}
