//! The filter step, written once. The estimate daemon, the detector's association prior, the
//! in-process direct run and its Monte Carlo all go through [`Estimator`] (and its pure
//! [`carry`]), so what the Monte Carlo validates is literally what runs on the rig.
//!
//! A step is: carry the filter from the previous frame to this one (constant velocity over
//! the frames' clock difference, the stage's commanded move fed forward when the station
//! changed), turn the observed pixels into measurements with the noise model at the predicted
//! pose, then update, or coast when the detector predicted too little in view to expect any.

use nalgebra::{Vector2, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::association::landmark_sigma_px;
use crate::mekf::{
    at_rest, predict, MarkerNoise, Mat9, Measurement, Mekf, MekfError, MekfParams, State,
    UpdateReport, P, TH,
};
use crate::shared_off_survey::{self, SharedOffSurvey};
use testbed_config::InitialConfig;
use testbed_config::Light;
use testbed_scene::camera::Camera;
use testbed_scene::geometry::{exp_map, Pose};
use testbed_scene::landmarks::LandmarkMap;
use testbed_scene::map_coverage::SurveyLights;
use testbed_scene::natural_map::PoseCov;
use testbed_scene::patch_views;
use testbed_scene::rig::BodyMotion;

/// What the filter needs to know of a frame besides its landmarks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameMeta {
    pub seq: u64,
    pub station: u32,
    /// The filter's clock at the frame (s): capture time on the pipeline, the schedule's time
    /// in the in-process run. Only differences matter.
    pub t_s: f64,
    /// The stage's pose at the frame (from its step counts): the commanded move between two
    /// stations is the change of this pose.
    pub stage_pose: Pose,
    /// The light and turntable angle at the frame: where the light is, in the body frame.
    pub light: Light,
    pub turntable_rad: f64,
}

/// A state and covariance belonging to one frame: the filter's prior for it, or its estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Belief {
    pub state: State,
    pub cov: Mat9,
}

impl Belief {
    /// The prior `estimator.initial` describes at a sweep's first frame, `nominal` the
    /// stage's pose there: the configured offset (114 mm / 10 deg by default, to show
    /// convergence), or with `sample_seed` an error drawn from the initial covariance, as a
    /// Monte Carlo consistency test needs (the truth is then a draw from the prior).
    pub fn initial(i: &InitialConfig, nominal: &Pose, sample_seed: Option<u64>) -> Belief {
        let (configured, cov) = Mekf::configured_prior(i, nominal);
        let Some(seed) = sample_seed else { return Belief { state: configured, cov } };
        // Its own stream, apart from any noise seeded by the same number.
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x1a17_1a15);
        let mut n = || -> f64 { StandardNormal.sample(&mut rng) };
        let dp = Vector3::new(n(), n(), n()) * i.sigma_position_m;
        let dv = Vector3::new(n(), n(), n()) * i.sigma_velocity_mps;
        let dth = Vector3::new(n(), n(), n()) * i.sigma_attitude_deg.to_radians();
        let state = State { p: nominal.p + dp, v: dv, q: nominal.q * exp_map(&dth) };
        Belief { state, cov }
    }

    /// The prior of an estimator restarted from this, its last published belief (a daemon
    /// restarted mid-sweep, a resumed run): the same state, the covariance times `inflation`
    /// (`estimator.restart_inflation`, at least 1). The wire carries the state and the full
    /// covariance exactly, so nothing is lost in transit; what the inflation covers is what
    /// the filter's model does not: the stage is homed again after a restart of its daemon
    /// or a resume (its repeatability is not in the fed-forward move), the rig may have been
    /// touched while the run stood, and a belief held when a fault struck should not be
    /// restored as confidently as it was held. The redone station's frames re-weigh it.
    pub fn restarted(&self, inflation: f64) -> Belief {
        Belief { state: self.state, cov: self.cov * inflation.max(1.0) }
    }
}

/// The filter's result for one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    pub belief: Belief,
    pub report: UpdateReport,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EstimatorError {
    #[error("frame {seq}: {err}")]
    Filter { seq: u64, err: MekfError },
    #[error("frame {seq} arrived after frame {last}: the filter only runs forward")]
    OutOfOrder { seq: u64, last: u64 },
}

/// Everything that decides how pixels become measurements and how the filter moves.
#[derive(Debug, Clone)]
pub struct Model {
    pub params: MekfParams,
    pub camera: Camera,
    pub map: LandmarkMap,
    /// A natural map's landmark position error (m, 1-sigma), projected into each landmark's
    /// pixel noise at its depth; `None` for fiducials, whose map is the body's design.
    pub map_sigma_m: Option<f64>,
    /// Feed the commanded stage move forward when the station changes.
    pub feed_forward: bool,
    /// Errors that repeat across a station's frames (`estimator.repeat_noise`,
    /// `natural.repeat_noise`), when modelled.
    pub repeat: Option<RepeatNoise>,
    /// The light each natural landmark was surveyed under, for the repeat model's light term.
    pub survey_lights: Option<SurveyLights>,
    /// The survey poses a natural map's landmarks were placed from, with their covariance.
    pub survey_poses: SurveyPoses,
    /// What a frame's natural landmarks share off the map's survey, as a pose error.
    pub shared_off_survey: Option<SharedOffSurvey>,
}

impl Model {
    /// The consider covariance of what a frame's landmarks share off the map's survey
    /// ([`SharedOffSurvey`]), the camera at `camera`: by the view of the surface it centres on
    /// and the frame's light, each as far from the survey's as an interpolation between them
    /// leaves. `None` without the term, or with nothing of the map facing the camera.
    pub fn shared_off_survey(&self, camera: &Pose, frame: &FrameMeta) -> Option<Mat9> {
        let shared = self.shared_off_survey?;
        let pivot = shared_off_survey::pivot(&self.map, &camera.p)?;
        let view_deg = self.survey_poses.off_view_deg(&pivot, &camera.p);
        let light_deg = self.survey_lights.as_ref().map_or(0.0, |s| {
            s.nearest_setting_deg(&s.frame_light(&frame.light, frame.turntable_rad))
        });
        Some(shared.covariance(camera, &pivot, view_deg.hypot(light_deg)))
    }
}

/// The poses a natural map was surveyed from, as the survey estimated them, each with the
/// covariance its run reported (`NaturalMap::survey_views`). A landmark's position and its
/// patch come from them, so every landmark seen from near one view carries that view's pose
/// error, shared: a natural estimate there repeats the survey's error however many landmarks
/// agree. The filter cannot learn it (its pixels fit the map exactly), so it is a consider
/// term: the estimate published adds the nearest view's covariance to the filter's own
/// (Schmidt: the filter tracks the pose plus the survey's error; the two are independent).
/// Empty for fiducials, whose landmarks are the body's design.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SurveyPoses(pub Vec<(Pose, PoseCov)>);

impl SurveyPoses {
    /// The covariance of the survey view whose camera stood nearest `camera` (body frame).
    pub fn nearest(&self, camera: &Vector3<f64>) -> Option<&PoseCov> {
        self.0
            .iter()
            .min_by(|a, b| (a.0.p - camera).norm().total_cmp(&(b.0.p - camera).norm()))
            .map(|(_, cov)| cov)
    }

    /// What the survey views leave of the view of `x` from `camera` (deg,
    /// [`patch_views::off_view_deg`]; 0 without survey poses).
    pub fn off_view_deg(&self, x: &Vector3<f64>, camera: &Vector3<f64>) -> f64 {
        patch_views::off_view_deg(x, camera, self.0.iter().map(|(v, _)| &v.p))
    }

    /// `belief` with the nearest view's covariance added to its position and attitude blocks.
    pub fn consider(&self, belief: Belief) -> Belief {
        self.add(belief, 1.0)
    }

    /// What [`SurveyPoses::consider`] added, taken out (the nearest view is the same: the state
    /// is); a restart's inflation of the whole covariance keeps what is left positive.
    pub fn unconsider(&self, belief: Belief) -> Belief {
        self.add(belief, -1.0)
    }

    fn add(&self, mut belief: Belief, sign: f64) -> Belief {
        if let Some(c) = self.nearest(&belief.state.p) {
            let mut p = belief.cov.fixed_view_mut::<3, 3>(P, P);
            p += c.p * sign;
            let mut th = belief.cov.fixed_view_mut::<3, 3>(TH, TH);
            th += c.th * sign;
        }
        belief
    }
}

/// A landmark's pixel error at rest (1-sigma per axis): a bias held for the station plus
/// white noise per frame. The bias has independent parts:
/// - `bias_px_per_m` times the landmark's depth: a fiducial corner's sampling phase on the
///   pixel grid, whose pixel error grows with the distance (`estimator.repeat_noise`);
/// - `bias_px`: a natural feature's offset from its map point, which follows the feature's
///   scale and so stays the same in pixels at any range (`natural.repeat_noise`). A fiducial
///   corner has a part like it (`calibrate rig` fits it apart), which cancels in the pose
///   (`pose_repeat_probe`): not modelled;
/// - `light_px_per_deg` per degree of the frame's light off the lights the natural landmark's
///   survey saw ([`OffSurvey`]): relief features' apparent centroids move with the light.
///
/// The white part is face-on and grows with the measurement's obliquity, like `sigma_pixel`;
/// the bias does too only with `oblique_bias` (natural features). A fiducial corner's does
/// not: measured by incidence, it is the same in pixels face-on and at 70 deg
/// (`corner_repeat_probe`), so scaling it up made oblique corners too cautious and the
/// face-on ones, which weigh most, too confident.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RepeatNoise {
    pub white_px: f64,
    pub bias_px_per_m: f64,
    pub bias_px: f64,
    pub light_px_per_deg: f64,
    /// Per degree of the landmark's view from the camera off the survey's views
    /// ([`OffSurvey`]), at [`VIEW_REFERENCE_M`]: the relief in an aligned patch is not the
    /// plane it is warped by, and what the view changes, neighbouring landmarks share. What
    /// the relief moves is a length at the landmark, so in pixels it scales as 1 / depth.
    pub view_px_per_deg: f64,
    pub oblique_bias: bool,
    /// Fiducial corners: the part of the held bias a marker's four corners share (RMS ratio,
    /// 0.5 when independent); `None`: every landmark's bias is its own.
    pub marker_shared: Option<f64>,
}

impl RepeatNoise {
    /// The fiducial corners' model.
    pub fn from_config(c: &testbed_config::RepeatNoiseConfig) -> Option<Self> {
        c.enabled.then_some(RepeatNoise {
            white_px: c.white_px,
            bias_px_per_m: c.bias_px_per_m,
            bias_px: 0.0,
            light_px_per_deg: 0.0,
            view_px_per_deg: 0.0,
            oblique_bias: false,
            marker_shared: Some(c.marker_shared),
        })
    }

    /// The natural features' model: `sigma_px` stays a first observation's noise, of which
    /// `white_px` is white and the rest repeats.
    pub fn natural(c: &testbed_config::NaturalConfig) -> Option<Self> {
        let r = &c.repeat_noise;
        r.enabled.then(|| RepeatNoise {
            white_px: r.white_px,
            bias_px_per_m: 0.0,
            bias_px: (c.sigma_px.powi(2) - r.white_px.powi(2)).max(0.0).sqrt(),
            light_px_per_deg: r.light_px_per_deg,
            view_px_per_deg: r.view_px_per_deg,
            oblique_bias: true,
            marker_shared: None,
        })
    }

    /// The bias of a landmark `depth_m` away (face-on where `oblique_bias`), on a frame whose
    /// light is `off.light_deg` from the survey's, seen `off.view_deg` from its survey view.
    pub fn bias(&self, depth_m: f64, off: OffSurvey) -> f64 {
        let parts = [
            self.bias_px_per_m * depth_m,
            self.bias_px,
            self.light_px_per_deg * off.light_deg,
            self.view_px_per_deg * off.view_deg * (VIEW_REFERENCE_M / depth_m.max(0.05)),
        ];
        parts.iter().map(|p| p * p).sum::<f64>().sqrt()
    }

    /// The held bias and the white noise (1-sigma per axis, px) of a landmark `depth_m` away
    /// seen with the measurement's oblique scale `scale` (1 face-on).
    pub fn seen(&self, scale: f64, depth_m: f64, off: OffSurvey) -> (f64, f64) {
        let oblique = if self.oblique_bias { scale } else { 1.0 };
        (oblique * self.bias(depth_m, off), scale * self.white_px)
    }
}

/// The depth (m) at which `view_px_per_deg` is given: the middle of the sweep's stations. Over
/// the natural Monte Carlos a view term the same in pixels at every depth was cautious at 0.6 m
/// and optimistic at 0.2 m (BENCHMARKS.md, "Natural path").
pub const VIEW_REFERENCE_M: f64 = 0.4;

/// How far (m) the prior's camera may move before a landmark's [`OffSurvey`] is found again:
/// 0.1 to 0.3 deg of view at the stations' ranges.
const OFF_SURVEY_REUSE_M: f64 = 1e-3;

/// How far a natural landmark's frame is from its survey (deg): its light from the lights it
/// was surveyed under, its view from the survey's views, each as far as an interpolation
/// between them leaves it (`patch_views`; beyond the last, the angle to the nearest). Zero
/// for fiducials.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct OffSurvey {
    pub light_deg: f64,
    pub view_deg: f64,
}

/// The 1-sigma to give the `k`-th observation (k >= 1) at one station of a landmark whose
/// error is a held `bias` plus `white` noise per frame.
///
/// With `z_j = h + b + w_j` (bias `b` held for the station, white `w_j`), the k frames together
/// say as much about the pose as their mean, whose error variance is `bias^2 + white^2 / k`:
/// information `I_k = 1 / (bias^2 + white^2 / k)`. Updating frame by frame as if independent,
/// frame k must add exactly `I_k - I_(k-1)`, so its variance is the inverse of that
/// increment: `bias^2 + white^2` for the first frame, growing without bound after it when
/// there is a bias (repetition cannot average a bias away).
pub fn repeat_sigma(k: u32, bias: f64, white: f64) -> f64 {
    let (b2, w2) = (bias * bias, white * white);
    let info = |k: u32| if k == 0 { 0.0 } else { 1.0 / (b2 + w2 / k as f64) };
    (1.0 / (info(k) - info(k - 1))).sqrt()
}

/// The k-th observation's noise of one of marker `id`'s corners whose held bias is `bias`
/// (per axis), of which the fraction `shared` (RMS ratio) is common to the four corners.
///
/// A corner's bias is `s + d_i`: `s` shared, RMS `shared * bias`, and `d_i` summing to zero
/// over the four, so of variance `3/4 sd^2` per corner with `sd^2` per direction of the
/// three-dimensional zero-sum subspace: `sd^2 = (1 - shared^2) bias^2 / (3/4)`. In the
/// direction in which all four move alike (normalized, `(1, 1, 1, 1) / 2`) the bias variance is
/// `4 shared^2 bias^2`. Each direction then repeats as [`repeat_sigma`] says, with the white
/// noise independent per corner. `shared = 0.5` gives both `bias^2`: independent corners.
pub fn marker_noise(id: u32, k: u32, bias: f64, shared: f64, white: f64) -> MarkerNoise {
    let shift = 2.0 * shared * bias;
    let shape = bias * ((1.0 - shared * shared) / 0.75).sqrt();
    MarkerNoise {
        id,
        shift_var: repeat_sigma(k, shift, white).powi(2),
        shape_var: repeat_sigma(k, shape, white).powi(2),
    }
}

/// `belief` at frame `from` carried to frame `to`: the filter's prediction, pure. The detector
/// computes its association prior with this exact function.
pub fn carry(
    params: &MekfParams,
    feed_forward: bool,
    from: &FrameMeta,
    belief: &Belief,
    to: &FrameMeta,
) -> Belief {
    let rest_sigma = params.at_rest_sigma_mps.filter(|_| from.station == to.station);
    // Between two frames of one station the settled stage has not moved: nothing to
    // integrate and no process noise, which a pose held by biased landmarks (whose later
    // frames add little) would otherwise let grow all through the station.
    let dt = if rest_sigma.is_some() { 0.0 } else { (to.t_s - from.t_s).max(0.0) };
    let motion = (feed_forward && from.station != to.station)
        .then(|| BodyMotion::between(&from.stage_pose, &to.stage_pose));
    let (state, cov) = predict(params, &belief.state, &belief.cov, dt, motion.as_ref());
    match rest_sigma {
        Some(sigma) => {
            let (state, cov) = at_rest(&state, &cov, sigma);
            Belief { state, cov }
        }
        None => Belief { state, cov },
    }
}

/// The MEKF with the frame it was last updated at.
#[derive(Debug, Clone)]
pub struct Estimator {
    model: Model,
    mekf: Mekf,
    last: Option<FrameMeta>,
    /// Observations of each landmark at the current station (the repeat-noise model).
    seen: std::collections::HashMap<u32, u32>,
    /// Each natural landmark's [`OffSurvey`] at the current station, and the camera position
    /// it was found from: found again only when the prior moved more than
    /// [`OFF_SURVEY_REUSE_M`] (at rest, once or twice a station).
    off_survey: std::collections::HashMap<u32, (Vector3<f64>, OffSurvey)>,
    /// Scratch, reused every frame.
    measurements: Vec<Measurement>,
}

impl Estimator {
    /// A filter starting from `initial` at the first frame it is stepped with.
    pub fn new(model: Model, initial: Belief) -> Self {
        let mekf =
            Mekf::new(model.params.clone(), model.camera.clone(), initial.state, initial.cov);
        Estimator {
            model,
            mekf,
            last: None,
            seen: Default::default(),
            off_survey: Default::default(),
            measurements: Vec::new(),
        }
    }

    /// A filter continuing from `belief`, as it was published after frame `last`: the next
    /// frame is carried from `last` (elapsed time, fed-forward stage move) like any other. What
    /// was published carries the survey's consider terms; the filter runs on its own
    /// covariance, so they are taken out again.
    pub fn resume(model: Model, belief: Belief, last: FrameMeta) -> Self {
        let mut own = model.survey_poses.unconsider(belief);
        if let Some(shared) = model.shared_off_survey(&belief.state.pose(), &last) {
            own.cov -= shared;
        }
        Estimator { last: Some(last), ..Estimator::new(model, own) }
    }

    pub fn model(&self) -> &Model {
        &self.model
    }

    pub fn belief(&self) -> Belief {
        Belief { state: *self.mekf.state(), cov: *self.mekf.covariance() }
    }

    /// Per measurement of the last step (the observed pixels whose id is in the map, in their
    /// order), whether its update used it ([`Mekf::used`]).
    pub fn used(&self) -> &[bool] {
        self.mekf.used()
    }

    /// The prior the filter will update from at `frame` (unchanged before the first frame).
    pub fn predict_to(&self, frame: &FrameMeta) -> Belief {
        match &self.last {
            Some(last) => {
                carry(&self.model.params, self.model.feed_forward, last, &self.belief(), frame)
            }
            None => self.belief(),
        }
    }

    /// One frame: carry the filter to it, measure the observed `pixels` (landmark id, pixel;
    /// ids not in the map are ignored) and update. `predicted_in_view` is the detector's count
    /// of landmarks it expected to see, where it predicts visibility (the natural path): with
    /// fewer than `min_accepted` expected and seen, nothing can be concluded and the filter
    /// coasts on the prediction instead of starving.
    pub fn step(
        &mut self,
        frame: &FrameMeta,
        pixels: impl IntoIterator<Item = (u32, Vector2<f64>)>,
        predicted_in_view: Option<u32>,
    ) -> Result<Estimate, EstimatorError> {
        if let Some(last) = self.last.filter(|l| frame.seq < l.seq) {
            return Err(EstimatorError::OutOfOrder { seq: frame.seq, last: last.seq });
        }
        let prior = self.predict_to(frame);
        self.mekf.set_prior(prior.state, prior.cov);
        if self.last.is_none_or(|l| l.station != frame.station) {
            self.seen.clear();
            self.off_survey.clear();
        }
        let m = &self.model;
        let c = prior.state.p;
        let lights =
            m.survey_lights.as_ref().map(|s| (s, s.frame_light(&frame.light, frame.turntable_rad)));
        let (seen, off_survey) = (&mut self.seen, &mut self.off_survey);
        self.measurements.clear();
        self.measurements.extend(pixels.into_iter().filter_map(|(id, pixel)| {
            let l = m.map.get(id)?;
            let mut meas = m.params.measurement(l, pixel, &c);
            let depth = (l.position - c).norm();
            // A natural map's position error is fixed for the run: with the repeat model it
            // is part of the held bias, so repetition does not average it away either.
            let map_px = m.map_sigma_m.map_or(0.0, |s| landmark_sigma_px(&m.camera, 0.0, s, depth));
            meas.sigma_px = match &m.repeat {
                Some(r) => {
                    // The measurement's incidence scaling, on the repeat model's face-on values.
                    let scale = meas.sigma_px / m.params.sigma_pixel;
                    let k = seen.entry(id).or_insert(0);
                    *k += 1;
                    let off = match off_survey.get(&id) {
                        Some((at, off)) if (at - c).norm() <= OFF_SURVEY_REUSE_M => *off,
                        _ => {
                            let off = OffSurvey {
                                light_deg: lights.map_or(0.0, |(s, at)| s.angle_deg(&at, id)),
                                view_deg: m.survey_poses.off_view_deg(&l.position, &c),
                            };
                            off_survey.insert(id, (c, off));
                            off
                        }
                    };
                    let (bias, white) = r.seen(scale, depth, off);
                    let bias = bias.hypot(map_px);
                    match r.marker_shared {
                        Some(shared) => {
                            let n = marker_noise(id / 4, *k, bias, shared, white);
                            meas.marker = Some(n);
                            ((n.shift_var + 3.0 * n.shape_var) / 4.0).sqrt()
                        }
                        None => repeat_sigma(*k, bias, white),
                    }
                }
                None => meas.sigma_px.hypot(map_px),
            };
            Some(meas)
        }));
        let min = m.params.min_accepted;
        let blind =
            predicted_in_view.is_some_and(|p| p < min && (self.measurements.len() as u32) < min);
        let report = if blind {
            self.mekf.coast(self.measurements.len())
        } else {
            self.mekf
                .update(&self.measurements)
                .map_err(|err| EstimatorError::Filter { seq: frame.seq, err })?
        };
        self.last = Some(*frame);
        Ok(Estimate { belief: self.published(frame), report })
    }

    /// The filter's belief with the survey's consider terms: its poses' error and what the
    /// frame's landmarks share off it, each a function of the camera's position and the frame
    /// (a pass over the map's landmarks and the survey's views), so [`Estimator::resume`]
    /// takes out exactly what was added.
    fn published(&self, frame: &FrameMeta) -> Belief {
        let own = self.belief();
        let mut published = self.model.survey_poses.consider(own);
        if let Some(shared) = self.model.shared_off_survey(&own.state.pose(), frame) {
            published.cov += shared;
        }
        published
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use testbed_config::Config;
    use testbed_scene::body::Body;
    use testbed_scene::rig::Rig;

    fn setup() -> (Config, Model, Rig) {
        let config = Config::load(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config.yaml"
        )))
        .unwrap();
        let body = Body::from_config(&config.body).unwrap();
        let model = Model {
            params: MekfParams::from_config(&config.estimator),
            camera: Camera::from_config(&config.camera),
            map: LandmarkMap::from_body(&body),
            map_sigma_m: None,
            feed_forward: true,
            repeat: None,
            survey_lights: None,
            survey_poses: SurveyPoses::default(),
            shared_off_survey: None,
        };
        let rig = Rig::from_config(&config.stage.geometry);
        (config, model, rig)
    }

    fn frame(seq: u64, station: u32, t_s: f64, stage_pose: Pose) -> FrameMeta {
        let light = Light { level: 1.0, arm_rad: 0.7, elevation_rad: 0.5 };
        FrameMeta { seq, station, t_s, stage_pose, light, turntable_rad: 0.0 }
    }

    /// The exact pixels of every landmark in front of the camera at `pose`.
    fn pixels(model: &Model, pose: &Pose) -> Vec<(u32, Vector2<f64>)> {
        model
            .map
            .iter()
            .filter(|l| l.normal.dot(&(pose.p - l.position)) > 0.0)
            .filter_map(|l| Some((l.id, model.camera.project(&pose.to_camera(&l.position))?)))
            .collect()
    }

    #[test]
    fn predict_to_is_the_prediction_the_step_updates_from() {
        let (config, model, rig) = setup();
        let a = rig.camera_pose(rig.rail_for_standoff(0.5), 0.0);
        let b = rig.camera_pose(rig.rail_for_standoff(0.4), 0.0);
        let (x, cov) = Mekf::configured_prior(&config.estimator.initial, &a);
        let mut est = Estimator::new(model.clone(), Belief { state: x, cov });
        // Before the first frame there is nothing to carry.
        assert_eq!(est.predict_to(&frame(0, 0, 0.0, a)), Belief { state: x, cov });
        est.step(&frame(0, 0, 0.0, a), pixels(&model, &a), None).unwrap();
        let after_first = est.belief();
        let next = frame(1, 1, 3.0, b);
        let prior = est.predict_to(&next);
        // The station changed: the stage's move is fed forward (the estimate moves with it).
        let moved = (prior.state.p - after_first.state.p) - (b.p - a.p);
        assert!(moved.norm() < 1e-3, "fed-forward move off by {moved}");
        assert!(prior.cov.trace() > after_first.cov.trace());
        // A step with no landmarks starves from exactly that prior (x inflation).
        let r = est.step(&next, [], None).unwrap();
        assert_eq!(r.report.starvation, 1);
        assert_eq!(r.belief.state, prior.state);
        let k = config.estimator.starvation.covariance_inflation;
        assert!((r.belief.cov - prior.cov * k).amax() < 1e-12 * prior.cov.amax());
    }

    #[test]
    fn at_rest_the_pose_is_carried_unchanged_and_between_stations_it_grows() {
        let (config, model, rig) = setup();
        let a = rig.camera_pose(rig.rail_for_standoff(0.3), 0.0);
        let (x, cov) = Mekf::configured_prior(&config.estimator.initial, &a);
        let belief =
            Belief { state: State { v: Vector3::new(1e-4, 0.0, 0.0), ..x }, cov: cov * 1e-6 };
        let (params, ff) = (&model.params, model.feed_forward);
        let pose_block = |c: &Mat9| c.fixed_view::<3, 3>(P, P).into_owned();
        let att_block = |c: &Mat9| c.fixed_view::<3, 3>(TH, TH).into_owned();
        // Two frames of one station, 2 s apart: the pose neither moves with the velocity nor
        // gains process noise; the zero-velocity update pins the velocity.
        let held = carry(params, ff, &frame(0, 0, 0.0, a), &belief, &frame(1, 0, 2.0, a));
        assert_eq!(held.state.p, belief.state.p);
        assert_eq!(held.state.q, belief.state.q);
        assert!((pose_block(&held.cov) - pose_block(&belief.cov)).amax() < 1e-18);
        assert_eq!(att_block(&held.cov), att_block(&belief.cov));
        assert!(held.state.v.norm() < belief.state.v.norm());
        // Between stations the same 2 s propagate: the covariance grows.
        let b = rig.camera_pose(rig.rail_for_standoff(0.2), 0.0);
        let moved = carry(params, ff, &frame(0, 0, 0.0, a), &belief, &frame(1, 1, 2.0, b));
        assert!(pose_block(&moved.cov).trace() > pose_block(&belief.cov).trace());
        assert!(att_block(&moved.cov).trace() > att_block(&belief.cov).trace());
    }

    #[test]
    fn a_filter_resumed_from_its_published_belief_goes_on_as_the_uninterrupted_one() {
        let (config, fiducial, rig) = setup();
        let a = rig.camera_pose(rig.rail_for_standoff(0.5), 0.0);
        // And a model whose published estimates carry a survey's consider term.
        let cov = PoseCov {
            p: nalgebra::Matrix3::identity() * 4e-8,
            th: nalgebra::Matrix3::identity() * 1e-9,
        };
        let surveyed = Model { survey_poses: SurveyPoses(vec![(a, cov)]), ..fiducial.clone() };
        // And one surveyed 6 deg off its view, whose estimates carry the shared off-survey term.
        let turned = rig.camera_pose(rig.rail_for_standoff(0.5), 0.1);
        let shared = SharedOffSurvey { turn_rad_per_deg: 3e-4, range_m_per_deg: 5e-5 };
        let off = Model {
            survey_poses: SurveyPoses(vec![(turned, cov)]),
            shared_off_survey: Some(shared),
            ..fiducial.clone()
        };
        let f0 = frame(0, 0, 0.0, a);
        let term = off.shared_off_survey(&a, &f0).unwrap();
        // 5.7 deg of the view off, 0.3 mrad a degree at 0.4 m: 2.0 mrad at 0.5 m of stand-off
        // (0.53 m from the facing corners' centroid, as the square root of the depth).
        let turn = term.fixed_view::<3, 3>(TH, TH).norm().sqrt();
        assert!((1.9e-3..2.1e-3).contains(&turn), "{turn}");
        for model in [fiducial, surveyed, off] {
            resumed_goes_on(&config, model, &rig);
        }
    }

    fn resumed_goes_on(config: &Config, model: Model, rig: &Rig) {
        let a = rig.camera_pose(rig.rail_for_standoff(0.5), 0.0);
        let b = rig.camera_pose(rig.rail_for_standoff(0.4), 0.0);
        let (x, cov) = Mekf::configured_prior(&config.estimator.initial, &a);
        let mut whole = Estimator::new(model.clone(), Belief { state: x, cov });
        let f0 = frame(0, 0, 0.0, a);
        let published = whole.step(&f0, pixels(&model, &a), None).unwrap().belief;
        // Restarted from what was published (no inflation): the next station, same result.
        let mut resumed = Estimator::resume(model.clone(), published.restarted(1.0), f0);
        let f1 = frame(1, 1, 3.0, b);
        let w = whole.step(&f1, pixels(&model, &b), None).unwrap().belief;
        let r = resumed.step(&f1, pixels(&model, &b), None).unwrap().belief;
        assert!((w.state.p - r.state.p).norm() < 1e-12);
        assert!((w.cov - r.cov).amax() < 1e-12 * w.cov.amax());
        // Inflated: the prior widens by the factor, and an inflation below 1 is taken as 1.
        assert_eq!(published.restarted(4.0).cov, published.cov * 4.0);
        assert_eq!(published.restarted(0.5).cov, published.cov);
        // The resumed filter refuses a frame older than the one it resumed after.
        let mut again = Estimator::resume(model.clone(), published, f1);
        assert!(again.step(&f0, pixels(&model, &a), None).is_err());
    }

    #[test]
    fn repeated_frames_of_a_biased_landmark_add_only_the_information_their_mean_has() {
        // A bias of 0.1 px at 0.5 m.
        let r = RepeatNoise {
            white_px: 0.3,
            bias_px_per_m: 0.2,
            bias_px: 0.0,
            light_px_per_deg: 0.0,
            view_px_per_deg: 0.0,
            oblique_bias: false,
            marker_shared: None,
        };
        // Frame 1: bias and white together.
        let sigma =
            |k: u32, depth: f64| repeat_sigma(k, r.bias(depth, OffSurvey::default()), r.white_px);
        assert!((sigma(1, 0.5) - (0.01f64 + 0.09).sqrt()).abs() < 1e-12);
        // The information of k frames adds up to that of their mean: 1 / (b^2 + w^2 / k).
        for k in [2u32, 5, 20] {
            let info: f64 = (1..=k).map(|j| sigma(j, 0.5).powi(-2)).sum();
            assert!((info - 1.0 / (0.01 + 0.09 / k as f64)).abs() < 1e-9 * info, "k = {k}");
        }
        assert!(sigma(20, 0.5) > sigma(2, 0.5));
        // Twice as far, twice the bias.
        assert!((sigma(1, 1.0) - (0.04f64 + 0.09).sqrt()).abs() < 1e-12);
        // Without a bias, frames are independent: each keeps the white sigma.
        assert!((repeat_sigma(7, 0.0, 0.3) - 0.3).abs() < 1e-12);
        // The parts of the bias add in quadrature: depth, a fixed offset, the light's angle,
        // the view's (given at 0.4 m, in pixels as 1 / depth: 0.3 px there, 0.24 at 0.5 m).
        let n = RepeatNoise { bias_px: 0.4, light_px_per_deg: 0.05, view_px_per_deg: 0.1, ..r };
        let off = OffSurvey { light_deg: 20.0, view_deg: 3.0 };
        let view = 0.3 * VIEW_REFERENCE_M / 0.5;
        assert!((n.bias(0.5, off) - (0.01f64 + 0.16 + 1.0 + view * view).sqrt()).abs() < 1e-12);
        let only_view =
            RepeatNoise { bias_px_per_m: 0.0, bias_px: 0.0, light_px_per_deg: 0.0, ..n };
        assert!((only_view.bias(0.2, off) - 2.0 * only_view.bias(0.4, off)).abs() < 1e-12);
        // Seen at 60 deg (oblique scale 2): the white noise doubles; a corner's held bias does
        // not, a natural feature's (`oblique_bias`) does.
        assert_eq!(
            r.seen(2.0, 0.5, OffSurvey::default()),
            (r.bias(0.5, OffSurvey::default()), 0.6)
        );
        let natural = RepeatNoise { oblique_bias: true, ..r };
        assert_eq!(
            natural.seen(2.0, 0.5, OffSurvey::default()),
            (2.0 * r.bias(0.5, OffSurvey::default()), 0.6)
        );
        // A marker whose corners share half their bias (RMS) is four independent corners.
        for k in [1u32, 3] {
            let m = marker_noise(7, k, 0.1, 0.5, 0.3);
            let alone = repeat_sigma(k, 0.1, 0.3).powi(2);
            assert!((m.shift_var - alone).abs() < 1e-12 && (m.shape_var - alone).abs() < 1e-12);
        }
        // Sharing less, the shift is known better and the shape worse; a corner on its own
        // keeps the bias it has.
        let m = marker_noise(7, 1, 0.1, 0.17, 0.0);
        assert!(m.shift_var < 0.01 && m.shape_var > 0.01);
        assert!(((m.shift_var + 3.0 * m.shape_var) / 4.0 - 0.01).abs() < 1e-12);
    }

    #[test]
    fn a_frame_with_too_little_in_view_coasts_and_an_old_frame_is_refused() {
        let (config, model, rig) = setup();
        let a = rig.camera_pose(rig.rail_for_standoff(0.4), 0.0);
        let (x, cov) = Mekf::configured_prior(&config.estimator.initial, &a);
        let mut est = Estimator::new(model, Belief { state: x, cov });
        let coasted = est.step(&frame(5, 0, 0.0, a), [], Some(0)).unwrap();
        assert!(coasted.report.coasted && coasted.report.starvation == 0);
        assert_eq!(
            est.step(&frame(4, 0, 0.1, a), [], None),
            Err(EstimatorError::OutOfOrder { seq: 4, last: 5 })
        );
    }

    #[test]
    fn a_broken_covariance_is_an_error_not_starvation() {
        let (config, model, rig) = setup();
        let a = rig.camera_pose(rig.rail_for_standoff(0.4), 0.0);
        let (x, _) = Mekf::configured_prior(&config.estimator.initial, &a);
        let mut cov = Mat9::identity() * 1e-4;
        cov[(0, 0)] = -1.0;
        let mut est = Estimator::new(model.clone(), Belief { state: x, cov });
        let e = est.step(&frame(0, 0, 0.0, a), pixels(&model, &a), None).unwrap_err();
        assert!(
            matches!(e, EstimatorError::Filter { seq: 0, err: MekfError::NotPositiveDefinite(_) }),
            "{e}"
        );
    }

    #[test]
    fn natural_maps_widen_each_landmarks_noise_by_the_map_error() {
        let (config, model, rig) = setup();
        let a = rig.camera_pose(rig.rail_for_standoff(0.3), 0.0);
        let (_, cov) = Mekf::configured_prior(&config.estimator.initial, &a);
        let start = Belief { state: State { p: a.p, v: nalgebra::Vector3::zeros(), q: a.q }, cov };
        let px = pixels(&model, &a);
        let exact = Estimator::new(model.clone(), start)
            .step(&frame(0, 0, 0.0, a), px.clone(), None)
            .unwrap();
        let loose = Model { map_sigma_m: Some(1e-3), ..model };
        let widened = Estimator::new(loose, start).step(&frame(0, 0, 0.0, a), px, None).unwrap();
        // Same pixels, larger noise: a smaller NIS and a wider posterior.
        assert!(widened.report.nis < exact.report.nis);
        assert!(widened.belief.cov.trace() > exact.belief.cov.trace());
    }

    #[test]
    fn a_natural_map_under_another_light_than_its_surveys_is_trusted_less_and_not_by_repetition() {
        let (config, model, rig) = setup();
        let a = rig.camera_pose(rig.rail_for_standoff(0.3), 0.0);
        let (_, cov) = Mekf::configured_prior(&config.estimator.initial, &a);
        let start = Belief { state: State { p: a.p, v: nalgebra::Vector3::zeros(), q: a.q }, cov };
        let px = pixels(&model, &a);
        let mut natural = config.natural.clone();
        natural.repeat_noise.enabled = true;
        let repeat = RepeatNoise::natural(&natural).unwrap();
        // A first observation keeps natural.sigma_px: white and held parts together.
        let first = repeat_sigma(1, repeat.bias(0.3, OffSurvey::default()), repeat.white_px);
        assert!((first - natural.sigma_px).abs() < 1e-12);
        let d = config.light.distance_m;
        let arm_40_el_30 =
            Light { level: 1.0, arm_rad: 40f64.to_radians(), elevation_rad: 30f64.to_radians() };
        let at = rig.light_position_body(&arm_40_el_30, d, 0.0);
        let ids = model.map.iter().map(|l| l.id as usize + 1).max().unwrap();
        let lights = SurveyLights::new(vec![vec![at]; ids], rig.clone(), d);
        let model = Model { repeat: Some(repeat), survey_lights: lights, ..model };
        let under = |arm: f64, el: f64, frames: u64| {
            let light =
                Light { level: 1.0, arm_rad: arm.to_radians(), elevation_rad: el.to_radians() };
            let mut est = Estimator::new(model.clone(), start);
            let mut last = None;
            for k in 0..frames {
                let f = FrameMeta { light, ..frame(k, 0, k as f64, a) };
                last = Some(est.step(&f, px.clone(), None).unwrap());
            }
            last.unwrap().belief.cov.fixed_view::<3, 3>(0, 0).trace()
        };
        let surveyed = under(40.0, 30.0, 1);
        let grazing = under(20.0, 12.0, 1);
        assert!(grazing > 1.5 * surveyed, "{grazing} {surveyed}");
        // Ten frames at rest under the other light: what is held does not average away.
        let ten = under(20.0, 12.0, 10);
        assert!(ten > 0.7 * grazing, "{ten} {grazing}");
    }

    /// The published estimate carries the survey's pose covariance of the nearest survey view,
    /// on top of the filter's own; the filter's own belief is untouched by it.
    #[test]
    fn a_natural_estimate_adds_its_nearest_survey_views_covariance() {
        let (config, model, rig) = setup();
        let (near, far) = (rig.rail_for_standoff(0.3), rig.rail_for_standoff(0.6));
        let (a, b) = (rig.camera_pose(near, 0.0), rig.camera_pose(far, 0.0));
        let cov = |s: f64| PoseCov {
            p: nalgebra::Matrix3::identity() * s * s,
            th: nalgebra::Matrix3::identity() * (s * 0.1).powi(2),
        };
        let survey = SurveyPoses(vec![(a, cov(1e-4)), (b, cov(3e-4))]);
        assert_eq!(survey.nearest(&(a.p + Vector3::new(0.0, 0.0, 0.01))), Some(&cov(1e-4)));
        assert_eq!(survey.nearest(&b.p), Some(&cov(3e-4)));
        // Seen from a survey view, a point is 0 deg off it; from that view turned by 5 deg
        // about the point, 5 deg.
        let x = Vector3::new(0.0, 0.0, 0.01);
        assert!(survey.off_view_deg(&x, &a.p) < 1e-6);
        let turned =
            x + nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), 5f64.to_radians())
                * (a.p - x);
        let off = survey.off_view_deg(&x, &turned);
        assert!((off - 5.0).abs() < 1e-9 || (off < 5.0 && off > 4.0), "{off}");
        assert_eq!(SurveyPoses::default().off_view_deg(&x, &turned), 0.0);

        let (_, p0) = Mekf::configured_prior(&config.estimator.initial, &a);
        let start = Belief { state: State { p: a.p, v: Vector3::zeros(), q: a.q }, cov: p0 };
        let px = pixels(&model, &a);
        let plain =
            Estimator::new(model.clone(), start).step(&frame(0, 0, 0.0, a), px.clone(), None);
        let with = Model { survey_poses: survey, ..model };
        let mut filter = Estimator::new(with, start);
        let considered = filter.step(&frame(0, 0, 0.0, a), px, None).unwrap();
        let plain = plain.unwrap();
        assert_eq!(considered.belief.state, plain.belief.state);
        let added = considered.belief.cov - plain.belief.cov;
        assert!((added.fixed_view::<3, 3>(P, P) - cov(1e-4).p).norm() < 1e-18);
        assert!((added.fixed_view::<3, 3>(TH, TH) - cov(1e-4).th).norm() < 1e-18);
        assert_eq!(added.fixed_view::<3, 3>(crate::mekf::V, crate::mekf::V).norm(), 0.0);
        // The filter carries on from its own covariance, not the published one.
        assert_eq!(filter.belief(), plain.belief);
    }
}
