//! Rig calibration: the geometry of `stage.geometry` fitted to fiducial corners seen over a
//! sweep of rail positions and turntable angles (`testbed calibrate rig`).
//!
//! Each view's stage reading is exact (step counts, and a zero that stepper-phase homing
//! repeats to the microstep); what is unknown is where the rail, the camera on its carriage
//! and the turntable's axis really are, and how far the table's angle strays from its reading
//! over a turn, and the corners measure exactly that: `pixel = project(Rig(g).camera_pose(rail, theta), landmark)`. This is the hand-eye /
//! kinematic calibration of robotics (Tsai-Lenz, Park-Martin), solved on the pixels rather than
//! on intermediate per-view poses, so each corner's noise enters once and nothing is assumed
//! about a PnP covariance: weighted nonlinear least squares (Gauss-Newton on residuals whitened
//! by the estimator's own noise model) over 16 parameters: the geometry's 14 and the table's
//! once-per-revolution angle error (`turntable_error_deg`, observed once the sweep turns the
//! table through at least three angles).
//!
//! Two combinations change no camera pose and so no sweep can observe them: the rail zero
//! against the mount offset along the rail (only `rail_zero_m a + m` enters step 1 of
//! rig.rs), and the pivot along the turntable axis. The SVD of the whitened Jacobian finds
//! them, and any other the sweep leaves open (one turntable angle leaves the axis open, one
//! rail station the rail's direction). Steps and the covariance live on the observed subspace,
//! so an unobserved combination keeps what the rig believed, and is reported as such.
//!
//! The covariance is scaled by the a-posteriori variance factor (the residuals' chi-square per
//! degree of freedom), as photogrammetric adjustment does: the configured `sigma_pixel` sets
//! the relative weights, the residuals set the scale. A view's frames are averaged per corner
//! first, so a corner error repeated over a view's frames counts once.

use nalgebra::{DMatrix, DVector, Vector2, Vector3};

use crate::camera::Camera;
use crate::ellipsoid::Ellipsoid;
use crate::geometry::{exp_map, local_error};
use crate::landmarks::oblique_scale;
use crate::landmarks::{visibility, LandmarkMap, Visibility};
use crate::rig::Rig;
use testbed_config::StageGeometry;

/// One view of the calibration sweep: the stage's reading and the corners seen (mean over
/// the view's frames).
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    pub rail_m: f64,
    pub turntable_rad: f64,
    pub corners: Vec<(u32, Vector2<f64>)>,
}

/// Noiseless views of a sweep from a known rig: every landmark visible (facing the camera
/// within `max_incidence_deg`, in the image `margin_px` in, not hidden by the ellipsoid)
/// at its exact projection. The truth a calibration's fit is checked against: fitting these
/// gives the rig's parameters in the fit's own terms.
pub fn projected_views(
    rig: &Rig,
    camera: &Camera,
    map: &LandmarkMap,
    ellipsoid: &Ellipsoid,
    plan: &[(f64, f64)],
    max_incidence_deg: f64,
    margin_px: f64,
) -> Vec<View> {
    plan.iter()
        .map(|&(rail_m, turntable_rad)| {
            let pose = rig.camera_pose(rail_m, turntable_rad);
            let corners = map
                .iter()
                .filter_map(|l| {
                    let max = max_incidence_deg.to_radians();
                    match visibility(camera, ellipsoid, &pose, l, max, margin_px) {
                        (Visibility::Visible, Some(pixel)) => Some((l.id, pixel)),
                        _ => None,
                    }
                })
                .collect();
            View { rail_m, turntable_rad, corners }
        })
        .collect()
}

/// The fitted parameters, as offsets from the believed geometry. Lengths in m, angles in rad;
/// the tilts are small rotations of the believed axis about two directions normal to it.
pub const PARAMETERS: [&str; 16] = [
    "mount_offset_m[0]",
    "mount_offset_m[1]",
    "mount_offset_m[2]",
    "mount_rotation[0]",
    "mount_rotation[1]",
    "mount_rotation[2]",
    "rail_axis tilt 1",
    "rail_axis tilt 2",
    "rail_zero_m",
    "turntable_axis tilt 1",
    "turntable_axis tilt 2",
    "turntable_pivot_m[0]",
    "turntable_pivot_m[1]",
    "turntable_pivot_m[2]",
    "turntable_error[0]",
    "turntable_error[1]",
];

/// Whether parameter `i` is an angle (rad) rather than a length (m).
pub fn is_angle(i: usize) -> bool {
    matches!(i, 3..=7 | 9 | 10 | 14 | 15)
}

/// Working units: 1 mm and 1 mrad, so the whitened Jacobian's columns are comparable and the
/// SVD's threshold means the same for every parameter.
const UNIT: f64 = 1e-3;
/// Singular values below this fraction of the largest: a direction the sweep does not observe
/// (its sigma would be a million times the best-observed one's).
const RANK_TOLERANCE: f64 = 1e-6;
const MAX_ITERATIONS: usize = 20;

#[derive(Debug, thiserror::Error)]
pub enum FitError {
    #[error("{0} corners seen over the sweep; at least 30 are needed for 16 parameters")]
    TooFew(usize),
    #[error("landmark {0} is not in the fiducial map")]
    UnknownLandmark(u32),
    #[error(
        "view {view} (rail {rail_mm:.1} mm, turntable {table_deg:.1} deg): landmark {id} \
         projects behind the camera under the believed geometry"
    )]
    BehindCamera { view: usize, rail_mm: f64, table_deg: f64, id: u32 },
    #[error("the fit broke down: {0}")]
    Degenerate(String),
}

/// How the corners are weighted: the estimator's noise model (face-on sigma, grown as
/// 1 / cos(incidence) when `oblique`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Noise {
    pub sigma_pixel: f64,
    pub oblique: bool,
    /// Corners seen more obliquely than this (deg, under the believed geometry) are left out.
    pub max_incidence_deg: f64,
}

#[derive(Debug, Clone)]
pub struct Fit {
    pub believed: StageGeometry,
    pub geometry: StageGeometry,
    /// Fitted offsets from the believed geometry (PARAMETERS order, m and rad).
    pub delta: DVector<f64>,
    /// Their covariance (m and rad), zero along unobserved directions.
    pub covariance: DMatrix<f64>,
    /// Unit directions in parameter space (working units) the sweep did not observe.
    pub unobserved: Vec<DVector<f64>>,
    pub corners: usize,
    pub rms_before_px: f64,
    pub rms_after_px: f64,
    /// Chi-square per degree of freedom at the solution, with the configured sigma.
    pub variance_factor: f64,
    pub iterations: usize,
    /// Every corner's residual at the solution (observed - predicted, px).
    pub residuals: Vec<Residual>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Residual {
    pub view: usize,
    pub id: u32,
    /// Angle between the landmark's normal and the direction to the camera (deg).
    pub incidence_deg: f64,
    /// The noise model's oblique scale (1 without `Noise::oblique`).
    pub oblique: f64,
    /// Camera to landmark (m).
    pub depth_m: f64,
    pub px: Vector2<f64>,
}

/// The repeated corner error the fit's residuals show (`estimator.repeat_noise`: per axis, in
/// pixels at any incidence), with `white_px` of per-frame noise in corners averaged over
/// `frames` frames taken out.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RepeatedBias {
    /// The part that does not grow with depth (px): per corner, it cancels in the pose
    /// (`pose_repeat_probe`), so the estimator leaves it out; fitted so that it does not
    /// inflate the slope.
    pub bias_px: f64,
    /// Per metre of depth (px), added in quadrature.
    pub bias_px_per_m: f64,
}

/// A view's corners are averaged over its frames at rest, so what is left after the fit is
/// each corner's repeated error plus `white^2 / frames`. With the model's
/// `E[r_x^2] = E[r_y^2] = b0^2 + b1^2 d^2 + s^2 white^2 / frames` (d the depth, s the oblique
/// scale: the white noise is face-on, the repeated error is not), `(b0^2, b1^2)` is the
/// least-squares fit of `r^2 / 2 - s^2 white^2 / frames` on `(1, d^2)`, each kept at or above
/// zero. The fit's own parameters take a few residual degrees of freedom (`dof / 2n` of them
/// are left): the sum is scaled by that. `None` with no residual or when the frames' white
/// noise explains everything.
pub fn repeated_bias(fit: &Fit, white_px: f64, frames: u32) -> Option<RepeatedBias> {
    let n = fit.residuals.len() as f64;
    let dof = 2.0 * n - (PARAMETERS.len() - fit.unobserved.len()) as f64;
    if dof <= 0.0 {
        return None;
    }
    let keep = dof / (2.0 * n);
    let w2 = white_px * white_px / frames.max(1) as f64;
    let rows: Vec<(f64, f64)> = fit
        .residuals
        .iter()
        .map(|r| {
            (r.depth_m * r.depth_m, r.px.norm_squared() / 2.0 / keep - (r.oblique * r.oblique) * w2)
        })
        .collect();
    // Normal equations of q = c0 + c1 d^2.
    let (s1, sd, sdd, sq, sdq) = rows.iter().fold((0.0, 0.0, 0.0, 0.0, 0.0), |a, &(d2, q)| {
        (a.0 + 1.0, a.1 + d2, a.2 + d2 * d2, a.3 + q, a.4 + d2 * q)
    });
    let det = s1 * sdd - sd * sd;
    let (c0, c1) = if det > 0.0 {
        ((sdd * sq - sd * sdq) / det, (s1 * sdq - sd * sq) / det)
    } else {
        (f64::NAN, f64::NAN)
    };
    // A part fitted below zero is none: the other alone.
    let (c0, c1) = match (c0 >= 0.0, c1 >= 0.0) {
        (true, true) => (c0, c1),
        (false, _) if sdd > 0.0 => (0.0, (sdq / sdd).max(0.0)),
        _ => ((sq / s1).max(0.0), 0.0),
    };
    (c0 + c1 > 0.0).then(|| RepeatedBias { bias_px: c0.sqrt(), bias_px_per_m: c1.sqrt() })
}

/// The believed geometry moved by `x` (PARAMETERS order, working units).
pub fn apply(believed: &StageGeometry, x: &DVector<f64>) -> StageGeometry {
    let mut g = believed.clone();
    let x = x * UNIT;
    for i in 0..3 {
        g.mount_offset_m[i] += x[i];
        g.turntable_pivot_m[i] += x[11 + i];
    }
    let r = Vector3::from(believed.mount_rotation_deg).map(f64::to_radians)
        + Vector3::new(x[3], x[4], x[5]);
    g.mount_rotation_deg = r.map(f64::to_degrees).into();
    g.rail_axis = tilted(believed.rail_axis, x[6], x[7]);
    g.rail_zero_m += x[8];
    g.turntable_axis = tilted(believed.turntable_axis, x[9], x[10]);
    for i in 0..2 {
        g.turntable_error_deg[i] += x[14 + i].to_degrees();
    }
    g
}

/// `axis` turned by the small angles `a`, `b` about two directions normal to it.
fn tilted(axis: [f64; 3], a: f64, b: f64) -> [f64; 3] {
    let k = Vector3::from(axis).normalize();
    let seed = if k.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
    let e1 = k.cross(&seed).normalize();
    let e2 = k.cross(&e1);
    (exp_map(&(a * e1 + b * e2)) * k).into()
}

struct Problem<'a> {
    believed: &'a StageGeometry,
    camera: &'a Camera,
    rows: Vec<Row>,
    views: &'a [View],
}

/// One corner of the fit: which view and landmark, where it was seen, how it is weighted.
struct Row {
    view: usize,
    id: u32,
    landmark: Vector3<f64>,
    seen: Vector2<f64>,
    sigma_px: f64,
    incidence_deg: f64,
    oblique: f64,
    depth_m: f64,
}

impl Problem<'_> {
    fn residuals(&self, x: &DVector<f64>) -> Option<DVector<f64>> {
        let rig = Rig::from_config(&apply(self.believed, x));
        let poses: Vec<_> =
            self.views.iter().map(|v| rig.camera_pose(v.rail_m, v.turntable_rad)).collect();
        let mut r = DVector::zeros(2 * self.rows.len());
        for (k, row) in self.rows.iter().enumerate() {
            let predicted = self.camera.observe(&poses[row.view], &row.landmark)?.pixel;
            let e = (row.seen - predicted) / row.sigma_px;
            r[2 * k] = e.x;
            r[2 * k + 1] = e.y;
        }
        Some(r)
    }

    /// Central differences: the model is a chain of rig.rs and the camera model, whose
    /// analytic derivative in these parameters would be a second copy of both.
    fn jacobian(&self, x: &DVector<f64>) -> Option<DMatrix<f64>> {
        const H: f64 = 1e-4; // 0.1 um, 0.1 urad
        let mut j = DMatrix::zeros(2 * self.rows.len(), PARAMETERS.len());
        for i in 0..PARAMETERS.len() {
            let (mut up, mut down) = (x.clone(), x.clone());
            up[i] += H;
            down[i] -= H;
            let d = (self.residuals(&up)? - self.residuals(&down)?) / (2.0 * H);
            j.set_column(i, &d);
        }
        Some(j)
    }
}

fn rms_px(r: &DVector<f64>, rows: &[Row]) -> f64 {
    let s: f64 = rows
        .iter()
        .enumerate()
        .map(|(k, row)| (r[2 * k].powi(2) + r[2 * k + 1].powi(2)) * row.sigma_px.powi(2))
        .sum();
    (s / rows.len().max(1) as f64).sqrt()
}

pub fn fit(
    believed: &StageGeometry,
    camera: &Camera,
    map: &LandmarkMap,
    noise: Noise,
    views: &[View],
) -> Result<Fit, FitError> {
    let rig = Rig::from_config(believed);
    let mut rows = Vec::new();
    for (i, v) in views.iter().enumerate() {
        let pose = rig.camera_pose(v.rail_m, v.turntable_rad);
        for (id, pixel) in &v.corners {
            let l = map.get(*id).ok_or(FitError::UnknownLandmark(*id))?;
            if camera.observe(&pose, &l.position).is_none() {
                return Err(FitError::BehindCamera {
                    view: i,
                    rail_mm: v.rail_m * 1e3,
                    table_deg: v.turntable_rad.to_degrees(),
                    id: *id,
                });
            }
            let cos = l.normal.dot(&(pose.p - l.position).normalize());
            let incidence_deg = cos.clamp(-1.0, 1.0).acos().to_degrees();
            if incidence_deg > noise.max_incidence_deg {
                continue;
            }
            let scale =
                if noise.oblique { oblique_scale(&l.position, &l.normal, &pose.p) } else { 1.0 };
            rows.push(Row {
                view: i,
                id: *id,
                landmark: l.position,
                seen: *pixel,
                sigma_px: noise.sigma_pixel * scale,
                incidence_deg,
                oblique: scale,
                depth_m: (pose.p - l.position).norm(),
            });
        }
    }
    if rows.len() < 30 {
        return Err(FitError::TooFew(rows.len()));
    }
    let problem = Problem { believed, camera, rows, views };
    let n = PARAMETERS.len();
    let mut x = DVector::zeros(n);
    let mut at = Linearized::at(&problem, &x)?;
    let rms_before_px = rms_px(&at.r, &problem.rows);
    let mut iterations = 0;
    while iterations < MAX_ITERATIONS {
        iterations += 1;
        // Gauss-Newton on the observed subspace: the minimum-norm step, so unobserved
        // directions keep the believed values. Halved while it would not lower the cost (or
        // would put a corner behind the camera).
        let step = -at.solve();
        let cost = at.r.norm_squared();
        let mut t = 1.0;
        let next = loop {
            let trial = &x + &step * t;
            match problem.residuals(&trial) {
                Some(rt) if rt.norm_squared() <= cost => break Some(trial),
                _ if t < 1e-3 => break None,
                _ => t *= 0.5,
            }
        };
        let Some(next) = next else { break };
        let moved = (&next - &x).norm();
        x = next;
        at = Linearized::at(&problem, &x)?;
        if moved < 1e-7 {
            break;
        }
    }
    let r = &at.r;
    let dof = (r.len() as f64 - at.observed.iter().filter(|o| **o).count() as f64).max(1.0);
    let variance_factor = r.norm_squared() / dof;
    let (covariance, unobserved) = at.covariance(variance_factor);
    let scale = DVector::from_element(n, UNIT);
    let residuals = problem
        .rows
        .iter()
        .enumerate()
        .map(|(k, row)| Residual {
            view: row.view,
            id: row.id,
            incidence_deg: row.incidence_deg,
            oblique: row.oblique,
            depth_m: row.depth_m,
            px: Vector2::new(r[2 * k], r[2 * k + 1]) * row.sigma_px,
        })
        .collect();
    Ok(Fit {
        believed: believed.clone(),
        geometry: apply(believed, &x),
        delta: x * UNIT,
        covariance: DMatrix::from_diagonal(&scale) * covariance * DMatrix::from_diagonal(&scale),
        unobserved,
        corners: problem.rows.len(),
        rms_before_px,
        rms_after_px: rms_px(r, &problem.rows),
        variance_factor,
        iterations,
        residuals,
    })
}

/// The whitened residuals at a point and the SVD of their Jacobian, `J = U S V^T`.
struct Linearized {
    r: DVector<f64>,
    u: DMatrix<f64>,
    s: DVector<f64>,
    vt: DMatrix<f64>,
    /// Per singular direction: observed (above RANK_TOLERANCE of the largest).
    observed: Vec<bool>,
}

impl Linearized {
    fn at(problem: &Problem, x: &DVector<f64>) -> Result<Self, FitError> {
        let (Some(r), Some(j)) = (problem.residuals(x), problem.jacobian(x)) else {
            return Err(FitError::Degenerate("a corner went behind the camera".into()));
        };
        let svd = j.svd(true, true);
        let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
            return Err(FitError::Degenerate("the SVD returned no singular vectors".into()));
        };
        let max = svd.singular_values.max();
        let observed = svd.singular_values.iter().map(|s| *s > RANK_TOLERANCE * max).collect();
        Ok(Linearized { r, u, s: svd.singular_values, vt, observed })
    }

    /// `J^+ r` over the observed singular directions.
    fn solve(&self) -> DVector<f64> {
        let mut x = DVector::zeros(self.vt.ncols());
        for (i, _) in self.observed.iter().enumerate().filter(|(_, o)| **o) {
            x += self.vt.row(i).transpose() * (self.u.column(i).dot(&self.r) / self.s[i]);
        }
        x
    }

    /// `s2 (J^T J)^+` over the observed directions (working units), and the unobserved ones.
    fn covariance(&self, s2: f64) -> (DMatrix<f64>, Vec<DVector<f64>>) {
        let n = self.vt.ncols();
        let mut cov = DMatrix::zeros(n, n);
        let mut open = Vec::new();
        for (i, observed) in self.observed.iter().enumerate() {
            let v = self.vt.row(i).transpose();
            if *observed {
                cov += &v * v.transpose() * (s2 / self.s[i].powi(2));
            } else {
                open.push(v);
            }
        }
        (cov, canonical(open))
    }
}

/// The unobserved subspace in a basis that does not depend on the SVD's arbitrary rotation of
/// it (two exactly degenerate directions have equal singular values, so any mix of them is
/// returned, differently from one set of views to the next): Gauss-Jordan elimination with
/// full pivoting, each row then normalised. Degeneracies over disjoint parameters come out
/// disjoint, as a person would state them.
fn canonical(mut rows: Vec<DVector<f64>>) -> Vec<DVector<f64>> {
    let mut pivots = Vec::with_capacity(rows.len());
    for r in 0..rows.len() {
        let Some((row, col)) = (r..rows.len())
            .flat_map(|i| (0..rows[i].len()).map(move |j| (i, j)))
            .filter(|(_, j)| !pivots.contains(j))
            .max_by(|a, b| rows[a.0][a.1].abs().total_cmp(&rows[b.0][b.1].abs()))
        else {
            break;
        };
        rows.swap(r, row);
        let p = rows[r].clone() / rows[r][col];
        for (i, other) in rows.iter_mut().enumerate() {
            if i != r {
                let f = other[col];
                *other -= &p * f;
            }
        }
        rows[r] = p;
        pivots.push(col);
    }
    let mut out: Vec<(usize, DVector<f64>)> =
        pivots.into_iter().zip(rows).map(|(c, v)| (c, v.normalize())).collect();
    out.sort_by_key(|(c, _)| *c);
    out.into_iter().map(|(_, v)| v).collect()
}

/// A direction in parameter space in words: its components above 0.2, largest first.
pub fn describe(direction: &DVector<f64>) -> String {
    let mut parts: Vec<(usize, f64)> =
        direction.iter().cloned().enumerate().filter(|(_, c)| c.abs() > 0.2).collect();
    // Largest first; equal to two decimals (as printed), in the order of PARAMETERS.
    let key = |c: f64| (c.abs() * 100.0).round() as i64;
    parts.sort_by_key(|&(i, c)| (-key(c), i));
    let sign = parts.first().map_or(1.0, |p| p.1.signum());
    parts
        .iter()
        .map(|(i, c)| format!("{:+.2} {}", c * sign, PARAMETERS[*i]))
        .collect::<Vec<_>>()
        .join(" ")
}

impl Fit {
    /// 1-sigma of parameter `i` (m or rad).
    pub fn sigma(&self, i: usize) -> f64 {
        self.covariance[(i, i)].max(0.0).sqrt()
    }

    /// Whether parameter `i` lies (mostly) in an unobserved direction.
    pub fn unobserved(&self, i: usize) -> bool {
        self.unobserved.iter().any(|d| d[i].abs() > 0.2)
    }

    /// The camera pose's 1-sigma at a stage reading from the geometry's covariance:
    /// (position RSS over the three axes in m, attitude RSS in rad).
    pub fn pose_sigma(&self, rail_m: f64, turntable_rad: f64) -> (f64, f64) {
        let n = PARAMETERS.len();
        let x0 = &self.delta / UNIT;
        let at = |x: &DVector<f64>| {
            Rig::from_config(&apply(&self.believed, x)).camera_pose(rail_m, turntable_rad)
        };
        let mid = at(&x0);
        const H: f64 = 1e-4;
        let mut j = DMatrix::zeros(6, n);
        for i in 0..n {
            let (mut up, mut down) = (x0.clone(), x0.clone());
            up[i] += H;
            down[i] -= H;
            let (a, b) = (at(&up), at(&down));
            let dp = (a.p - b.p) / (2.0 * H * UNIT);
            let dq = (local_error(&mid.q, &a.q) - local_error(&mid.q, &b.q)) / (2.0 * H * UNIT);
            for k in 0..3 {
                j[(k, i)] = dp[k];
                j[(3 + k, i)] = dq[k];
            }
        }
        let p = &j * &self.covariance * j.transpose();
        ((p[(0, 0)] + p[(1, 1)] + p[(2, 2)]).sqrt(), (p[(3, 3)] + p[(4, 4)] + p[(5, 5)]).sqrt())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tilting_turns_the_axis_by_the_angle() {
        let a = tilted([1.0, 0.0, 0.0], 0.003, -0.004);
        let angle = Vector3::from(a).angle(&Vector3::x());
        assert!((angle - 0.005).abs() < 1e-9, "{angle}");
        assert!((Vector3::from(a).norm() - 1.0).abs() < 1e-12);
    }

    /// Any rotation of a subspace spanned by two disjoint degeneracies gives them back apart.
    #[test]
    fn an_unobserved_subspace_is_stated_the_same_whatever_basis_the_svd_returns() {
        let a = DVector::from_vec(vec![1.0, 0.0, -1.0, 0.0]).normalize();
        let b = DVector::from_vec(vec![0.0, 0.0, 0.0, 1.0]);
        let (c, s) = (0.6_f64, 0.8_f64);
        let got = canonical(vec![&a * c + &b * s, &b * c - &a * s]);
        assert_eq!(got.len(), 2);
        assert!((got[0].dot(&a).abs() - 1.0).abs() < 1e-12, "{}", got[0]);
        assert!((got[1].dot(&b).abs() - 1.0).abs() < 1e-12, "{}", got[1]);
    }
}
