//! A Mono8 frame as an OpenCV Mat header over borrowed bytes: no copy.

use opencv::boxed_ref::BoxedRef;
use opencv::core::Mat;
use opencv::prelude::*;

use crate::VisionError;

/// Wrap `bytes` (row-major, `width` x `height`) as a Mat that borrows them. The Mat's data
/// pointer is checked to be the frame's: a copy here would defeat the zero-copy frame path.
pub fn borrow_mono8(
    bytes: &[u8],
    width: usize,
    height: usize,
) -> Result<BoxedRef<'_, Mat>, VisionError> {
    if bytes.len() != width * height {
        return Err(VisionError::FrameSize { got: bytes.len(), width, height });
    }
    let mat = Mat::new_rows_cols_with_data::<u8>(height as i32, width as i32, bytes)?;
    let (m, f) = (mat.data() as usize, bytes.as_ptr() as usize);
    if m != f {
        return Err(VisionError::Copied { mat: m, frame: f });
    }
    Ok(mat)
}
