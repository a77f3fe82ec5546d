//! Multiplicative EKF for the camera's pose relative to the body.
//!
//! Nominal state: position `p` and velocity `v` of the camera in the body frame, attitude `q`
//! (body -> camera). Error state `[dp, dv, dtheta]` (9), with `q_true = q * exp(dtheta)`.
//! Constant-velocity propagation, attitude as a random walk (there is no gyro on the carriage).
//!
//! The update departs from the textbook EKF in three ways, each documented where it lives:
//! the iterated update ([`Mekf::update`]), per-landmark chi-square gating ([`Mekf::linearize`])
//! and starvation recovery ([`Mekf::starve`]).

use nalgebra::{Cholesky, Matrix3, SMatrix, SVector, UnitQuaternion, Vector2, Vector3};

use testbed_config::{EstimatorConfig, InitialConfig};
use testbed_scene::camera::Camera;
use testbed_scene::geometry::{axis_angle, exp_map, local_error, right_jacobian, Pose};
use testbed_scene::landmarks::oblique_scale;
use testbed_scene::rig::BodyMotion;

pub type Mat9 = SMatrix<f64, 9, 9>;
pub type Vec9 = SVector<f64, 9>;
type Mat6 = SMatrix<f64, 6, 6>;
type Vec6 = SVector<f64, 6>;

/// Error-state block offsets.
pub const P: usize = 0;
pub const V: usize = 3;
pub const TH: usize = 6;

#[derive(Debug, Clone, PartialEq)]
pub struct MekfParams {
    pub sigma_pixel: f64,
    /// 1-sigma of the zero-velocity update between frames of one station; `None`: off.
    pub at_rest_sigma_mps: Option<f64>,
    pub oblique_noise: bool,
    pub accel_psd: f64,
    pub attitude_psd: f64,
    pub feed_forward_fraction: f64,
    pub max_iterations: u32,
    pub tol_position_m: f64,
    pub tol_attitude_rad: f64,
    pub gate_enabled: bool,
    /// Squared Mahalanobis threshold of the per-landmark gate (2 dof).
    pub gate_chi2: f64,
    pub starvation_enabled: bool,
    pub min_accepted: u32,
    /// What an update needs while the prior's attitude 1-sigma exceeds `wide_attitude_rad`.
    pub min_accepted_wide: u32,
    pub wide_attitude_rad: f64,
    /// 1-sigma per axis (px) of an image shift every landmark of an update shares (0: none).
    pub shared_px: f64,
    /// Starvation inflates the covariance until a position or attitude 1-sigma reaches these
    /// (m, rad: the initial ones) and no further: beyond, it says nothing more.
    pub max_sigma: [f64; 2],
    pub gate_growth: f64,
    pub max_gate_factor: f64,
    pub covariance_inflation: f64,
    pub floor_position_m: f64,
    pub floor_attitude_rad: f64,
}

impl MekfParams {
    /// A measurement of `landmark` at `pixel`, its noise from the model in config: seen from
    /// `camera` (the predicted position; the scale varies slowly with it).
    pub fn measurement(
        &self,
        landmark: &testbed_scene::landmarks::Landmark,
        pixel: Vector2<f64>,
        camera: &Vector3<f64>,
    ) -> Measurement {
        let scale = if self.oblique_noise {
            oblique_scale(&landmark.position, &landmark.normal, camera)
        } else {
            1.0
        };
        Measurement {
            landmark: landmark.position,
            pixel,
            sigma_px: self.sigma_pixel * scale,
            marker: None,
        }
    }

    pub fn from_config(e: &EstimatorConfig) -> Self {
        MekfParams {
            sigma_pixel: e.sigma_pixel,
            at_rest_sigma_mps: e.at_rest.enabled.then_some(e.at_rest.velocity_sigma_mps),
            oblique_noise: e.oblique_noise,
            accel_psd: e.process_noise.accel_psd,
            attitude_psd: e.process_noise.attitude_psd,
            feed_forward_fraction: e.process_noise.feed_forward_fraction,
            max_iterations: e.iterations.max,
            tol_position_m: e.iterations.tol_position_m,
            tol_attitude_rad: e.iterations.tol_attitude_rad,
            gate_enabled: e.gate.enabled,
            gate_chi2: chi2_2dof_quantile(e.gate.probability),
            starvation_enabled: e.starvation.enabled,
            min_accepted: e.starvation.min_accepted,
            min_accepted_wide: e.starvation.min_accepted_wide_prior,
            wide_attitude_rad: e.starvation.wide_prior_attitude_deg.to_radians(),
            max_sigma: [e.initial.sigma_position_m, e.initial.sigma_attitude_deg.to_radians()],
            shared_px: 0.0,
            gate_growth: e.starvation.gate_growth,
            max_gate_factor: e.starvation.max_gate_factor,
            covariance_inflation: e.starvation.covariance_inflation,
            floor_position_m: e.covariance_floor.position_m,
            floor_attitude_rad: e.covariance_floor.attitude_deg.to_radians(),
        }
    }
}

/// Quantile of the chi-square distribution with 2 degrees of freedom. Its CDF is
/// `1 - exp(-x / 2)`, so the quantile is closed-form.
pub fn chi2_2dof_quantile(p: f64) -> f64 {
    -2.0 * (1.0 - p).ln()
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct State {
    pub p: Vector3<f64>,
    pub v: Vector3<f64>,
    pub q: UnitQuaternion<f64>,
}

impl State {
    pub fn pose(&self) -> Pose {
        Pose::new(self.p, self.q)
    }

    /// `self [+] d`: the nominal state moved by an error-state vector.
    fn boxplus(&self, d: &Vec9) -> State {
        State {
            p: self.p + d.fixed_rows::<3>(P),
            v: self.v + d.fixed_rows::<3>(V),
            q: self.q * exp_map(&d.fixed_rows::<3>(TH).into_owned()),
        }
    }

    /// `self [-] other`: the error-state vector `d` with `other [+] d = self`.
    fn boxminus(&self, other: &State) -> Vec9 {
        let mut d = Vec9::zeros();
        d.fixed_rows_mut::<3>(P).copy_from(&(self.p - other.p));
        d.fixed_rows_mut::<3>(V).copy_from(&(self.v - other.v));
        d.fixed_rows_mut::<3>(TH).copy_from(&local_error(&other.q, &self.q));
        d
    }
}

/// One landmark observation: its body-frame position (from the map) and the measured pixel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    pub landmark: Vector3<f64>,
    pub pixel: Vector2<f64>,
    /// 1-sigma pixel noise of this measurement, per axis, on its own.
    pub sigma_px: f64,
    /// The marker this is a corner of, when its error is correlated with its three
    /// neighbours'; `None`: independent of every other landmark's.
    pub marker: Option<MarkerNoise>,
}

/// The noise of a marker's four corners taken together, per pixel axis: in the direction in
/// which all four err alike (the marker shifted) the variance `shift_var`, in the three in
/// which their errors cancel (the marker shrunk, grown or sheared) `shape_var`; a corner on its
/// own has `(shift_var + 3 shape_var) / 4`, its `sigma_px` squared.
///
/// With `J` the 8 x 8 matrix of 2 x 2 identities, `J / 4` projects onto "all alike", so
/// `R = shift_var J / 4 + shape_var (I - J / 4)` and
/// `R^-1 = I / shape_var + (1 / shift_var - 1 / shape_var) J / 4`: the normal equations need
/// each corner's terms at `1 / shape_var` plus the four corners' sums once, at the difference.
/// The four must be consecutive in the batch (the fiducial detector emits them so); a marker
/// with fewer than four accepted counts its corners as independent, each at its `sigma_px`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MarkerNoise {
    pub id: u32,
    pub shift_var: f64,
    pub shape_var: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct UpdateReport {
    pub n_obs: u32,
    pub n_accepted: u32,
    pub n_gated: u32,
    /// Normalized innovation squared of the accepted landmarks, and its degrees of freedom.
    pub nis: f64,
    pub nis_dof: u32,
    /// RMS per pixel axis of the accepted post-fit residuals.
    pub residual_rms_px: f64,
    /// RMS per axis of the accepted residuals, each in units of its own measurement's sigma:
    /// about 1 when the noise model holds (the px figure compares unlike things once sigmas
    /// differ per landmark).
    pub residual_rms_sigma: f64,
    /// Gauss-Newton steps taken.
    pub iterations: u32,
    /// Consecutive empty updates, this one included (0 after a good update).
    pub starvation: u32,
    /// The gate threshold this update used (grows while starved).
    pub gate_chi2: f64,
    /// No update was attempted: nothing was expected in view ([`Mekf::coast`]).
    pub coasted: bool,
}

impl UpdateReport {
    pub fn accepted(&self) -> bool {
        self.starvation == 0
    }
}

/// A filter that cannot go on: unlike starvation (too few landmarks accepted), these mean the
/// filter's own numbers are broken, and the caller must stop or reinitialize.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum MekfError {
    #[error("the {0} is not positive definite")]
    NotPositiveDefinite(&'static str),
}

#[derive(Debug, Clone)]
pub struct Mekf {
    pub params: MekfParams,
    pub camera: Camera,
    x: State,
    cov: Mat9,
    starvation: u32,
    /// Scratch: which measurements the posterior gate dropped in this update.
    excluded: Vec<bool>,
    /// Which measurements of the last update it used (for a viewer: [`Mekf::used`]).
    used: Vec<bool>,
}

/// Refits after the posterior gate drops landmarks, at most this many times per update.
const GATE_ROUNDS: u32 = 3;

/// `y^T (H C H^T + sigma2 I)^-1 y` for a 2-vector.
fn mahalanobis2(y: &Vector2<f64>, h: &SMatrix<f64, 2, 6>, c: &Mat6, sigma2: f64) -> f64 {
    let s = h * c * h.transpose() + nalgebra::Matrix2::identity() * sigma2;
    s.try_inverse().map_or(f64::INFINITY, |si| (y.transpose() * si * y)[0])
}

/// The normal equations of one Gauss-Newton step, in the 6 observed dimensions [dp, dtheta]
/// for the measurement terms (velocity does not enter a pixel).
struct Linearization {
    /// Measurement information `sum H^T R^-1 H` over the accepted landmarks.
    info: Mat6,
    /// `sum H^T R^-1 r` (post-fit residual `r = z - h(x_i)`).
    grad: Vec6,
    /// `sum H^T R^-1 nu` and `sum nu^T R^-1 nu` for the linearized prior innovation
    /// `nu = r + H e` (`e = x_i [-] x_prior`), which the NIS needs.
    nu_grad: Vec6,
    nu_sq: f64,
    r_sq: f64,
    r_sq_sigma: f64,
    accepted: u32,
    gated: u32,
    /// Indices of the gated measurements (rarely any: no allocation on a clean frame).
    gated_at: Vec<usize>,
}

/// A measurement that passed the gate, with its residual, Jacobian and prior innovation.
struct Passed<'a> {
    m: &'a Measurement,
    r: Vector2<f64>,
    h: SMatrix<f64, 2, 6>,
    nu: Vector2<f64>,
}

/// The marker noise of `ms[0..4]` (its variances averaged over the four: they share a depth
/// and incidence to within a marker's size) when they are one marker's four corners.
fn whole_marker(ms: &[Passed]) -> Option<(f64, f64)> {
    let id = ms.first()?.m.marker?.id;
    let four = ms.get(..4)?;
    let mut sum = (0.0, 0.0);
    for p in four {
        let n = p.m.marker.filter(|n| n.id == id)?;
        sum = (sum.0 + n.shift_var, sum.1 + n.shape_var);
    }
    Some((sum.0 / 4.0, sum.1 / 4.0))
}

impl Linearization {
    /// Add a group of measurements whose inverse noise is `I w_own + J (w_all - w_own) / n`
    /// (`weight = (w_own, w_all)`; `J` the matrix of 2 x 2 identities, `n` the group's size):
    /// one independent measurement when `n = 1` and both weights are its `1 / sigma^2`, a
    /// marker's four corners otherwise ([`MarkerNoise`]).
    fn add(&mut self, group: &[Passed], (w_own, w_all): (f64, f64)) {
        let mut sums = (SMatrix::<f64, 2, 6>::zeros(), Vector2::zeros(), Vector2::zeros());
        for p in group {
            let ht = p.h.transpose() * w_own;
            self.info += ht * p.h;
            self.grad += ht * p.r;
            self.nu_grad += ht * p.nu;
            self.nu_sq += p.nu.norm_squared() * w_own;
            self.r_sq += p.r.norm_squared();
            self.r_sq_sigma += p.r.norm_squared() / (p.m.sigma_px * p.m.sigma_px);
            self.accepted += 1;
            sums = (sums.0 + p.h, sums.1 + p.r, sums.2 + p.nu);
        }
        let c = (w_all - w_own) / group.len() as f64;
        if c != 0.0 {
            let (h, r, nu) = sums;
            let ht = h.transpose() * c;
            self.info += ht * h;
            self.grad += ht * r;
            self.nu_grad += ht * nu;
            self.nu_sq += nu.norm_squared() * c;
        }
    }
}

impl Linearization {
    /// The shift all of `passed` share, `shared_px` per axis: with `R = W^-1 + s^2 1 1^T` per
    /// axis, `R^-1 = W - c (W 1)(W 1)^T`, `c = s^2 / (1 + s^2 1^T W 1)` (Sherman-Morrison), so
    /// each sum over the landmarks loses its rank-one common part.
    fn share(&mut self, passed: &[Passed], shared_px: f64) {
        let s2 = shared_px * shared_px;
        for axis in 0..2 {
            let (mut sw, mut sh, mut sr, mut snu) = (0.0, Vec6::zeros(), 0.0, 0.0);
            for p in passed {
                let w = 1.0 / (p.m.sigma_px * p.m.sigma_px);
                sw += w;
                sh += p.h.row(axis).transpose() * w;
                sr += w * p.r[axis];
                snu += w * p.nu[axis];
            }
            let c = s2 / (1.0 + s2 * sw);
            self.info -= sh * sh.transpose() * c;
            self.grad -= sh * (c * sr);
            self.nu_grad -= sh * (c * snu);
            self.nu_sq -= c * snu * snu;
        }
    }
}

/// The Gauss-Newton system at one iterate.
struct System {
    /// `x_i [-] x_prior`.
    e: Vec9,
    /// The prior covariance carried into the iterate's tangent space, and its inverse.
    pt: Mat9,
    pt_inv: Mat9,
    /// Cholesky factor of `A = P~^-1 + H^T R^-1 H`.
    chol: Cholesky<f64, nalgebra::Const<9>>,
    lin: Linearization,
}

impl System {
    /// The step `d` solving `A d = H^T R^-1 r - P~^-1 e`.
    fn step(&self) -> Vec9 {
        self.chol.solve(&(embed_vec(&self.lin.grad) - self.pt_inv * self.e))
    }
}

impl Mekf {
    pub fn new(params: MekfParams, camera: Camera, x: State, cov: Mat9) -> Self {
        Mekf { params, camera, x, cov, starvation: 0, excluded: Vec::new(), used: Vec::new() }
    }

    /// The prior `estimator.initial` describes: the nominal pose (the stage's commanded pose at
    /// the first frame) offset as configured, zero velocity, and the configured 1-sigma.
    pub fn configured_prior(i: &InitialConfig, nominal: &Pose) -> (State, Mat9) {
        let state = State {
            p: nominal.p + Vector3::from(i.position_offset_m),
            v: Vector3::zeros(),
            q: nominal.q
                * axis_angle(
                    &Vector3::from(i.attitude_offset_axis),
                    i.attitude_offset_deg.to_radians(),
                ),
        };
        (
            state,
            Self::initial_covariance(
                i.sigma_position_m,
                i.sigma_velocity_mps,
                i.sigma_attitude_deg.to_radians(),
            ),
        )
    }

    /// Diagonal initial covariance from 1-sigma values.
    pub fn initial_covariance(sigma_p: f64, sigma_v: f64, sigma_theta: f64) -> Mat9 {
        let mut d = Vec9::zeros();
        d.fixed_rows_mut::<3>(P).fill(sigma_p * sigma_p);
        d.fixed_rows_mut::<3>(V).fill(sigma_v * sigma_v);
        d.fixed_rows_mut::<3>(TH).fill(sigma_theta * sigma_theta);
        Mat9::from_diagonal(&d)
    }

    pub fn state(&self) -> &State {
        &self.x
    }

    pub fn covariance(&self) -> &Mat9 {
        &self.cov
    }

    /// 1-sigma of each error-state component.
    pub fn sigmas(&self) -> Vec9 {
        self.cov.diagonal().map(|x| x.max(0.0).sqrt())
    }

    /// Propagate by `dt` under the constant-velocity model, optionally with a commanded stage
    /// motion fed forward: [`predict`], applied to the filter.
    pub fn propagate(&mut self, dt: f64, motion: Option<&BodyMotion>) {
        (self.x, self.cov) = predict(&self.params, &self.x, &self.cov, dt, motion);
    }

    /// Replace the state and covariance by a prediction made elsewhere ([`predict`]); the
    /// starvation count and gate are kept.
    pub fn set_prior(&mut self, x: State, cov: Mat9) {
        self.x = x;
        self.cov = cov;
    }

    /// The gate threshold in force: widened by `gate_growth` per consecutive empty update.
    fn gate_threshold(&self) -> f64 {
        let p = &self.params;
        if !p.starvation_enabled {
            return p.gate_chi2;
        }
        p.gate_chi2 * p.gate_growth.powi(self.starvation as i32).min(p.max_gate_factor)
    }

    /// Iterated update: Gauss-Newton on the EKF's own cost
    /// `J(x) = |x [-] x_prior|^2_{P^-1} + sum |z - h(x)|^2_{R^-1}`.
    ///
    /// Departure 1, why it iterates: one linearization about a pose ten degrees off has
    /// residuals of hundreds of pixels, and the single EKF step overshoots. Relinearizing
    /// until the step is below tolerance removes the need for a good initial guess (from
    /// 114 mm / 10 deg to millimetres in one update).
    ///
    /// Each step is solved in information form, which costs 9 x 9 algebra whatever the number
    /// of landmarks: with `e = x_i [-] x_prior` and the prior carried into the iterate's tangent
    /// space, `P~ = J P J^T` (`J = diag(I, I, Jr(e_theta))`; this is the MEKF's attitude reset,
    /// done exactly), the step solves `(P~^-1 + H^T R^-1 H) d = H^T R^-1 r - P~^-1 e`.
    ///
    /// Gating happens in two places (departure 2, see [`Mekf::linearize`] and
    /// [`Mekf::exclude_outliers`]); after the posterior gate drops a landmark the fit is
    /// iterated again without it, at most `GATE_ROUNDS` times.
    pub fn update(&mut self, measurements: &[Measurement]) -> Result<UpdateReport, MekfError> {
        debug_assert_symmetric(&self.cov);
        let prior = self.x;
        let gate = self.gate_threshold();
        let mut excluded = std::mem::take(&mut self.excluded);
        excluded.clear();
        excluded.resize(measurements.len(), false);
        let mut x = prior;
        let mut iterations = 0;
        let mut round = 0;
        let result = loop {
            let fit = self.gauss_newton(x, &prior, measurements, gate, &excluded);
            let (x_fit, system, steps) = match fit {
                Ok(Some(fit)) => fit,
                Ok(None) => break Ok(None),
                Err(e) => break Err(e),
            };
            x = x_fit;
            iterations += steps;
            round += 1;
            if !self.params.gate_enabled
                || round > GATE_ROUNDS
                || !self.exclude_outliers(&x, &system, measurements, gate, &mut excluded)
            {
                break Ok(Some(system));
            }
        };
        self.excluded = excluded;
        Ok(match result? {
            Some(system) => self.finish(x, &system, measurements.len(), gate, iterations),
            None => self.starve(measurements.len(), gate, iterations),
        })
    }

    /// Gauss-Newton from `x` until the step is below tolerance (or the iteration cap); returns
    /// the final iterate, the system linearized there (so the covariance, NIS and residuals
    /// all belong to the reported estimate) and the steps taken.
    fn gauss_newton(
        &self,
        mut x: State,
        prior: &State,
        ms: &[Measurement],
        gate: f64,
        excluded: &[bool],
    ) -> Result<Option<(State, System, u32)>, MekfError> {
        let mut steps = 0;
        let mut small = false;
        loop {
            let Some(system) = self.normal_equations(&x, prior, ms, gate, excluded)? else {
                return Ok(None);
            };
            if small || steps >= self.params.max_iterations {
                return Ok(Some((x, system, steps)));
            }
            let d = system.step();
            x = x.boxplus(&d);
            steps += 1;
            small = d.fixed_rows::<3>(P).norm() < self.params.tol_position_m
                && d.fixed_rows::<3>(TH).norm() < self.params.tol_attitude_rad;
        }
    }

    /// The Gauss-Newton system at iterate `x`; `None` when the update is empty (too few
    /// landmarks pass the gate), an error when a matrix that must be positive definite is not
    /// (a broken covariance is a fault, never starvation).
    fn normal_equations(
        &self,
        x: &State,
        prior: &State,
        ms: &[Measurement],
        gate: f64,
        excluded: &[bool],
    ) -> Result<Option<System>, MekfError> {
        let e = x.boxminus(prior);
        let mut jt = Mat9::identity();
        jt.fixed_view_mut::<3, 3>(TH, TH)
            .copy_from(&right_jacobian(&e.fixed_rows::<3>(TH).into_owned()));
        let pt = sym(jt * self.cov * jt.transpose());
        let pt_inv =
            Cholesky::new(pt).ok_or(MekfError::NotPositiveDefinite("prior covariance"))?.inverse();
        let lin = self.linearize(x, &e, &pt, ms, gate, excluded);
        if lin.accepted < self.min_accepted() {
            return Ok(None);
        }
        let chol = Cholesky::new(pt_inv + embed(&lin.info))
            .ok_or(MekfError::NotPositiveDefinite("posterior information"))?;
        Ok(Some(System { e, pt, pt_inv, chol, lin }))
    }

    /// Accumulate the normal equations at iterate `x`.
    ///
    /// Departure 2, the chi-square gate (2 dof per landmark), first half: each landmark's
    /// linearized prior innovation `nu = r + H e` is tested against its innovation covariance
    /// `S = H P~ H^T + R`. One mis-associated landmark, ungated, drags the pose by
    /// centimetres while the covariance stays tight: confidently wrong, the worst failure for
    /// anything downstream.
    fn linearize(
        &self,
        x: &State,
        e: &Vec9,
        pt: &Mat9,
        ms: &[Measurement],
        gate: f64,
        excluded: &[bool],
    ) -> Linearization {
        let r_bc = x.q.to_rotation_matrix().into_inner();
        // The observed 6 x 6 block of P~ (dp, dtheta) and the matching part of e.
        let pt6 = reduce(pt);
        let e6 = Vec6::new(e[P], e[P + 1], e[P + 2], e[TH], e[TH + 1], e[TH + 2]);
        let mut lin = Linearization {
            info: Mat6::zeros(),
            grad: Vec6::zeros(),
            nu_grad: Vec6::zeros(),
            nu_sq: 0.0,
            r_sq: 0.0,
            r_sq_sigma: 0.0,
            accepted: 0,
            gated: 0,
            gated_at: Vec::new(),
        };
        let mut passed = Vec::with_capacity(ms.len());
        for (i, (m, &skip)) in ms.iter().zip(excluded).enumerate() {
            let Some((r, h)) = (!skip).then(|| self.residual(&r_bc, &x.p, m)).flatten() else {
                lin.gated += 1;
                lin.gated_at.push(i);
                continue;
            };
            let nu = r + h * e6;
            if self.params.gate_enabled
                && mahalanobis2(&nu, &h, &pt6, m.sigma_px * m.sigma_px) > gate
            {
                lin.gated += 1;
                lin.gated_at.push(i);
                continue;
            }
            passed.push(Passed { m, r, h, nu });
        }
        let mut rest = passed.as_slice();
        while !rest.is_empty() {
            let (take, weight) = match whole_marker(rest) {
                Some((shift_var, shape_var)) => (4, (1.0 / shape_var, 1.0 / shift_var)),
                None => (1, (rest[0].m.sigma_px.powi(-2), rest[0].m.sigma_px.powi(-2))),
            };
            let (group, next) = rest.split_at(take);
            lin.add(group, weight);
            rest = next;
        }
        if self.params.shared_px > 0.0 {
            lin.share(&passed, self.params.shared_px);
        }
        lin
    }

    /// Residual `z - h(x)` and its Jacobian in the observed (dp, dtheta) dimensions; `None`
    /// if the landmark does not project from `x`.
    fn residual(
        &self,
        r_bc: &Matrix3<f64>,
        p: &Vector3<f64>,
        m: &Measurement,
    ) -> Option<(Vector2<f64>, SMatrix<f64, 2, 6>)> {
        let obs = self.camera.observe_with(r_bc, p, &m.landmark)?;
        let mut h = SMatrix::<f64, 2, 6>::zeros();
        h.fixed_view_mut::<2, 3>(0, 0).copy_from(&obs.h.fixed_view::<2, 3>(0, P));
        h.fixed_view_mut::<2, 3>(0, 3).copy_from(&obs.h.fixed_view::<2, 3>(0, TH));
        Some((m.pixel - obs.pixel, h))
    }

    /// Departure 2, second half, the posterior gate: the residual of every landmark at the
    /// converged fit is tested against `H P+ H^T + R`. When the prior is wide (the first
    /// update, 114 mm off) an outlier's innovation is indistinguishable from an inlier's, so
    /// it passes the first gate; against the sharpened fit it stands out. Returns whether any
    /// landmark was newly excluded (the fit is then redone without it).
    fn exclude_outliers(
        &self,
        x: &State,
        system: &System,
        ms: &[Measurement],
        gate: f64,
        excluded: &mut [bool],
    ) -> bool {
        let p6 = reduce(&system.chol.inverse());
        let r_bc = x.q.to_rotation_matrix().into_inner();
        let mut any = false;
        for (m, skip) in ms.iter().zip(excluded.iter_mut()) {
            if *skip {
                continue;
            }
            if let Some((r, h)) = self.residual(&r_bc, &x.p, m) {
                if mahalanobis2(&r, &h, &p6, m.sigma_px * m.sigma_px) > gate {
                    *skip = true;
                    any = true;
                }
            }
        }
        any
    }

    /// Commit the update at the final iterate `x`.
    ///
    /// Joseph form without the 2m x 2m innovation covariance: with `A = P~^-1 + Lambda`
    /// (`Lambda = H^T R^-1 H`), the gain satisfies `K H = A^-1 Lambda` and
    /// `K R K^T = A^-1 Lambda A^-1`, so `P+ = (I - KH) P~ (I - KH)^T + K R K^T` is 9 x 9 algebra.
    /// NIS by the matrix inversion lemma: `nu^T S^-1 nu = nu^T R^-1 nu - b^T A^-1 b`, `b = H^T R^-1 nu`.
    fn finish(
        &mut self,
        x: State,
        system: &System,
        n_obs: usize,
        gate: f64,
        iterations: u32,
    ) -> UpdateReport {
        let lin = &system.lin;
        self.used.clear();
        self.used.resize(n_obs, true);
        for &i in &lin.gated_at {
            self.used[i] = false;
        }
        let info9 = embed(&lin.info);
        let a_inv = system.chol.inverse();
        let i_kh = Mat9::identity() - a_inv * info9;
        let mut cov = i_kh * system.pt * i_kh.transpose() + a_inv * info9 * a_inv;
        symmetrize(&mut cov);
        self.apply_floor(&mut cov);
        let b = embed_vec(&lin.nu_grad);
        let nis = lin.nu_sq - (b.transpose() * a_inv * b)[0];
        self.x = x;
        self.cov = cov;
        self.starvation = 0;
        UpdateReport {
            n_obs: n_obs as u32,
            n_accepted: lin.accepted,
            n_gated: lin.gated,
            nis,
            nis_dof: 2 * lin.accepted,
            residual_rms_px: (lin.r_sq / (2.0 * lin.accepted as f64)).sqrt(),
            residual_rms_sigma: (lin.r_sq_sigma / (2.0 * lin.accepted as f64)).sqrt(),
            iterations,
            starvation: 0,
            gate_chi2: gate,
            coasted: false,
        }
    }

    /// Departure 3, starvation recovery: an update that accepts (almost) nothing leaves the
    /// state alone, counts itself, inflates the covariance and (through `gate_threshold`)
    /// widens the next gate. Without it, a covariance collapsed by large batches (80+
    /// landmarks) plus any model mismatch makes every residual look like an outlier; the gate
    /// then accepts nothing, nothing ever widens it, and the filter dead-reckons for good.
    /// The covariance floor ([`Mekf::apply_floor`]) is the other half of the cure.
    fn starve(&mut self, n_obs: usize, gate: f64, iterations: u32) -> UpdateReport {
        self.used.clear();
        self.used.resize(n_obs, false);
        self.starvation += 1;
        if self.params.starvation_enabled {
            self.cov *= self.inflation();
        }
        UpdateReport {
            n_obs: n_obs as u32,
            n_gated: n_obs as u32,
            iterations,
            starvation: self.starvation,
            gate_chi2: gate,
            ..Default::default()
        }
    }

    /// Skip the update because no landmark was expected in view (the natural front end
    /// predicted too few: a bald patch faces the camera). Unlike starvation nothing failed,
    /// so neither the covariance nor the gate is inflated: the covariance grows by the process
    /// noise alone, which is what the filter honestly knows. The starvation count is kept.
    pub fn coast(&mut self, n_obs: usize) -> UpdateReport {
        self.used.clear();
        self.used.resize(n_obs, false);
        UpdateReport {
            n_obs: n_obs as u32,
            n_gated: n_obs as u32,
            starvation: self.starvation,
            gate_chi2: self.gate_threshold(),
            coasted: true,
            ..Default::default()
        }
    }

    /// The landmarks an update needs: two markers' worth while the prior's attitude is wide,
    /// where one marker's four coplanar corners also fit their flipped pose.
    pub fn min_accepted(&self) -> u32 {
        let att = (0..3).map(|i| self.cov[(TH + i, TH + i)]).fold(0.0, f64::max).max(0.0).sqrt();
        match att > self.params.wide_attitude_rad {
            true => self.params.min_accepted_wide.max(self.params.min_accepted),
            false => self.params.min_accepted,
        }
    }

    /// The starvation's covariance factor: `covariance_inflation`, less where that would take
    /// a position or attitude 1-sigma past `max_sigma` (never below 1). One factor for the
    /// whole matrix keeps its correlations.
    fn inflation(&self) -> f64 {
        let mut k = self.params.covariance_inflation;
        let [p, th] = self.params.max_sigma;
        for (i, max) in (P..P + 3).map(|i| (i, p)).chain((TH..TH + 3).map(|i| (i, th))) {
            let var = self.cov[(i, i)];
            if var > 0.0 {
                k = k.min(max * max / var);
            }
        }
        k.max(1.0)
    }

    /// Per measurement of the last update (in its order), whether the update used it: false
    /// for one the gate left out, and for all of a starved or coasted update.
    pub fn used(&self) -> &[bool] {
        &self.used
    }

    /// Keep each position and attitude variance above the floor: with the starvation
    /// recovery, what stops a covariance collapsed by large batches from gating everything
    /// out. Below the filter's nearest-station precision, so it shapes no nominal estimate
    /// (at 20 um it held the 0.2 m station's reported sigma three times above its 7 um
    /// error). Raising the diagonal keeps `P` positive definite.
    fn apply_floor(&self, cov: &mut Mat9) {
        let fp = self.params.floor_position_m.powi(2);
        let fth = self.params.floor_attitude_rad.powi(2);
        for i in 0..3 {
            cov[(P + i, P + i)] = cov[(P + i, P + i)].max(fp);
            cov[(TH + i, TH + i)] = cov[(TH + i, TH + i)].max(fth);
        }
    }
}

/// The constant-velocity prediction of `(x, cov)` by `dt`, optionally with a commanded
/// stage motion (feed-forward) applied over the interval. Pure: [`Mekf::propagate`] and
/// every consumer that needs the filter's prior for a frame (the detector's association)
/// call this one function.
///
/// Process noise: white acceleration of PSD `qa` gives the classic
/// `[[dt^3/3, dt^2/2], [dt^2/2, dt]] qa` on (p, v); the attitude random walk adds
/// `q_theta dt`. A fed-forward move `p' = D^T p + b, q' = q D` rotates every error block by
/// `D^T` (for the attitude because the error is on the body side:
/// `q exp(dth) D = (q D) exp(D^T dth)`) and adds an error proportional to its size.
pub fn predict(
    params: &MekfParams,
    x: &State,
    cov: &Mat9,
    dt: f64,
    motion: Option<&BodyMotion>,
) -> (State, Mat9) {
    let mut x = *x;
    let mut f = Mat9::identity();
    f.fixed_view_mut::<3, 3>(P, V).copy_from(&(Matrix3::identity() * dt));
    x.p += x.v * dt;
    let mut q = Mat9::zeros();
    let qa = params.accel_psd;
    let i3 = Matrix3::identity();
    q.fixed_view_mut::<3, 3>(P, P).copy_from(&(i3 * (qa * dt.powi(3) / 3.0)));
    q.fixed_view_mut::<3, 3>(P, V).copy_from(&(i3 * (qa * dt * dt / 2.0)));
    q.fixed_view_mut::<3, 3>(V, P).copy_from(&(i3 * (qa * dt * dt / 2.0)));
    q.fixed_view_mut::<3, 3>(V, V).copy_from(&(i3 * (qa * dt)));
    q.fixed_view_mut::<3, 3>(TH, TH).copy_from(&(i3 * (params.attitude_psd * dt)));
    let mut cov = f * cov * f.transpose() + q;

    if let Some(m) = motion {
        let before = x.pose();
        let after = m.apply(&before);
        let dt_r = m.rotation.inverse().to_rotation_matrix().into_inner();
        let mut g = Mat9::zeros();
        for k in [P, V, TH] {
            g.fixed_view_mut::<3, 3>(k, k).copy_from(&dt_r);
        }
        x.p = after.p;
        x.v = dt_r * x.v;
        x.q = after.q;
        let frac = params.feed_forward_fraction;
        let sp = frac * (after.p - before.p).norm();
        let sth = frac * m.rotation.angle();
        let mut qm = Mat9::zeros();
        qm.fixed_view_mut::<3, 3>(P, P).copy_from(&(i3 * sp * sp));
        qm.fixed_view_mut::<3, 3>(TH, TH).copy_from(&(i3 * sth * sth));
        cov = g * cov * g.transpose() + qm;
    }
    symmetrize(&mut cov);
    (x, cov)
}

/// A zero-velocity update (ZUPT, as inertial navigation does at standstill): the pseudo-
/// measurement `0 = v + n`, `n ~ N(0, sigma^2 I)`, a linear Kalman update in Joseph form.
///
/// Why it is needed, and right: frames are taken only with the stage settled, so within a
/// station the camera does not move. The constant-velocity model does not know that; it learns
/// the velocity from differences between frames, which a model of repeated pixel errors
/// (`estimator::RepeatNoise`) rightly down-weights frame after frame, so without this the
/// velocity stays at its initial uncertainty and drags the position's with it.
pub fn at_rest(x: &State, cov: &Mat9, sigma_mps: f64) -> (State, Mat9) {
    let mut h = nalgebra::SMatrix::<f64, 3, 9>::zeros();
    h.fixed_view_mut::<3, 3>(0, V).copy_from(&Matrix3::identity());
    let r = Matrix3::identity() * (sigma_mps * sigma_mps);
    let s = h * cov * h.transpose() + r;
    let Some(s_inv) = s.try_inverse() else {
        return (*x, *cov);
    };
    let k = cov * h.transpose() * s_inv;
    let d = k * (-x.v);
    let ikh = Mat9::identity() - k * h;
    let mut p = ikh * cov * ikh.transpose() + k * r * k.transpose();
    symmetrize(&mut p);
    (x.boxplus(&d), p)
}

/// In debug builds: a covariance that left symmetry is a bug upstream (every path here
/// symmetrizes what it writes).
fn debug_assert_symmetric(m: &Mat9) {
    debug_assert!(
        (m - m.transpose()).amax() <= 1e-12 * m.amax().max(f64::MIN_POSITIVE),
        "covariance not symmetric: {m}"
    );
}

fn symmetrize(m: &mut Mat9) {
    *m = (*m + m.transpose()) * 0.5;
}

fn sym(m: Mat9) -> Mat9 {
    (m + m.transpose()) * 0.5
}

/// The (dp, dtheta) block of a 9 x 9 matrix.
fn reduce(m: &Mat9) -> Mat6 {
    let mut r = Mat6::zeros();
    for (i, &a) in [0, 1, 2, 6, 7, 8].iter().enumerate() {
        for (j, &b) in [0, 1, 2, 6, 7, 8].iter().enumerate() {
            r[(i, j)] = m[(a, b)];
        }
    }
    r
}

/// A (dp, dtheta) matrix placed into the 9 x 9 error state (zero velocity rows and columns).
fn embed(m: &Mat6) -> Mat9 {
    let mut r = Mat9::zeros();
    for (i, &a) in [0, 1, 2, 6, 7, 8].iter().enumerate() {
        for (j, &b) in [0, 1, 2, 6, 7, 8].iter().enumerate() {
            r[(a, b)] = m[(i, j)];
        }
    }
    r
}

fn embed_vec(v: &Vec6) -> Vec9 {
    let mut r = Vec9::zeros();
    r.fixed_rows_mut::<3>(P).copy_from(&v.fixed_rows::<3>(0));
    r.fixed_rows_mut::<3>(TH).copy_from(&v.fixed_rows::<3>(3));
    r
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};
    use testbed_scene::camera::Distortion;
    use testbed_scene::geometry::{axis_angle, exp_map};

    fn camera() -> Camera {
        Camera {
            width: 1536,
            height: 864,
            fx: 1182.6,
            fy: 1182.6,
            cx: 767.5,
            cy: 431.5,
            dist: Distortion { k1: 0.012, k2: -0.03, p1: 0.0005, p2: -0.0003, k3: 0.0 },
            max_normalized_radius: 1.0,
        }
    }

    fn params() -> MekfParams {
        MekfParams {
            at_rest_sigma_mps: None,
            sigma_pixel: 0.7,
            oblique_noise: false,
            accel_psd: 1e-9,
            attitude_psd: 1e-10,
            feed_forward_fraction: 0.0,
            max_iterations: 10,
            tol_position_m: 1e-9,
            tol_attitude_rad: 1e-9,
            gate_enabled: false,
            gate_chi2: chi2_2dof_quantile(0.999),
            starvation_enabled: true,
            min_accepted: 4,
            min_accepted_wide: 4,
            wide_attitude_rad: 1.0,
            max_sigma: [1.0, 1.0],
            shared_px: 0.0,
            gate_growth: 2.0,
            max_gate_factor: 1000.0,
            covariance_inflation: 4.0,
            floor_position_m: 1e-9,
            floor_attitude_rad: 1e-9,
        }
    }

    /// Landmarks on the camera-facing cap of a 5 cm sphere; the camera 0.4 m out on +x.
    fn scene() -> (Pose, Vec<Vector3<f64>>) {
        let truth = Pose::new(
            Vector3::new(0.4, 0.01, -0.005),
            axis_angle(&Vector3::new(0.1, 0.2, 1.0), 0.03)
                * UnitQuaternion::rotation_between(&-Vector3::x(), &Vector3::z()).unwrap(),
        );
        let mut ls = vec![];
        for i in 0..8 {
            for j in 0..5 {
                let az = -0.9 + 1.8 * i as f64 / 7.0;
                let el = -0.6 + 1.2 * j as f64 / 4.0;
                ls.push(0.05 * Vector3::new(az.cos() * el.cos(), az.sin() * el.cos(), el.sin()));
            }
        }
        (truth, ls)
    }

    fn measure(cam: &Camera, truth: &Pose, ls: &[Vector3<f64>]) -> Vec<Measurement> {
        // Deterministic "noise" of about half a pixel.
        ls.iter()
            .enumerate()
            .map(|(k, l)| Measurement {
                landmark: *l,
                pixel: cam.project(&truth.to_camera(l)).unwrap()
                    + Vector2::new((k as f64 * 1.7).sin() * 0.5, (k as f64 * 2.3).cos() * 0.5),
                sigma_px: 0.7,
                marker: None,
            })
            .collect()
    }

    /// The zero-velocity update pins the velocity, and through their correlation corrects the
    /// position: a position error that came from a velocity error is taken back.
    #[test]
    fn at_rest_pins_the_velocity_and_corrects_what_it_carried() {
        let x = State {
            p: Vector3::new(0.0, 0.0, 0.3),
            v: Vector3::new(1e-3, 0.0, 0.0),
            q: UnitQuaternion::identity(),
        };
        // Position and velocity fully correlated along x (a drift over 1 s), as after a
        // prediction from an uncertain velocity.
        let mut cov = Mat9::identity() * 1e-8;
        cov[(V, V)] = 1e-6;
        cov[(P, P)] = 1e-6 + 1e-8;
        cov[(P, V)] = 1e-6;
        cov[(V, P)] = 1e-6;
        let (after, p) = at_rest(&x, &cov, 1e-5);
        assert!(after.v.norm() < 1e-6, "{}", after.v);
        assert!((p[(V, V)].sqrt() - 1e-5).abs() < 1e-6, "{}", p[(V, V)].sqrt());
        // The drift's position error is taken back with the velocity.
        assert!((after.p.x + 1e-3).abs() < 1e-5, "{}", after.p.x);
        assert!(p[(P, P)] < 2e-8, "{}", p[(P, P)]);
        assert!((p - p.transpose()).amax() < 1e-18);
        assert!(p.symmetric_eigen().eigenvalues.min() > 0.0);
        // Axes it did not touch keep their variance.
        assert_eq!(p[(TH, TH)], cov[(TH, TH)]);
    }

    #[test]
    fn oblique_noise_grows_as_one_over_the_cosine_and_stops_at_ten() {
        let (l, n) = (Vector3::zeros(), Vector3::x());
        let at = |deg: f64| {
            oblique_scale(
                &l,
                &n,
                &Vector3::new(deg.to_radians().cos(), deg.to_radians().sin(), 0.0),
            )
        };
        assert!((at(0.0) - 1.0).abs() < 1e-12);
        assert!((at(60.0) - 2.0).abs() < 1e-9);
        assert!((at(80.0) - 1.0 / 80f64.to_radians().cos()).abs() < 1e-9);
        assert!((at(85.0) - 10.0).abs() < 1e-12 && (at(120.0) - 10.0).abs() < 1e-12);
    }

    /// The explicit stacked Kalman form at the final iterate `post` for measurement noise `r`
    /// (2m x 2m): `S = H P~ H^T + R`, `P+ = P~ - P~ H^T S^-1 H P~`, `NIS = nu^T S^-1 nu` with
    /// `nu = r + H e`; returns `(P+, NIS)`.
    fn kalman_form(
        cam: &Camera,
        ms: &[Measurement],
        prior: &State,
        cov: &Mat9,
        post: &State,
        r: DMatrix<f64>,
    ) -> (DMatrix<f64>, f64) {
        let e = post.boxminus(prior);
        let mut jt = Mat9::identity();
        jt.fixed_view_mut::<3, 3>(TH, TH)
            .copy_from(&right_jacobian(&e.fixed_rows::<3>(TH).into_owned()));
        let pt = DMatrix::from_column_slice(9, 9, (jt * cov * jt.transpose()).as_slice());
        let m = ms.len();
        let mut h = DMatrix::zeros(2 * m, 9);
        let mut nu = DVector::zeros(2 * m);
        for (k, meas) in ms.iter().enumerate() {
            let o = cam.observe(&post.pose(), &meas.landmark).unwrap();
            let res = meas.pixel - o.pixel + o.h * e;
            h.view_mut((2 * k, 0), (2, 9)).copy_from(&o.h);
            nu[2 * k] = res.x;
            nu[2 * k + 1] = res.y;
        }
        let s = &h * &pt * h.transpose() + r;
        let s_inv = s.try_inverse().unwrap();
        let p_post = &pt - &pt * h.transpose() * &s_inv * &h * &pt;
        let nis = (nu.transpose() * &s_inv * &nu)[0];
        (p_post, nis)
    }

    #[test]
    fn joseph_covariance_and_nis_equal_the_textbook_kalman_form() {
        // The explicit stacked form at the final iterate, R = 0.7^2 I (80 x 80).
        let cam = camera();
        let (truth, ls) = scene();
        let ms = measure(&cam, &truth, &ls);
        let prior = State {
            p: truth.p + Vector3::new(0.01, -0.008, 0.006),
            v: Vector3::new(0.001, 0.0, 0.0),
            q: truth.q * exp_map(&Vector3::new(0.02, -0.01, 0.015)),
        };
        let mut cov = Mekf::initial_covariance(0.02, 0.01, 0.05);
        cov[(0, 3)] = 1e-5; // a position-velocity correlation, so velocity is corrected too
        cov[(3, 0)] = 1e-5;
        let mut f = Mekf::new(params(), cam.clone(), prior, cov);
        let report = f.update(&ms).unwrap();
        let post = *f.state();

        let r = DMatrix::identity(2 * ms.len(), 2 * ms.len()) * 0.49;
        let (p_post, nis) = kalman_form(&cam, &ms, &prior, &cov, &post, r);
        let got = DMatrix::from_column_slice(9, 9, f.covariance().as_slice());
        let rel = (&got - &p_post).norm() / p_post.norm();
        assert!(rel < 1e-9, "covariance differs from the Kalman form by {rel:e}");
        assert!((report.nis - nis).abs() < 1e-6 * nis.max(1.0), "NIS {} vs {nis}", report.nis);
        assert_eq!(report.nis_dof as usize, 2 * ms.len());
        // A prior 14 mm off needs more than one step, and converges well before the cap.
        assert!(
            report.iterations >= 2 && report.iterations < 10,
            "{} iterations",
            report.iterations
        );
    }

    /// A prior 5 mm and 0.5 deg off `truth`, the Kalman-form tests' starting point.
    fn offset_prior(truth: &Pose) -> State {
        State {
            p: truth.p + Vector3::new(0.004, -0.003, 0.002),
            v: Vector3::zeros(),
            q: truth.q * exp_map(&Vector3::new(0.005, -0.004, 0.003)),
        }
    }

    #[test]
    fn a_shift_every_landmark_shares_weighs_as_its_stacked_noise_covariance_says() {
        // Forty landmarks each at its own sigma, plus one image shift all share (per axis):
        // R = diag(sigma_i^2) + s^2 J over the u rows and over the v rows.
        let cam = camera();
        let (truth, ls) = scene();
        let shared = 0.4;
        let ms: Vec<Measurement> = measure(&cam, &truth, &ls)
            .into_iter()
            .enumerate()
            .map(|(k, m)| Measurement { sigma_px: 0.5 + 0.02 * k as f64, ..m })
            .collect();
        let prior = offset_prior(&truth);
        let cov = Mekf::initial_covariance(0.01, 0.01, 0.02);
        let p = MekfParams { shared_px: shared, ..params() };
        let mut f = Mekf::new(p, cam.clone(), prior, cov);
        let report = f.update(&ms).unwrap();
        let post = *f.state();
        let n = 2 * ms.len();
        let mut r = DMatrix::zeros(n, n);
        for i in 0..n {
            r[(i, i)] = ms[i / 2].sigma_px.powi(2);
            for j in 0..n {
                if i % 2 == j % 2 {
                    r[(i, j)] += shared * shared;
                }
            }
        }
        let (p_post, nis) = kalman_form(&cam, &ms, &prior, &cov, &post, r);
        let got = DMatrix::from_column_slice(9, 9, f.covariance().as_slice());
        let rel = (&got - &p_post).norm() / p_post.norm();
        assert!(rel < 1e-9, "covariance differs from the Kalman form by {rel:e}");
        assert!((report.nis - nis).abs() < 1e-6 * nis.max(1.0), "NIS {} vs {nis}", report.nis);
        // Without the shared shift: another (smaller) covariance. Here a shift of the image is
        // nearly the camera's turn-and-slide the 5 cm cap already leaves loose, so little.
        let mut g = Mekf::new(params(), cam, prior, cov);
        g.update(&ms).unwrap();
        assert!(f.covariance().trace() > g.covariance().trace());
        assert!((f.covariance() - g.covariance()).norm() > 1e-4 * g.covariance().norm());
    }

    #[test]
    fn a_markers_corners_weigh_as_their_block_of_the_noise_covariance_says() {
        // Ten markers of four consecutive corners, their errors correlated: the update equals
        // the stacked Kalman form with the 8 x 8 block R = shape I + (shift - shape) J / 4.
        let cam = camera();
        let (truth, ls) = scene();
        let (shift, shape) = (0.05, 0.6);
        let ms: Vec<Measurement> = measure(&cam, &truth, &ls)
            .into_iter()
            .enumerate()
            .map(|(k, m)| Measurement {
                sigma_px: ((shift + 3.0 * shape) / 4.0f64).sqrt(),
                marker: Some(MarkerNoise { id: k as u32 / 4, shift_var: shift, shape_var: shape }),
                ..m
            })
            .collect();
        let prior = offset_prior(&truth);
        let cov = Mekf::initial_covariance(0.01, 0.01, 0.02);
        let mut f = Mekf::new(params(), cam.clone(), prior, cov);
        let report = f.update(&ms).unwrap();
        let post = *f.state();
        let mut r = DMatrix::identity(2 * ms.len(), 2 * ms.len()) * shape;
        for i in 0..2 * ms.len() {
            for j in 0..2 * ms.len() {
                if i / 8 == j / 8 && i % 2 == j % 2 {
                    r[(i, j)] += (shift - shape) / 4.0;
                }
            }
        }
        let (p_post, nis) = kalman_form(&cam, &ms, &prior, &cov, &post, r);
        let got = DMatrix::from_column_slice(9, 9, f.covariance().as_slice());
        let rel = (&got - &p_post).norm() / p_post.norm();
        assert!(rel < 1e-9, "covariance differs from the Kalman form by {rel:e}");
        assert!((report.nis - nis).abs() < 1e-6 * nis.max(1.0), "NIS {} vs {nis}", report.nis);
        // The same corners as independent, each at its own sigma: another covariance.
        let alone: Vec<Measurement> =
            ms.iter().map(|m| Measurement { marker: None, ..*m }).collect();
        let mut g = Mekf::new(params(), cam, prior, cov);
        g.update(&alone).unwrap();
        assert!((g.covariance() - f.covariance()).norm() > 1e-3 * f.covariance().norm());
    }

    #[test]
    fn residuals_in_units_of_their_own_sigma() {
        let cam = camera();
        let (truth, ls) = scene();
        let ms = measure(&cam, &truth, &ls);
        let start = State { p: truth.p, v: Vector3::zeros(), q: truth.q };
        let cov = Mekf::initial_covariance(1e-3, 1e-3, 1e-3);
        let r = Mekf::new(params(), cam.clone(), start, cov).update(&ms).unwrap();
        // One sigma for all: the normalized RMS is the pixel RMS over that sigma.
        assert!((r.residual_rms_sigma - r.residual_rms_px / 0.7).abs() < 1e-12);
        // Twice the sigma everywhere: half the normalized residual (the fit barely moves).
        let wide: Vec<Measurement> =
            ms.iter().map(|m| Measurement { sigma_px: 1.4, ..*m }).collect();
        let w = Mekf::new(params(), cam, start, cov).update(&wide).unwrap();
        assert!(
            (w.residual_rms_sigma - r.residual_rms_sigma / 2.0).abs() < 0.02 * r.residual_rms_sigma
        );
    }

    #[test]
    fn the_update_says_which_measurements_it_used() {
        let cam = camera();
        let (truth, ls) = scene();
        let mut ms = measure(&cam, &truth, &ls);
        // Two mis-associations, 40 px off: the gate must leave out exactly those.
        ms[3].pixel.x += 40.0;
        ms[17].pixel.y -= 40.0;
        let start = State { p: truth.p, v: Vector3::zeros(), q: truth.q };
        let cov = Mekf::initial_covariance(1e-3, 1e-3, 1e-3);
        let mut f = Mekf::new(MekfParams { gate_enabled: true, ..params() }, cam, start, cov);
        let r = f.update(&ms).unwrap();
        let left_out: Vec<usize> = (0..ms.len()).filter(|&i| !f.used()[i]).collect();
        assert_eq!((left_out, r.n_gated as usize, f.used().len()), (vec![3, 17], 2, ms.len()));
        // A starved update used none.
        f.update(&ms[..2]).unwrap();
        assert_eq!(f.used(), &[false, false]);
    }

    /// One marker's four corners cannot update a wide prior (they also fit a flipped pose);
    /// two markers can, and a converged prior needs only one. Starved, the covariance grows
    /// to the initial 1-sigmas and no further.
    #[test]
    fn a_wide_prior_needs_two_markers_and_starvation_stops_at_the_initial_sigma() {
        let cam = camera();
        let (truth, ls) = scene();
        let ms = measure(&cam, &truth, &ls[..8]);
        let max = [0.1, 10f64.to_radians()];
        let p = MekfParams {
            min_accepted_wide: 8,
            wide_attitude_rad: 1f64.to_radians(),
            max_sigma: max,
            covariance_inflation: 10.0,
            ..params()
        };
        let start = State { p: truth.p, v: Vector3::zeros(), q: truth.q };
        let wide = Mekf::initial_covariance(0.05, 0.005, 5f64.to_radians());
        let mut one = Mekf::new(p.clone(), cam.clone(), start, wide);
        assert_eq!(one.min_accepted(), 8);
        assert_eq!(one.update(&ms[..4]).unwrap().starvation, 1);
        let mut two = Mekf::new(p.clone(), cam.clone(), start, wide);
        assert!(two.update(&ms).unwrap().accepted());
        let tight = Mekf::initial_covariance(1e-4, 1e-4, 1e-4);
        let mut converged = Mekf::new(p, cam, start, tight);
        assert_eq!(converged.min_accepted(), 4);
        assert!(converged.update(&ms[..4]).unwrap().accepted());
        // Starved for good: the 1-sigmas reach the initial ones (x10 a frame) and stay there.
        for _ in 0..30 {
            one.update(&ms[..2]).unwrap();
        }
        let c = one.covariance();
        for (i, max) in
            [(0, max[0]), (1, max[0]), (2, max[0]), (6, max[1]), (7, max[1]), (8, max[1])]
        {
            let sigma = c[(i, i)].sqrt();
            assert!(sigma <= max * (1.0 + 1e-9), "{i}: {sigma}");
        }
        assert!(c[(6, 6)].sqrt() > 0.5 * max[1], "it did grow");
    }

    #[test]
    fn iterated_update_converges_where_a_single_linearization_overshoots() {
        let cam = camera();
        let (truth, ls) = scene();
        let ms = measure(&cam, &truth, &ls);
        // 114 mm and 10 degrees off.
        let prior = State {
            p: truth.p + Vector3::new(0.066, -0.066, 0.066),
            v: Vector3::zeros(),
            q: truth.q * axis_angle(&Vector3::new(1.0, -1.0, 1.0), 10f64.to_radians()),
        };
        let cov = Mekf::initial_covariance(0.1, 0.01, 10f64.to_radians());
        let error = |f: &Mekf| ((f.state().p - truth.p).norm(), f.state().q.angle_to(&truth.q));

        let mut iterated = Mekf::new(params(), cam.clone(), prior, cov);
        iterated.update(&ms).unwrap();
        let (ep, eq) = error(&iterated);
        assert!(
            ep < 0.002 && eq < 0.2f64.to_radians(),
            "iterated: {:.2} mm, {:.3} deg",
            ep * 1e3,
            eq.to_degrees()
        );

        let mut single = Mekf::new(MekfParams { max_iterations: 1, ..params() }, cam, prior, cov);
        single.update(&ms).unwrap();
        let (sp, _) = error(&single);
        assert!(
            sp > 10.0 * ep && sp > 0.005,
            "one linearization should be far off: {:.2} mm",
            sp * 1e3
        );
    }

    #[test]
    fn propagation_grows_covariance_as_the_constant_velocity_model_says() {
        let cam = camera();
        let (truth, _) = scene();
        let x = State { p: truth.p, v: Vector3::new(0.01, 0.0, 0.0), q: truth.q };
        let mut f = Mekf::new(MekfParams { accel_psd: 1e-4, ..params() }, cam, x, Mat9::zeros());
        f.propagate(2.0, None);
        // p moves with v; var(p) = qa dt^3 / 3, var(v) = qa dt, cov(p, v) = qa dt^2 / 2.
        assert!((f.state().p - (truth.p + Vector3::new(0.02, 0.0, 0.0))).norm() < 1e-15);
        let c = f.covariance();
        assert!((c[(0, 0)] - 1e-4 * 8.0 / 3.0).abs() < 1e-15);
        assert!((c[(3, 3)] - 1e-4 * 2.0).abs() < 1e-15);
        assert!((c[(0, 3)] - 1e-4 * 2.0).abs() < 1e-15);
        assert!((c[(6, 6)] - 1e-10 * 2.0).abs() < 1e-20);
    }

    #[test]
    fn fed_forward_motion_moves_the_estimate_and_rotates_its_error() {
        let cam = camera();
        let (truth, _) = scene();
        let mut cov = Mat9::zeros();
        cov[(TH, TH)] = 1e-4; // attitude uncertainty about body x only
        let mut f =
            Mekf::new(params(), cam, State { p: truth.p, v: Vector3::zeros(), q: truth.q }, cov);
        let turn = axis_angle(&Vector3::z(), std::f64::consts::FRAC_PI_2);
        let to = Pose::new(turn.inverse() * truth.p, truth.q * turn);
        f.propagate(0.0, Some(&BodyMotion::between(&truth, &to)));
        assert!((f.state().p - to.p).norm() < 1e-12 && f.state().q.angle_to(&to.q) < 1e-12);
        // q exp(dth) D = (q D) exp(D^T dth): for a +90 deg turn about z an error about body x
        // becomes one about D^T x = -y, so the variance moves to the y entry.
        let c = f.covariance();
        assert!(
            (c[(TH + 1, TH + 1)] - 1e-4).abs() < 1e-12 && c[(TH, TH)].abs() < 1e-12,
            "{}",
            c.fixed_view::<3, 3>(TH, TH)
        );
    }

    #[test]
    fn floor_keeps_the_reported_uncertainty_above_resolution() {
        let cam = camera();
        let (truth, ls) = scene();
        let ms = measure(&cam, &truth, &ls);
        let p = MekfParams { floor_position_m: 1e-3, floor_attitude_rad: 1e-3, ..params() };
        let mut f = Mekf::new(
            p,
            cam,
            State { p: truth.p, v: Vector3::zeros(), q: truth.q },
            Mekf::initial_covariance(1e-2, 1e-2, 1e-2),
        );
        for _ in 0..20 {
            f.update(&ms).unwrap();
        }
        let s = f.sigmas();
        for i in [0, 1, 2, 6, 7, 8] {
            assert!(s[i] >= 1e-3 - 1e-12, "sigma[{i}] = {}", s[i]);
        }
    }

    #[test]
    fn coasting_grows_the_covariance_by_the_process_noise_alone() {
        let (truth, _) = scene();
        let cov = Mekf::initial_covariance(1e-4, 1e-3, 1e-4);
        let mut f = Mekf::new(
            params(),
            camera(),
            State { p: truth.p, v: Vector3::zeros(), q: truth.q },
            cov,
        );
        let before = *f.covariance();
        f.propagate(0.1, None);
        let propagated = *f.covariance();
        let r = f.coast(2);
        assert!(r.coasted && r.starvation == 0 && r.n_accepted == 0 && r.n_gated == 2);
        // Coasting changes nothing: no inflation, unlike a starved update.
        assert_eq!(*f.covariance(), propagated);
        assert!(propagated.trace() > before.trace());
        let starved = f.update(&[]).unwrap();
        assert!(!starved.coasted && starved.starvation == 1);
        assert!(
            (f.covariance().trace() - 4.0 * propagated.trace()).abs() < 1e-9 * propagated.trace()
        );
    }
}
