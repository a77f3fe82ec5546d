//! A stand-in for `rpicam-vid` in tests (and on machines without a camera): it writes raw
//! YUV420 frames to stdout the way `rpicam-vid --codec yuv420 --output -` does, Y plane then
//! U and V at quarter size, no padding. Frame k's Y bytes are all `k % 251` and its chroma
//! 128, so a reader can tell which frame it got and whether it kept to frame boundaries.
//! It accepts rpicam-vid's arguments (and uses --width and --height) plus two of its own:
//! `--stand-in-frames N` exits after N frames (a camera process that dies) and
//! `--stand-in-short` then writes half a frame before exiting (a short read).

use std::io::Write;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let value = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .and_then(|v| v.parse::<usize>().ok())
    };
    let (Some(w), Some(h)) = (value("--width"), value("--height")) else {
        eprintln!("rpicam_stand_in: --width and --height are required");
        std::process::exit(2);
    };
    let frames = value("--stand-in-frames");
    let short = args.iter().any(|a| a == "--stand-in-short");
    let mut out = std::io::BufWriter::with_capacity(1 << 20, std::io::stdout().lock());
    let chroma = vec![128u8; (w / 2) * (h / 2) * 2];
    let mut y = vec![0u8; w * h];
    let mut k = 0usize;
    loop {
        if frames.is_some_and(|n| k >= n) {
            if short {
                let _ = out.write_all(&y[..w * h / 2]);
            }
            let _ = out.flush();
            std::process::exit(if short { 0 } else { 1 });
        }
        y.fill((k % 251) as u8);
        // The reader closing the pipe ends the stream, as it does for rpicam-vid.
        if out.write_all(&y).and_then(|_| out.write_all(&chroma)).and_then(|_| out.flush()).is_err()
        {
            return;
        }
        k += 1;
    }
}
