//! `testbed bench detect --frames DIR`: the fiducial detector on a recorded frames directory,
//! the whole frame searched at every frame against the prior-guided path
//! (`testbed_vision::guided`), in one process on the same frames. Each path feeds its own
//! filter, and the guided path's prior is its filter's prediction for the frame, as in the
//! pipeline. The two paths run back to back on each frame, in alternating order. Reported:
//! wall time and process CPU per frame (OpenCV's worker threads included), where the time
//! goes, how often the guided path searched and why, the corners of the markers both paths
//! found against each other, and the two filters' estimates against each other and the truth.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use nalgebra::Vector2;
use serde::Serialize;
use testbed_config::Config;
use testbed_estimator::estimator::{Estimator, FrameMeta, Model};
use testbed_pipeline::frames_dir::{self, IndexRow};
use testbed_pipeline::natural::Detection;
use testbed_scene::body::Body;
use testbed_vision::aruco::{DetectedMarker, Phases};
use testbed_vision::frame::borrow_mono8;
use testbed_vision::guided::{GuidedDetector, Path as DetectPath, Search};
use testbed_vision::Prior;

#[derive(Args)]
pub struct DetectBenchArgs {
    /// A frames directory (`testbed record`, `run --record`).
    #[arg(long)]
    pub frames: PathBuf,
    /// Passes over the frames (each pass starts both filters afresh).
    #[arg(long, default_value_t = 1)]
    pub passes: u32,
    /// Write the figures as JSON here (must not exist).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// One path: its detector, its filter and what it measured.
struct Lane {
    name: &'static str,
    detector: GuidedDetector,
    filter: Option<Estimator>,
    found: Vec<DetectedMarker>,
    wall_ms: Vec<f64>,
    cpu_ms: Vec<f64>,
    /// The wall times of the frames it searched whole.
    search_ms: Vec<f64>,
    phases: Phases,
    markers: usize,
    unrefined: u64,
    searches: BTreeMap<String, u32>,
    /// Per frame: the filter's position (m) and the truth's.
    positions: Vec<(nalgebra::Vector3<f64>, nalgebra::Vector3<f64>, u32)>,
    /// Per station: the squared corner errors against the truth's projection (px^2).
    corner_sq: BTreeMap<u32, Vec<f64>>,
}

/// Process CPU time (all threads) so far, in ms.
fn cpu_ms() -> f64 {
    // SAFETY: rusage is plain data, for which all zeroes is a valid value.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: getrusage(2) writes the struct it is given.
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) };
    let ms = |t: libc::timeval| t.tv_sec as f64 * 1e3 + t.tv_usec as f64 * 1e-3;
    ms(ru.ru_utime) + ms(ru.ru_stime)
}

impl Lane {
    fn new(name: &'static str, config: &Config, body: &Body) -> Result<Self> {
        Ok(Lane {
            name,
            detector: GuidedDetector::new(config, body)?,
            filter: None,
            found: Vec::new(),
            wall_ms: vec![],
            cpu_ms: vec![],
            search_ms: vec![],
            phases: Phases::default(),
            markers: 0,
            unrefined: 0,
            searches: BTreeMap::new(),
            positions: vec![],
            corner_sq: BTreeMap::new(),
        })
    }

    /// Detect one frame (timed), then update this lane's filter with what it found.
    fn step(
        &mut self,
        config: &Config,
        model: &Model,
        pixels: &[u8],
        row: &IndexRow,
        frame: &FrameMeta,
    ) -> Result<()> {
        let (w, h) = (row.width as usize, row.height as usize);
        let prior = self.filter.as_ref().map(|f| {
            let b = f.predict_to(frame);
            Prior { pose: b.state.pose(), cov: b.cov }
        });
        let (t, c) = (Instant::now(), cpu_ms());
        let path = {
            let mat = borrow_mono8(pixels, w, h)?;
            self.detector.detect(&mat, frame.station, prior.as_ref(), &mut self.found)?
        };
        self.wall_ms.push(t.elapsed().as_secs_f64() * 1e3);
        self.cpu_ms.push(cpu_ms() - c);
        self.phases.add(&self.detector.phases());
        self.markers += self.found.len();
        self.unrefined += self.detector.unrefined() as u64;
        if let DetectPath::Searched(why) = path {
            *self.searches.entry(search_name(why).into()).or_default() += 1;
            self.search_ms.extend(self.wall_ms.last());
        }
        let observed: Vec<(u32, Vector2<f64>)> = self
            .found
            .iter()
            .flat_map(|m| m.corners.iter().enumerate().map(move |(k, c)| (m.id * 4 + k as u32, *c)))
            .collect();
        let filter = self.filter.get_or_insert_with(|| {
            let source = config.estimator.initial.source;
            let at = (frame.seq, &frame.stage_pose);
            let initial =
                testbed_pipeline::estimate::initial(config, source, model, at, &observed, None);
            Estimator::new(model.clone(), initial)
        });
        let e = filter.step(frame, observed.iter().copied(), None).context("the filter failed")?;
        let truth = testbed_pipeline::wire::from_wire(&row.truth());
        self.positions.push((e.belief.state.p, truth.p, frame.station));
        let sq = self.corner_sq.entry(frame.station).or_default();
        for (id, px) in &observed {
            let seen = model.map.get(*id).and_then(|l| model.camera.observe(&truth, &l.position));
            sq.extend(seen.map(|o| (o.pixel - px).norm_squared()));
        }
        Ok(())
    }
}

fn search_name(why: Search) -> &'static str {
    match why {
        Search::NoPrior => "no prior",
        Search::NewStation => "new station",
        Search::Scheduled => "scheduled",
        Search::NothingTracked => "nothing tracked",
        Search::PriorTooWide => "prior too wide",
        Search::Lost(_) => "a marker lost",
    }
}

#[derive(Debug, Serialize)]
struct LaneFigures {
    path: &'static str,
    wall_p50_ms: f64,
    wall_p90_ms: f64,
    wall_max_ms: f64,
    cpu_mean_ms: f64,
    /// Mean per frame (ms): OpenCV's search and decoding, cornerSubPix, edge lines, id check.
    find_ms: f64,
    subpix_ms: f64,
    edges_ms: f64,
    verify_ms: f64,
    markers_per_frame: f64,
    unrefined_per_frame: f64,
    searched: BTreeMap<String, u32>,
    /// Wall time of a frame searched whole: median and largest (ms).
    search_p50_ms: f64,
    search_max_ms: f64,
}

#[derive(Debug, Serialize)]
struct StationFigures {
    station: u32,
    range_m: f64,
    /// The mean position error (mm) over the station's second half of frames, each path.
    whole_mm: f64,
    guided_mm: f64,
    /// The RMS of the corners used against the truth's projection (px), each path.
    whole_corner_rms_px: f64,
    guided_corner_rms_px: f64,
    /// The same over the corners of the markers both found.
    whole_shared_rms_px: f64,
    guided_shared_rms_px: f64,
}

#[derive(Debug, Serialize)]
struct DetectBench {
    frames: usize,
    passes: u32,
    search_every: u32,
    guide_max_px: f64,
    lanes: Vec<LaneFigures>,
    /// CPU per frame, whole frame over guided.
    cpu_speedup: f64,
    wall_p50_speedup: f64,
    /// Corners of the markers both paths found on a frame.
    corners_compared: usize,
    corner_diff_max_px: f64,
    corner_diff_p99_px: f64,
    /// Markers on a frame that one path found and the other did not.
    only_whole: usize,
    only_guided: usize,
    /// The largest distance between the two filters' positions on any frame (um).
    estimate_diff_max_um: f64,
    stations: Vec<StationFigures>,
}

fn quantile(v: &[f64], q: f64) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    v.get(((q * v.len() as f64).ceil() as usize).clamp(1, v.len().max(1)) - 1)
        .copied()
        .unwrap_or(f64::NAN)
}

impl Lane {
    fn figures(&self) -> LaneFigures {
        let n = self.wall_ms.len().max(1) as f64;
        let ms = |ns: u64| ns as f64 * 1e-6 / n;
        LaneFigures {
            path: self.name,
            wall_p50_ms: quantile(&self.wall_ms, 0.5),
            wall_p90_ms: quantile(&self.wall_ms, 0.9),
            wall_max_ms: quantile(&self.wall_ms, 1.0),
            cpu_mean_ms: self.cpu_ms.iter().sum::<f64>() / n,
            find_ms: ms(self.phases.find_ns),
            subpix_ms: ms(self.phases.subpix_ns),
            edges_ms: ms(self.phases.edges_ns),
            verify_ms: ms(self.phases.verify_ns),
            markers_per_frame: self.markers as f64 / n,
            unrefined_per_frame: self.unrefined as f64 / n,
            searched: self.searches.clone(),
            search_p50_ms: quantile(&self.search_ms, 0.5),
            search_max_ms: quantile(&self.search_ms, 1.0),
        }
    }
}

/// The corners of the markers both paths found: how far apart, and each path's squared error
/// against the truth's projection.
#[derive(Default)]
struct Shared {
    diffs: Vec<f64>,
    sq: (f64, f64),
    n: usize,
}

/// Compare the two paths' markers of one frame (`truth`: a landmark's true pixel); the
/// markers only the first and only the second found.
fn compare(
    a: &[DetectedMarker],
    b: &[DetectedMarker],
    truth: impl Fn(u32) -> Option<Vector2<f64>>,
    shared: &mut Shared,
) -> (usize, usize) {
    let only = |x: &[DetectedMarker], y: &[DetectedMarker]| {
        x.iter().filter(|m| !y.iter().any(|o| o.id == m.id)).count()
    };
    for m in a {
        let Some(o) = b.iter().find(|o| o.id == m.id) else { continue };
        for (k, (p, q)) in m.corners.iter().zip(&o.corners).enumerate() {
            shared.diffs.push((p - q).norm());
            if let Some(t) = truth(m.id * 4 + k as u32) {
                shared.sq.0 += (p - t).norm_squared();
                shared.sq.1 += (q - t).norm_squared();
                shared.n += 1;
            }
        }
    }
    (only(a, b), only(b, a))
}

pub fn run(config: &Config, args: &DetectBenchArgs) -> Result<()> {
    if let Some(out) = args.out.as_ref().filter(|o| o.exists()) {
        bail!("{}: already exists; choose another --out", out.display());
    }
    if config.detector.search_every <= 1 {
        bail!("detector.search_every is 1: the guided path would search every frame too");
    }
    let (w, h) = (config.camera.width_px, config.camera.height_px);
    let rows = frames_dir::check(&args.frames, w, h)?;
    let pixels: Vec<Vec<u8>> = rows
        .iter()
        .map(|r| {
            let mut px = vec![0u8; (w * h) as usize];
            frames_dir::read_png_into(&args.frames.join(&r.file), w, h, &mut px).map(|_| px)
        })
        .collect::<Result<_>>()?;
    let body = Body::from_config(&config.body)?;
    let model = Detection::Aruco.filter_model(config)?;
    let mut whole_config = config.clone();
    whole_config.detector.search_every = 1;
    let mut whole = Lane::new("whole frame", &whole_config, &body)?;
    let mut guided = Lane::new("guided", config, &body)?;
    let (mut only_whole, mut only_guided, mut estimate_diff) = (0, 0, 0.0f64);
    let mut shared: BTreeMap<u32, Shared> = BTreeMap::new();
    // Per station, each frame's position error of the two paths and the range.
    let mut errors: BTreeMap<u32, Vec<(f64, f64, f64)>> = BTreeMap::new();
    for _ in 0..args.passes.max(1) {
        whole.filter = None;
        guided.filter = None;
        for (i, (row, px)) in rows.iter().zip(&pixels).enumerate() {
            let frame = row.frame_meta();
            let lanes: [&mut Lane; 2] =
                if i % 2 == 0 { [&mut whole, &mut guided] } else { [&mut guided, &mut whole] };
            for lane in lanes {
                lane.step(config, &model, px, row, &frame)?;
            }
            let pose = testbed_pipeline::wire::from_wire(&row.truth());
            let truth = |id| {
                let l = model.map.get(id)?;
                model.camera.observe(&pose, &l.position).map(|o| o.pixel)
            };
            let shared = shared.entry(frame.station).or_default();
            let (a, b) = compare(&whole.found, &guided.found, truth, shared);
            (only_whole, only_guided) = (only_whole + a, only_guided + b);
            let (pw, truth, station) = *whole.positions.last().context("a whole-frame estimate")?;
            let (pg, _, _) = *guided.positions.last().context("a guided estimate")?;
            estimate_diff = estimate_diff.max((pw - pg).norm());
            let e = ((pw - truth).norm(), (pg - truth).norm(), truth.norm());
            errors.entry(station).or_default().push(e);
        }
    }
    let shared_rms = |station: u32| {
        let s = shared.get(&station);
        let n = s.map_or(1, |s| s.n.max(1)) as f64;
        s.map_or((f64::NAN, f64::NAN), |s| ((s.sq.0 / n).sqrt(), (s.sq.1 / n).sqrt()))
    };
    let rms = |lane: &Lane, station: u32| {
        let v = lane.corner_sq.get(&station).map_or(&[][..], Vec::as_slice);
        (v.iter().sum::<f64>() / v.len().max(1) as f64).sqrt()
    };
    let (fw, fg) = (whole.figures(), guided.figures());
    let diffs: Vec<f64> = shared.values().flat_map(|s| s.diffs.iter().copied()).collect();
    let report = DetectBench {
        frames: rows.len(),
        passes: args.passes.max(1),
        search_every: config.detector.search_every,
        guide_max_px: config.detector.guide_max_px,
        cpu_speedup: fw.cpu_mean_ms / fg.cpu_mean_ms,
        wall_p50_speedup: fw.wall_p50_ms / fg.wall_p50_ms,
        corners_compared: diffs.len(),
        corner_diff_max_px: quantile(&diffs, 1.0),
        corner_diff_p99_px: quantile(&diffs, 0.99),
        only_whole,
        only_guided,
        estimate_diff_max_um: estimate_diff * 1e6,
        stations: errors
            .into_iter()
            .map(|(station, e)| {
                let half = &e[e.len() / 2..];
                let mean = |f: fn(&(f64, f64, f64)) -> f64| {
                    half.iter().map(f).sum::<f64>() / half.len() as f64
                };
                StationFigures {
                    station,
                    range_m: mean(|e| e.2),
                    whole_mm: mean(|e| e.0) * 1e3,
                    guided_mm: mean(|e| e.1) * 1e3,
                    whole_corner_rms_px: rms(&whole, station),
                    guided_corner_rms_px: rms(&guided, station),
                    whole_shared_rms_px: shared_rms(station).0,
                    guided_shared_rms_px: shared_rms(station).1,
                }
            })
            .collect(),
        lanes: vec![fw, fg],
    };
    print(&report, &args.frames);
    if let Some(out) = &args.out {
        std::fs::write(out, serde_json::to_string_pretty(&report)? + "\n")
            .with_context(|| format!("writing {}", out.display()))?;
        println!("wrote {}", out.display());
    }
    Ok(())
}

fn print(r: &DetectBench, dir: &Path) {
    println!(
        "{} frames of {} x {} passes: whole frame at every frame against guided (search every {} \
         frames, guide up to {} px)",
        r.frames,
        dir.display(),
        r.passes,
        r.search_every,
        r.guide_max_px
    );
    println!("\n| per frame | {} | {} |\n|---|---|---|", r.lanes[0].path, r.lanes[1].path);
    let row = |what: &str, f: &dyn Fn(&LaneFigures) -> String| {
        println!("| {what} | {} | {} |", f(&r.lanes[0]), f(&r.lanes[1]));
    };
    row("wall p50 / p90 / max (ms)", &|l| {
        format!("{:.2} / {:.2} / {:.2}", l.wall_p50_ms, l.wall_p90_ms, l.wall_max_ms)
    });
    row("CPU, mean (ms)", &|l| format!("{:.2}", l.cpu_mean_ms));
    row("search and decode (ms)", &|l| format!("{:.2}", l.find_ms));
    row("cornerSubPix (ms)", &|l| format!("{:.3}", l.subpix_ms));
    row("edge lines (ms)", &|l| format!("{:.3}", l.edges_ms));
    row("id check (ms)", &|l| format!("{:.3}", l.verify_ms));
    row("a frame searched whole: wall p50 / max (ms)", &|l| {
        format!("{:.2} / {:.2}", l.search_p50_ms, l.search_max_ms)
    });
    row("markers used", &|l| format!("{:.2}", l.markers_per_frame));
    row("markers unrefined", &|l| format!("{:.2}", l.unrefined_per_frame));
    row("frames searched whole", &|l| {
        let n: u32 = l.searched.values().sum();
        let why: Vec<String> = l.searched.iter().map(|(k, v)| format!("{k} {v}")).collect();
        format!("{n} ({})", why.join(", "))
    });
    println!(
        "\nCPU {:.2} times less, wall p50 {:.2} times less. Corners of markers both found: {}, \
         largest difference {:.4} px (p99 {:.4}); markers only the whole frame found {}, only \
         the guided path {}. The filters' positions differ by at most {:.3} um.",
        r.cpu_speedup,
        r.wall_p50_speedup,
        r.corners_compared,
        r.corner_diff_max_px,
        r.corner_diff_p99_px,
        r.only_whole,
        r.only_guided,
        r.estimate_diff_max_um
    );
    println!(
        "\n| station | camera to body centre (m) | position error, mean over the station's second \
         half: whole frame / guided (mm) | corners used against the truth, RMS: whole frame / \
         guided (px) | those of markers both found (px) |\n|---|---|---|---|---|"
    );
    for s in &r.stations {
        println!(
            "| {} | {:.3} | {:.4} / {:.4} | {:.4} / {:.4} | {:.4} / {:.4} |",
            s.station,
            s.range_m,
            s.whole_mm,
            s.guided_mm,
            s.whole_corner_rms_px,
            s.guided_corner_rms_px,
            s.whole_shared_rms_px,
            s.guided_shared_rms_px
        );
    }
}
