//! Detection over borrowed frames: the pixels stay where they are (shared memory in the
//! pipeline) and OpenCV sees them through a Mat header.

pub mod aruco;
pub mod charuco;
pub mod edges;
pub mod frame;
pub mod guided;
pub mod map_build;
pub mod markers;
pub mod natural;
pub mod patch;
pub mod pnp;
pub mod webcam;

/// The filter's belief at a frame before its update (its latest estimate carried to the
/// frame): what guides detection and association.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prior {
    pub pose: testbed_scene::geometry::Pose,
    pub cov: testbed_estimator::mekf::Mat9,
}

#[derive(Debug, thiserror::Error)]
pub enum VisionError {
    #[error("OpenCV: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error("frame of {got} bytes is not {width} x {height} Mono8")]
    FrameSize { got: usize, width: usize, height: usize },
    #[error("the Mat does not borrow the frame: data at {mat:#x}, frame at {frame:#x}")]
    Copied { mat: usize, frame: usize },
    #[error("PnP: {0}")]
    Pnp(String),
    #[error("camera: {0}")]
    Camera(String),
    #[error("body: {0}")]
    Body(String),
}

/// The OpenCV library this build links (for `testbed doctor`).
pub fn opencv_version() -> Result<String, VisionError> {
    Ok(opencv::core::get_version_string()?)
}
