//! A flat calibration board seen by the simulated camera (for `testbed calibrate`): the
//! board's image (a ChArUco pattern drawn by OpenCV, passed in as texels) lies in the plane
//! z = 0 of the board frame, texel (0, 0) at the origin, x along its rows, y down its columns.
//! Every pixel averages `supersample` x `supersample` rays through the real lens
//! (distortion included, by undistorting each sample point once per camera), so the
//! calibration sees the distortion it has to recover. Off the board is black.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector2, Vector3};
use testbed_config::Config;
use testbed_scene::camera::Camera;
use testbed_scene::geometry::{axis_angle, Pose};

pub struct BoardRenderer {
    width: usize,
    height: usize,
    ss: usize,
    /// Undistorted normalized ray (x/z, y/z) of every sample point, row-major by pixel.
    rays: Vec<[f32; 2]>,
}

pub struct BoardTexture<'a> {
    pub texels: &'a [u8],
    pub width: usize,
    pub height: usize,
    /// Size of one texel on the board (m).
    pub texel_m: f64,
}

impl BoardRenderer {
    pub fn new(camera: &Camera, supersample: usize) -> Self {
        let (w, h, ss) = (camera.width as usize, camera.height as usize, supersample.max(1));
        let mut rays = Vec::with_capacity(w * h * ss * ss);
        for y in 0..h {
            for x in 0..w {
                for sy in 0..ss {
                    for sx in 0..ss {
                        // Pixel (0, 0) is the centre of the top-left pixel: samples at
                        // offsets within [-0.5, 0.5).
                        let p = Vector2::new(
                            x as f64 - 0.5 + (sx as f64 + 0.5) / ss as f64,
                            y as f64 - 0.5 + (sy as f64 + 0.5) / ss as f64,
                        );
                        let n = camera.undistort(&p).unwrap_or(Vector2::new(f64::NAN, f64::NAN));
                        rays.push([n.x as f32, n.y as f32]);
                    }
                }
            }
        }
        BoardRenderer { width: w, height: h, ss, rays }
    }

    /// Render the board seen from `pose` (the camera's pose in the board frame, the project's
    /// convention: x_cam = R(q) (x_board - p)) into `out`, `background` DN off the board.
    pub fn render(&self, board: &BoardTexture, pose: &Pose, background: u8, out: &mut [u8]) {
        let r_t = pose.q.inverse();
        let n = (self.ss * self.ss) as f32;
        let (bw, bh) = (board.width as f64 * board.texel_m, board.height as f64 * board.texel_m);
        for (k, px) in out.iter_mut().enumerate().take(self.width * self.height) {
            let mut sum = 0.0f32;
            for ray in &self.rays[k * self.ss * self.ss..(k + 1) * self.ss * self.ss] {
                let d = r_t * Vector3::new(ray[0] as f64, ray[1] as f64, 1.0);
                let t = -pose.p.z / d.z;
                let value = if t > 0.0 && t.is_finite() {
                    let hit = pose.p + t * d;
                    if (0.0..bw).contains(&hit.x) && (0.0..bh).contains(&hit.y) {
                        let (i, j) =
                            ((hit.x / board.texel_m) as usize, (hit.y / board.texel_m) as usize);
                        board.texels[j.min(board.height - 1) * board.width + i.min(board.width - 1)]
                    } else {
                        background
                    }
                } else {
                    background
                };
                sum += value as f32;
            }
            *px = (sum / n).round() as u8;
        }
    }
}

/// Camera pose (board frame: x along the rows, y down, z into the board) looking at `target`
/// from `from`, then turned by `yaw` and `pitch` (rad) in its own frame.
fn look(from: Vector3<f64>, target: Vector3<f64>, yaw: f64, pitch: f64) -> Pose {
    let z = (target - from).normalize();
    let x = Vector3::y().cross(&z).normalize();
    let y = z.cross(&x);
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_rows(&[
        x.transpose(),
        y.transpose(),
        z.transpose(),
    ]));
    let turn = axis_angle(&Vector3::y(), yaw) * axis_angle(&Vector3::x(), pitch);
    Pose::new(from, turn * UnitQuaternion::from_rotation_matrix(&r))
}

/// Twenty views of the configured board for a calibration: five board tilts (face-on, 25 deg
/// either way about each axis) at 0.38 to 0.50 m, each with the board pushed toward the four
/// image quadrants, so the corners reach the image's edges and the distortion shows.
pub fn calibration_poses(config: &Config) -> Vec<Pose> {
    let b = &config.calibration.board;
    let centre = Vector3::new(
        b.squares_x as f64 * b.square_m / 2.0,
        b.squares_y as f64 * b.square_m / 2.0,
        0.0,
    );
    let mut poses = Vec::new();
    for (k, (tilt_x, tilt_y)) in
        [(0.0f64, 0.0f64), (25.0, 0.0), (-25.0, 0.0), (0.0, 25.0), (0.0, -25.0)].iter().enumerate()
    {
        for (yaw, pitch) in [(-14.0f64, -8.0f64), (14.0, -8.0), (-14.0, 8.0), (14.0, 8.0)] {
            let d = 0.38 + 0.03 * k as f64;
            let tilt = axis_angle(&Vector3::x(), tilt_x.to_radians())
                * axis_angle(&Vector3::y(), tilt_y.to_radians());
            poses.push(look(
                centre + tilt * Vector3::new(0.0, 0.0, -d),
                centre,
                yaw.to_radians(),
                pitch.to_radians(),
            ));
        }
    }
    poses
}
