//! Any V4L2 camera (a USB webcam) through OpenCV's videoio, so a person with a webcam and a
//! printed marker can run the fiducial path on a desk. The driver's frame is converted to
//! gray straight into the caller's buffer. Only the `testbed-webcam` program calls this, so
//! only it links videoio and its 240-odd libraries; it streams the frames to the capture
//! daemon as rpicam-vid does.

use opencv::core::{Mat, MatTraitConst};
use opencv::imgproc;
use opencv::prelude::*;
use opencv::videoio::{self, VideoCapture};

use crate::VisionError;

pub struct Webcam {
    cap: VideoCapture,
    frame: Mat,
    width: usize,
    height: usize,
    pub device: i32,
}

impl Webcam {
    /// Open `/dev/video<device>` at the camera's configured size and rate; a camera that
    /// cannot give that size is refused (the intrinsics in config belong to one size).
    pub fn open(device: i32, width: u32, height: u32, fps: f64) -> Result<Self, VisionError> {
        let mut cap = VideoCapture::new(device, videoio::CAP_V4L2)?;
        if !cap.is_opened()? {
            return Err(VisionError::Camera(format!("/dev/video{device}: cannot open it (does it exist? is this user in the video group?)")));
        }
        cap.set(videoio::CAP_PROP_FRAME_WIDTH, width as f64)?;
        cap.set(videoio::CAP_PROP_FRAME_HEIGHT, height as f64)?;
        cap.set(videoio::CAP_PROP_FPS, fps)?;
        let (w, h) = (
            cap.get(videoio::CAP_PROP_FRAME_WIDTH)? as u32,
            cap.get(videoio::CAP_PROP_FRAME_HEIGHT)? as u32,
        );
        if (w, h) != (width, height) {
            return Err(VisionError::Camera(format!(
                "/dev/video{device} gives {w}x{h}, but camera.width_px x height_px is {width}x{height}: set the camera block to a size it supports (and calibrate at it)"
            )));
        }
        Ok(Webcam {
            cap,
            frame: Mat::default(),
            width: width as usize,
            height: height as usize,
            device,
        })
    }

    /// Hold focus and exposure where they are, as far as the driver allows: autofocus off
    /// (the intrinsics hold at one focus only), auto exposure off (V4L2's manual mode, 1: no
    /// brightness change between stations). Returns what was held and what the driver
    /// refused, a line each, for the log: many webcams have a fixed-focus lens and no such
    /// control, which is what a refusal usually means.
    pub fn hold_focus_and_exposure(&mut self) -> Result<Vec<String>, VisionError> {
        let dev = self.device;
        let mut said = Vec::new();
        for (name, prop, value, then) in [
            ("autofocus", videoio::CAP_PROP_AUTOFOCUS, 0.0, videoio::CAP_PROP_FOCUS),
            ("auto exposure", videoio::CAP_PROP_AUTO_EXPOSURE, 1.0, videoio::CAP_PROP_EXPOSURE),
        ] {
            let held = self.cap.set(prop, value)? && self.cap.get(prop)? == value;
            let at = self.cap.get(then)?;
            said.push(if held {
                format!("/dev/video{dev}: {name} off, held at {at}")
            } else {
                format!(
                    "/dev/video{dev}: the driver does not turn {name} off (a fixed lens or no such \
                     control); if it moves, the intrinsics and the noise do not hold"
                )
            });
        }
        Ok(said)
    }

    /// Grab the next frame and write it as Mono8 into `out` (width x height bytes).
    pub fn read_gray_into(&mut self, out: &mut [u8]) -> Result<(), VisionError> {
        if out.len() != self.width * self.height {
            return Err(VisionError::FrameSize {
                got: out.len(),
                width: self.width,
                height: self.height,
            });
        }
        if !self.cap.read(&mut self.frame)? || self.frame.empty() {
            return Err(VisionError::Camera(format!(
                "/dev/video{}: no frame (unplugged?)",
                self.device
            )));
        }
        let ptr = out.as_ptr() as usize;
        let mut dst =
            Mat::new_rows_cols_with_data_mut::<u8>(self.height as i32, self.width as i32, out)?;
        match self.frame.channels() {
            1 => self.frame.copy_to(&mut dst)?,
            3 => imgproc::cvt_color_def(&self.frame, &mut dst, imgproc::COLOR_BGR2GRAY)?,
            n => {
                return Err(VisionError::Camera(format!(
                    "/dev/video{}: frames with {n} channels",
                    self.device
                )))
            }
        }
        // OpenCV reallocates a destination of the wrong size or type instead of failing: the
        // gray frame must have landed in `out`, not in a buffer of its own.
        if dst.data() as usize != ptr {
            return Err(VisionError::Copied { mat: dst.data() as usize, frame: ptr });
        }
        Ok(())
    }
}
