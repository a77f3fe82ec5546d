//! `testbed-webcam`: a V4L2 camera (a USB webcam) through OpenCV's videoio, streamed to stdout
//! as raw Mono8 frames (width x height bytes each, no header), the way `rpicam-vid` streams the
//! Camera Module: the capture daemon's `v4l2` source reads it as it reads rpicam-vid. A process
//! of its own so that only it loads videoio, whose 240-odd shared libraries (GStreamer, FFmpeg,
//! GDAL...) cost every process that links them 0.2 to 0.4 s to start: every `testbed` command
//! and daemon, six a run. It holds focus and exposure first (what it held, or what the driver
//! refused, goes to stderr, the capture daemon's log) and streams until the reader closes the
//! pipe.

use std::io::Write;
use std::process::ExitCode;

use clap::Parser;
use testbed_vision::webcam::Webcam;

#[derive(Parser)]
#[command(
    about = "Stream a V4L2 camera as raw Mono8 frames to stdout (the capture daemon's v4l2 source)"
)]
struct Args {
    /// N of /dev/videoN.
    #[arg(long)]
    device: i32,
    #[arg(long)]
    width: u32,
    #[arg(long)]
    height: u32,
    #[arg(long)]
    fps: f64,
}

fn main() -> ExitCode {
    match stream(&Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("testbed-webcam: {e}");
            ExitCode::FAILURE
        }
    }
}

fn stream(a: &Args) -> Result<(), testbed_vision::VisionError> {
    let mut cam = Webcam::open(a.device, a.width, a.height, a.fps)?;
    for line in cam.hold_focus_and_exposure()? {
        eprintln!("{line}");
    }
    let mut frame = vec![0u8; a.width as usize * a.height as usize];
    let mut out = std::io::stdout().lock();
    loop {
        cam.read_gray_into(&mut frame)?;
        // The reader closing the pipe ends the stream, as it does for rpicam-vid.
        if out.write_all(&frame).and_then(|_| out.flush()).is_err() {
            return Ok(());
        }
    }
}
