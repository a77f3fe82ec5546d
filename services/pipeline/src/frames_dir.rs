//! A directory of frames: Mono8 PNGs and `index.csv`, one row per frame with its stage state
//! and truth. `testbed record` writes it from a running pipeline; the capture daemon's replay
//! source reads it back, so any recording (rig or simulator, or frames made elsewhere) re-runs
//! offline through the same detect and estimate daemons.

use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use testbed_config::Light;
use testbed_estimator::estimator::FrameMeta;
use testbed_ipc_types::{FrameHeader, WirePose};

pub const INDEX: &str = "index.csv";

/// One frame. Positions in metres, angles in radians unless the name says otherwise.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IndexRow {
    pub seq: u64,
    pub station: u32,
    /// PNG file name, relative to the directory.
    pub file: String,
    pub width: u32,
    pub height: u32,
    /// When it was captured, on the recording machine's CLOCK_MONOTONIC.
    pub captured_ns: u64,
    pub rail_m: f64,
    pub turntable_rad: f64,
    pub light_level: f64,
    /// The light arm (absent from indexes written before it was recorded: read as NaN).
    #[serde(default = "f64_nan")]
    pub light_arm_rad: f64,
    #[serde(default = "f64_nan")]
    pub light_elevation_rad: f64,
    pub true_px: f64,
    pub true_py: f64,
    pub true_pz: f64,
    pub true_qw: f64,
    pub true_qx: f64,
    pub true_qy: f64,
    pub true_qz: f64,
}

fn f64_nan() -> f64 {
    f64::NAN
}

impl IndexRow {
    pub fn of(h: &FrameHeader, file: String) -> Self {
        let (p, q) = (h.truth.p, h.truth.q);
        IndexRow {
            seq: h.seq,
            station: h.station,
            file,
            width: h.width,
            height: h.height,
            captured_ns: h.stamps.captured_ns,
            rail_m: h.rail_m,
            turntable_rad: h.turntable_rad,
            light_level: h.light_level,
            light_arm_rad: h.light_arm_rad,
            light_elevation_rad: h.light_elevation_rad,
            true_px: p[0],
            true_py: p[1],
            true_pz: p[2],
            true_qw: q[0],
            true_qx: q[1],
            true_qy: q[2],
            true_qz: q[3],
        }
    }

    pub fn truth(&self) -> WirePose {
        WirePose {
            p: [self.true_px, self.true_py, self.true_pz],
            q: [self.true_qw, self.true_qx, self.true_qy, self.true_qz],
        }
    }

    /// The frame as the filter sees it: what `wire::frame_meta` reads from the header the
    /// replay source sends for this row (with the recording's capture time).
    pub fn frame_meta(&self) -> FrameMeta {
        FrameMeta {
            seq: self.seq,
            station: self.station,
            t_s: self.captured_ns as f64 * 1e-9,
            stage_pose: crate::wire::from_wire(&self.truth()),
            light: Light {
                level: self.light_level,
                arm_rad: self.light_arm_rad,
                elevation_rad: self.light_elevation_rad,
            },
            turntable_rad: self.turntable_rad,
        }
    }
}

/// Write one Mono8 frame as an 8-bit grayscale PNG (fast compression: recording keeps up
/// with the camera).
pub fn write_png(path: &Path, pixels: &[u8], width: u32, height: u32) -> Result<()> {
    let file = File::create(path).with_context(|| format!("writing {}", path.display()))?;
    let mut enc = png::Encoder::new(BufWriter::new(file), width, height);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Fast);
    let mut w = enc.write_header()?;
    w.write_image_data(pixels).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// Decode an 8-bit grayscale PNG of exactly `out.len()` = width x height pixels into `out`
/// (the capture daemon passes the loaned sample: the decoder writes straight into it).
pub fn read_png_into(path: &Path, width: u32, height: u32, out: &mut [u8]) -> Result<()> {
    let file = File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut reader = png::Decoder::new(BufReader::new(file))
        .read_info()
        .with_context(|| format!("{}: not a PNG", path.display()))?;
    let info = reader.info();
    if (info.width, info.height) != (width, height)
        || info.color_type != png::ColorType::Grayscale
        || info.bit_depth != png::BitDepth::Eight
    {
        bail!(
            "{}: {}x{} {:?} {:?}, but the camera is {width}x{height} 8-bit grayscale",
            path.display(),
            info.width,
            info.height,
            info.color_type,
            info.bit_depth
        );
    }
    reader.next_frame(out).with_context(|| format!("decoding {}", path.display()))?;
    Ok(())
}

/// The index of a frames directory, every row checked against the camera size.
pub fn read_index(dir: &Path, width: u32, height: u32) -> Result<Vec<IndexRow>> {
    let path = dir.join(INDEX);
    let mut reader =
        csv::Reader::from_path(&path).with_context(|| format!("opening {}", path.display()))?;
    let mut rows = Vec::new();
    for (i, row) in reader.deserialize::<IndexRow>().enumerate() {
        let row: IndexRow = row.with_context(|| format!("{}: row {}", path.display(), i + 1))?;
        if (row.width, row.height) != (width, height) {
            bail!(
                "{}: row {} (frame {}): {}x{}, but the camera is {width}x{height}",
                path.display(),
                i + 1,
                row.seq,
                row.width,
                row.height
            );
        }
        if !dir.join(&row.file).is_file() {
            bail!(
                "{}: row {} names {}, which does not exist",
                path.display(),
                i + 1,
                dir.join(&row.file).display()
            );
        }
        rows.push(row);
    }
    if rows.is_empty() {
        bail!("{}: no frames", path.display());
    }
    Ok(rows)
}

/// A frames directory checked whole before a replay starts: its index (every row the camera's
/// size, every file there) and every PNG decoded (its size and its data), so a bad frame is
/// refused, named and with its cause, before the first station rather than at its own.
pub fn check(dir: &Path, width: u32, height: u32) -> Result<Vec<IndexRow>> {
    let rows = read_index(dir, width, height)?;
    let mut scratch = vec![0u8; width as usize * height as usize];
    for row in &rows {
        read_png_into(&dir.join(&row.file), width, height, &mut scratch)
            .with_context(|| format!("{}: frame {}", dir.join(INDEX).display(), row.seq))?;
    }
    Ok(rows)
}

/// Writes a frames directory; it must not exist (a recording is never overwritten). Every
/// index row is flushed as it is written.
pub struct Recorder {
    pub dir: PathBuf,
    index: csv::Writer<File>,
    pub frames: u64,
}

impl Recorder {
    pub fn create(dir: &Path) -> Result<Self> {
        if dir.exists() {
            bail!("{}: already exists; a recording is never overwritten", dir.display());
        }
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let index = csv::Writer::from_path(dir.join(INDEX))?;
        Ok(Recorder { dir: dir.to_owned(), index, frames: 0 })
    }

    pub fn write(&mut self, header: &FrameHeader, pixels: &[u8]) -> Result<()> {
        let file = format!("frame_{:06}.png", header.seq);
        write_png(&self.dir.join(&file), pixels, header.width, header.height)?;
        self.index.serialize(IndexRow::of(header, file))?;
        self.index.flush()?;
        self.frames += 1;
        Ok(())
    }
}
