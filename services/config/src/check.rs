//! Validation of a parsed config, section by section. Each section checks its own fields with
//! paths relative to itself ([`Validator::at`] prefixes the section's YAML path), so a field's
//! name is written once, beside the check; [`Config::check`] adds what spans sections (GPIO
//! pins, stations inside the rail's travel, sizes the camera sources need).

use std::collections::BTreeMap;
use std::fmt;
use std::path::Path;

use super::*;

/// Highest step rate the step thread is asked for (a 25 us period still leaves the spin wait
/// room on a Pi 5).
pub const MAX_STEP_RATE_HZ: f64 = 40_000.0;

/// Collects problems; `at` scopes the checks of a section under its path.
#[derive(Default)]
pub(super) struct Validator {
    prefix: Vec<String>,
    pub(super) problems: Vec<Problem>,
}

impl Validator {
    /// Check the section at `name` (a field, or `name[k]`) with paths relative to it.
    pub(super) fn at(&mut self, name: impl fmt::Display, f: impl FnOnce(&mut Self)) {
        self.prefix.push(name.to_string());
        f(self);
        self.prefix.pop();
    }

    fn path(&self, field: &str) -> String {
        self.prefix.iter().map(String::as_str).chain([field]).collect::<Vec<_>>().join(".")
    }

    pub(super) fn push(&mut self, field: &str, value: impl fmt::Display, reason: &str) {
        let path = self.path(field);
        self.push_at(&path, value, reason);
    }

    /// A problem at a full path (for checks that span sections).
    pub(super) fn push_at(&mut self, path: &str, value: impl fmt::Display, reason: &str) {
        self.problems.push(Problem {
            path: path.into(),
            value: value.to_string(),
            reason: reason.into(),
        });
    }

    pub(super) fn finish(self, file: &Path) -> Result<(), ConfigError> {
        if self.problems.is_empty() {
            Ok(())
        } else {
            Err(ConfigError::Invalid { file: file.to_owned(), problems: self.problems })
        }
    }

    fn positive(&mut self, field: &str, x: f64) {
        if !(x > 0.0 && x.is_finite()) {
            self.push(field, x, "must be positive and finite");
        }
    }

    fn nonnegative(&mut self, field: &str, x: f64) {
        if !(x >= 0.0 && x.is_finite()) {
            self.push(field, x, "must be zero or positive and finite");
        }
    }

    fn range(&mut self, field: &str, x: impl Into<f64>, lo: f64, hi: f64) {
        let x = x.into();
        if !(x >= lo && x <= hi) {
            self.push(field, x, &format!("must lie in [{lo}, {hi}]"));
        }
    }

    fn unit_vector(&mut self, field: &str, a: [f64; 3]) {
        let n = norm3(a);
        if !(n > 1e-9 && n.is_finite()) {
            self.push(field, format!("{a:?}"), "must be a non-zero direction");
        } else if (n - 1.0).abs() > 1e-3 {
            self.push(
                field,
                format!("{a:?}"),
                &format!("must be a unit vector (its norm is {n:.4})"),
            );
        }
    }
}

fn norm3(a: [f64; 3]) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

impl Config {
    pub(super) fn check(&self, v: &mut Validator) {
        v.at("camera", |v| self.camera.check(v));
        v.at("body", |v| self.body.check(v));
        v.at("stage", |v| self.stage.check(v));
        v.at("light", |v| self.light.check(v));
        v.at("estimator", |v| self.estimator.check(v));
        v.at("run", |v| self.run.check(v, &self.stage, &self.body));
        v.at("simulator", |v| self.simulator.check(v, &self.stage));
        v.at("calibration", |v| self.calibration.check(v));
        v.at("capture", |v| self.capture.check(v));
        v.at("detector", |v| self.detector.check(v));
        v.at("natural", |v| self.natural.check(v));
        v.at("ipc", |v| self.ipc.check(v));
        self.check_pins(v);
        if !self.camera.width_px.is_multiple_of(2) || !self.camera.height_px.is_multiple_of(2) {
            v.push_at(
                "camera.width_px",
                self.camera.width_px,
                "YUV420 needs an even width and height",
            );
        }
    }

    /// GPIO: BCM 0..=27, every pin used once, the light on a hardware PWM pin.
    fn check_pins(&self, v: &mut Validator) {
        let s = &self.stage;
        let mut pins: BTreeMap<u8, Vec<String>> = BTreeMap::new();
        for (axis, a) in [("rail", &s.rail), ("turntable", &s.turntable)] {
            for (name, pin) in [
                ("step", a.pins.step),
                ("dir", a.pins.dir),
                ("enable", a.pins.enable),
                ("limit", a.pins.limit),
            ] {
                pins.entry(pin).or_default().push(format!("stage.{axis}.pins.{name}"));
            }
        }
        pins.entry(self.light.pwm_pin).or_default().push("light.pwm_pin".into());
        for (pin, users) in &pins {
            if *pin > 27 {
                for u in users {
                    v.push_at(u, pin, "not a BCM GPIO of the 40-pin header (0..=27)");
                }
            }
            if users.len() > 1 {
                v.push_at(&users[1], pin, &format!("GPIO {pin} is already used by {}", users[0]));
            }
        }
        if ![12u8, 13, 18, 19].contains(&self.light.pwm_pin) {
            v.push_at(
                "light.pwm_pin",
                self.light.pwm_pin,
                "no hardware PWM on this pin (use 12, 13, 18 or 19)",
            );
        }
    }
}

impl CameraConfig {
    fn check(&self, v: &mut Validator) {
        v.range("width_px", self.width_px, 16.0, 16384.0);
        v.range("height_px", self.height_px, 16.0, 16384.0);
        v.positive("fx_px", self.fx_px);
        v.positive("fy_px", self.fy_px);
        v.range("cx_px", self.cx_px, 0.0, self.width_px as f64);
        v.range("cy_px", self.cy_px, 0.0, self.height_px as f64);
        let d = &self.distortion;
        v.at("distortion", |v| {
            for (name, k) in [("k1", d.k1), ("k2", d.k2), ("p1", d.p1), ("p2", d.p2), ("k3", d.k3)]
            {
                v.range(name, k, -2.0, 2.0);
            }
        });
        if self.fx_px > 0.0 {
            let hfov = 2.0 * (self.width_px as f64 / 2.0 / self.fx_px).atan().to_degrees();
            if (hfov - self.hfov_deg).abs() > 1.0 || !self.hfov_deg.is_finite() {
                v.push(
                    "hfov_deg",
                    self.hfov_deg,
                    &format!("fx_px and width_px give {hfov:.2} deg; update one of them"),
                );
            }
        }
    }
}

impl BodyConfig {
    fn check(&self, v: &mut Validator) {
        for (i, a) in self.semi_axes_m.iter().enumerate() {
            v.range(&format!("semi_axes_m[{i}]"), *a, 0.005, 1.0);
        }
        v.range("marker_size_m", self.marker_size_m, 0.002, 0.2);
        v.range("quiet_zone_cells", self.quiet_zone_cells, 1.0, 8.0);
        let pad = self.pad_side();
        let (p, dict) = (&self.placement, self.marker_dictionary);
        v.at("placement", |v| {
            v.range("count", p.count, 1.0, 1024.0);
            if p.count as usize > dict.size() {
                v.push("count", p.count, &format!("{dict} holds only {} markers", dict.size()));
            }
            let min = pad * std::f64::consts::SQRT_2;
            if p.min_separation_m < min {
                v.push(
                    "min_separation_m",
                    p.min_separation_m,
                    &format!(
                        "pads of {:.1} mm (marker plus quiet zone) would overlap: need at least \
                         {min:.4} m",
                        pad * 1e3
                    ),
                );
            }
            v.range("density_bias", p.density_bias, 0.0, 0.95);
            v.unit_vector("dense_direction", p.dense_direction);
            v.at("bald_patch", |v| {
                v.unit_vector("direction", p.bald_patch.direction);
                v.range("half_angle_deg", p.bald_patch.half_angle_deg, 0.0, 90.0);
            });
        });
    }
}

impl StageConfig {
    fn check(&self, v: &mut Validator) {
        v.at("rail", |v| self.rail.check(v));
        v.at("turntable", |v| self.turntable.check(v));
        v.nonnegative("settle_s", self.settle_s);
        let g = &self.geometry;
        v.at("geometry", |v| {
            v.unit_vector("rail_axis", g.rail_axis);
            v.unit_vector("up_axis", g.up_axis);
            v.unit_vector("turntable_axis", g.turntable_axis);
            v.positive("rail_zero_m", g.rail_zero_m);
            let dot: f64 = g.rail_axis.iter().zip(&g.up_axis).map(|(a, b)| a * b).sum();
            if dot.abs() > 0.99 * norm3(g.rail_axis) * norm3(g.up_axis) {
                v.push(
                    "up_axis",
                    format!("{:?}", g.up_axis),
                    "parallel to rail_axis: the camera's roll is undefined",
                );
            }
            v.nonnegative("mount_offset_sigma_m", g.mount_offset_sigma_m);
            table_error(v, "turntable_error_deg", g.turntable_error_deg);
            v.range("turntable_error_sigma_deg", g.turntable_error_sigma_deg, 0.0, 5.0);
            v.range("angle_sigma_deg", g.angle_sigma_deg, 0.0, 10.0);
            for (i, r) in g.mount_rotation_deg.iter().enumerate() {
                v.range(&format!("mount_rotation_deg[{i}]"), *r, -30.0, 30.0);
            }
            if let Some(c) = &g.calibrated {
                v.at("calibrated", |v| {
                    v.positive("position_sigma_m", c.position_sigma_m);
                    v.positive("attitude_sigma_deg", c.attitude_sigma_deg);
                    v.nonnegative("rms_px", c.rms_px);
                });
            }
        });
    }
}

/// A once-per-revolution angle error: a few degrees would be a broken table, not an error.
fn table_error(v: &mut Validator, field: &str, e: [f64; 2]) {
    for (i, x) in e.iter().enumerate() {
        v.range(&format!("{field}[{i}]"), *x, -5.0, 5.0);
    }
}

impl AxisConfig {
    fn check(&self, v: &mut Validator) {
        v.range("steps_per_rev", self.steps_per_rev, 1.0, 100000.0);
        if ![1, 2, 4, 8, 16, 32, 64, 128, 256].contains(&self.microsteps) {
            v.push("microsteps", self.microsteps, "must be a power of two from 1 to 256");
        }
        let max_micro = match self.driver {
            Driver::A4988 => 16,
            Driver::Drv8825 => 32,
            Driver::Tmc2209 => 256,
        };
        if self.microsteps > max_micro {
            v.push(
                "microsteps",
                self.microsteps,
                &format!("the {:?} driver supports at most {max_micro}", self.driver),
            );
        }
        v.positive("unit_per_rev", self.unit_per_rev);
        v.positive("travel", self.travel);
        v.positive("max_speed", self.max_speed);
        v.positive("acceleration", self.acceleration);
        let h = &self.homing;
        v.at("homing", |v| {
            v.positive("seek_speed", h.seek_speed);
            v.positive("slow_speed", h.slow_speed);
            if h.slow_speed >= h.seek_speed {
                v.push(
                    "slow_speed",
                    h.slow_speed,
                    "must be slower than seek_speed (two-speed homing)",
                );
            }
            if h.seek_speed > self.max_speed {
                v.push("seek_speed", h.seek_speed, "faster than max_speed");
            }
            v.positive("backoff", h.backoff);
            v.positive("timeout_s", h.timeout_s);
            if h.max_travel < self.travel {
                v.push(
                    "max_travel",
                    h.max_travel,
                    "shorter than the travel: homing could give up before reaching the switch",
                );
            }
            v.positive("debounce_s", h.debounce_s);
            if let Some(phase) = h.trigger_phase {
                let cycle = 4 * self.microsteps;
                if phase >= cycle {
                    v.push(
                        "trigger_phase",
                        phase,
                        &format!(
                            "must lie in [0, {cycle}): a phase cycle is four full steps of {} \
                             microsteps",
                            self.microsteps
                        ),
                    );
                }
                if self.driver != Driver::Tmc2209 {
                    v.push(
                        "trigger_phase",
                        phase,
                        &format!(
                            "needs a driver whose microstep counter can be read (tmc2209 over \
                             its UART); the {:?} has none: set it to null",
                            self.driver
                        ),
                    );
                }
            }
        });
        let d = &self.drive_error;
        v.at("drive_error", |v| {
            v.range("microstep", d.microstep, 0.0, 0.5);
            v.nonnegative("per_motor_rev", d.per_motor_rev);
        });
        if let Some(u) = &self.uart {
            v.at("uart", |v| {
                if u.address > 3 {
                    v.push("address", u.address, "a TMC2209's address is 0..=3 (MS1, MS2)");
                }
                if u.device.as_os_str().is_empty() {
                    v.push("device", "\"\"", "empty: name the serial device (/dev/ttyAMA0)");
                }
            });
        }
        v.nonnegative("backlash", self.backlash);
        let a = &self.approach;
        if a.direction != Approach::Direct {
            v.at("approach", |v| {
                if a.overshoot <= self.backlash {
                    v.push(
                        "overshoot",
                        a.overshoot,
                        &format!(
                            "must exceed the backlash ({}) for the last leg to take it up",
                            self.backlash
                        ),
                    );
                }
                if a.overshoot >= h.backoff {
                    v.push(
                        "overshoot",
                        a.overshoot,
                        &format!(
                            "must be shorter than homing.backoff ({}): the overshoot below \
                             position 0 must stay clear of the switch",
                            h.backoff
                        ),
                    );
                }
            });
        }
        // Software step generation: one thread, a sleep-then-spin wait per step.
        let step = self.unit_per_rev / (self.steps_per_rev as f64 * self.microsteps as f64);
        let rate = self.max_speed / step;
        if rate > MAX_STEP_RATE_HZ {
            v.push(
                "max_speed",
                self.max_speed,
                &format!(
                    "needs {rate:.0} steps/s at {} microsteps; software step generation is \
                     limited to {MAX_STEP_RATE_HZ:.0}",
                    self.microsteps
                ),
            );
        }
    }
}

impl LightConfig {
    fn check(&self, v: &mut Validator) {
        // A config from before the arm became a sweep axis: say where the value goes now.
        for (field, value, to) in [
            ("arm_angle_deg", self.arm_angle_deg, "run.light_arm_deg"),
            ("elevation_deg", self.elevation_deg, "run.light_elevation_deg"),
        ] {
            if let Some(x) = value {
                v.push(field, x, &format!("moved to {to}, a list of sweep settings: {to}: [{x}]"));
            }
        }
        v.positive("distance_m", self.distance_m);
        v.range("pwm_frequency_hz", self.pwm_frequency_hz, 50.0, 1.0e6);
    }
}

impl EstimatorConfig {
    fn check(&self, v: &mut Validator) {
        v.positive("sigma_pixel", self.sigma_pixel);
        v.range("restart_inflation", self.restart_inflation, 1.0, 1.0e6);
        let rn = &self.repeat_noise;
        v.at("repeat_noise", |v| {
            v.nonnegative("white_px", rn.white_px);
            v.nonnegative("bias_px_per_m", rn.bias_px_per_m);
            if !(rn.marker_shared > 0.0 && rn.marker_shared < 1.0) {
                v.push(
                    "marker_shared",
                    rn.marker_shared,
                    "must lie strictly between 0 and 1 (0.5: four corners erring independently)",
                );
            }
            if rn.enabled && rn.white_px + rn.bias_px_per_m <= 0.0 {
                v.push(
                    "bias_px_per_m",
                    rn.bias_px_per_m,
                    "white_px and bias_px_per_m cannot both be 0 when enabled",
                );
            }
        });
        v.at("at_rest", |v| v.positive("velocity_sigma_mps", self.at_rest.velocity_sigma_mps));
        let pn = &self.process_noise;
        v.at("process_noise", |v| {
            v.nonnegative("accel_psd", pn.accel_psd);
            v.nonnegative("attitude_psd", pn.attitude_psd);
            v.range("feed_forward_fraction", pn.feed_forward_fraction, 0.0, 1.0);
        });
        let it = &self.iterations;
        v.at("iterations", |v| {
            v.range("max", it.max, 1.0, 100.0);
            v.positive("tol_position_m", it.tol_position_m);
            v.positive("tol_attitude_rad", it.tol_attitude_rad);
        });
        if !(self.gate.probability > 0.5 && self.gate.probability < 1.0) {
            v.at("gate", |v| v.push("probability", self.gate.probability, "must lie in (0.5, 1)"));
        }
        let st = &self.starvation;
        v.at("starvation", |v| {
            v.range("min_accepted", st.min_accepted, 3.0, 1000.0);
            v.range(
                "min_accepted_wide_prior",
                st.min_accepted_wide_prior,
                st.min_accepted as f64,
                1000.0,
            );
            v.range("wide_prior_attitude_deg", st.wide_prior_attitude_deg, 0.001, 90.0);
            v.range("gate_growth", st.gate_growth, 1.0, 100.0);
            v.range("max_gate_factor", st.max_gate_factor, 1.0, 1.0e6);
            v.range("covariance_inflation", st.covariance_inflation, 1.0, 100.0);
        });
        let fl = &self.covariance_floor;
        v.at("covariance_floor", |v| {
            v.positive("position_m", fl.position_m);
            v.positive("attitude_deg", fl.attitude_deg);
        });
        let i = &self.initial;
        v.at("initial", |v| {
            v.positive("sigma_position_m", i.sigma_position_m);
            v.positive("sigma_velocity_mps", i.sigma_velocity_mps);
            v.positive("sigma_attitude_deg", i.sigma_attitude_deg);
            v.range("attitude_offset_deg", i.attitude_offset_deg, -90.0, 90.0);
            if i.attitude_offset_deg != 0.0 {
                v.unit_vector("attitude_offset_axis", i.attitude_offset_axis);
            }
        });
    }
}

impl RunConfig {
    fn check(&self, v: &mut Validator, stage: &StageConfig, body: &BodyConfig) {
        if self.stations_m.is_empty() {
            v.push("stations_m", "[]", "at least one station is needed");
        }
        let (travel, zero) = (stage.rail.travel, stage.geometry.rail_zero_m);
        let largest_axis = body.semi_axes_m.iter().cloned().fold(0.0, f64::max);
        for (k, d) in self.stations_m.iter().enumerate() {
            let rail = zero - d;
            let field = format!("stations_m[{k}]");
            if !(0.0..=travel).contains(&rail) || !d.is_finite() {
                v.push(
                    &field,
                    d,
                    &format!(
                        "rail position {rail:.4} m is outside the travel [0, {travel}] (stand-off \
                         range {:.3}..{:.3} m)",
                        zero - travel,
                        zero
                    ),
                );
            } else if *d <= largest_axis {
                v.push(&field, d, "the camera would be inside the body");
            }
        }
        if self.turntable_deg.is_empty() {
            v.push("turntable_deg", "[]", "at least one angle is needed");
        }
        let tt_travel = stage.turntable.travel.to_degrees();
        for (k, a) in self.turntable_deg.iter().enumerate() {
            if !(0.0..=tt_travel).contains(a) {
                v.push(
                    &format!("turntable_deg[{k}]"),
                    a,
                    &format!("outside the turntable travel [0, {tt_travel:.1}] deg"),
                );
            }
        }
        if self.light_levels.is_empty() {
            v.push("light_levels", "[]", "at least one level is needed");
        }
        for (k, l) in self.light_levels.iter().enumerate() {
            v.range(&format!("light_levels[{k}]"), *l, 0.0, 1.0);
        }
        for (field, list, lo, hi) in [
            ("light_arm_deg", &self.light_arm_deg, -180.0, 180.0),
            ("light_elevation_deg", &self.light_elevation_deg, -89.0, 89.0),
        ] {
            if list.is_empty() {
                v.push(field, "[]", "at least one setting is needed");
            }
            for (k, x) in list.iter().enumerate() {
                v.range(&format!("{field}[{k}]"), *x, lo, hi);
            }
        }
        v.range("frames_per_station", self.frames_per_station, 1.0, 100000.0);
        v.range("max_restarts", self.max_restarts, 0.0, 100.0);
        v.positive("frame_interval_s", self.frame_interval_s);
        v.positive("converged_position_m", self.converged_position_m);
    }
}

impl SimulatorConfig {
    fn check(&self, v: &mut Validator, stage: &StageConfig) {
        v.nonnegative("pixel_noise_px", self.pixel_noise_px);
        v.range("dropout", self.dropout, 0.0, 0.99);
        v.range("outlier_fraction", self.outlier_fraction, 0.0, 0.5);
        v.range("max_incidence_deg", self.max_incidence_deg, 1.0, 89.0);
        v.nonnegative("edge_margin_px", self.edge_margin_px);
        if let Some(a) = &self.as_built {
            v.at("as_built", |v| {
                v.unit_vector("rail_axis", a.rail_axis);
                v.unit_vector("turntable_axis", a.turntable_axis);
                v.positive("rail_zero_m", a.rail_zero_m);
                for (i, r) in a.mount_rotation_deg.iter().enumerate() {
                    v.range(&format!("mount_rotation_deg[{i}]"), *r, -30.0, 30.0);
                }
                for (field, xs) in [
                    ("mount_offset_m", a.mount_offset_m),
                    ("turntable_pivot_m", a.turntable_pivot_m),
                ] {
                    for (i, x) in xs.iter().enumerate() {
                        v.range(&format!("{field}[{i}]"), *x, -0.05, 0.05);
                    }
                }
                table_error(v, "turntable_error_deg", a.turntable_error_deg);
                v.at("drive", |v| {
                    for (axis, d) in [("rail", &a.drive.rail), ("turntable", &a.drive.turntable)] {
                        v.at(axis, |v| {
                            for i in 0..2 {
                                v.range(&format!("microstep[{i}]"), d.microstep[i], -0.5, 0.5);
                            }
                            let unit_per_rev = match axis {
                                "rail" => stage.rail.unit_per_rev,
                                _ => stage.turntable.unit_per_rev,
                            };
                            for i in 0..2 {
                                let x = d.per_motor_rev[i];
                                if !x.is_finite() || x.abs() >= 0.1 * unit_per_rev {
                                    v.push(
                                        &format!("per_motor_rev[{i}]"),
                                        x,
                                        "must be finite and under a tenth of a motor revolution's travel",
                                    );
                                }
                            }
                        });
                    }
                });
            });
        }
        let rc = &self.render;
        v.at("render", |v| {
            v.range("exposure_dn", rc.exposure_dn, 1.0, 10000.0);
            v.range("gain", rc.gain, 0.1, 64.0);
            v.range("ambient", rc.ambient, 0.0, 1.0);
            v.positive("full_well_e", rc.full_well_e);
            v.nonnegative("read_noise_dn", rc.read_noise_dn);
            v.nonnegative("specular", rc.specular);
            v.range("shininess", rc.shininess, 1.0, 10000.0);
            v.range("defocus_sigma_px", rc.defocus_sigma_px, 0.0, 20.0);
            v.range("supersample", rc.supersample, 1.0, 8.0);
            v.range("supersample_contrast_dn", rc.supersample_contrast_dn, 0.0, 255.0);
            v.range("texture_px", rc.texture_px, 64.0, 16384.0);
            v.range("crater_count", rc.crater_count, 0.0, 100000.0);
            v.range("boulder_count", rc.boulder_count, 0.0, 100000.0);
            let r = &rc.relief;
            v.at("relief", |v| {
                v.range("crater_depth_to_diameter", r.crater_depth_to_diameter, 0.0, 0.5);
                v.range("rim_to_depth", r.rim_to_depth, 0.0, 1.0);
                v.range("boulder_height_to_diameter", r.boulder_height_to_diameter, 0.0, 1.0);
                v.range("light_radius_m", r.light_radius_m, 0.001, 0.5);
            });
        });
        let ss = &self.stage;
        v.at("stage", |v| {
            v.nonnegative("switch_latency_s", ss.switch_latency_s);
            v.nonnegative("switch_latency_jitter_s", ss.switch_latency_jitter_s);
            v.range("missed_step_probability", ss.missed_step_probability, 0.0, 0.5);
            v.at("rail", |v| ss.rail.check(v, &stage.rail));
            v.at("turntable", |v| ss.turntable.check(v, &stage.turntable));
        });
    }
}

impl SimAxisConfig {
    fn check(&self, v: &mut Validator, axis: &AxisConfig) {
        v.nonnegative("backlash", self.backlash);
        v.nonnegative("switch_repeatability", self.switch_repeatability);
        v.positive("switch_hysteresis", self.switch_hysteresis);
        if self.switch_hysteresis >= axis.homing.backoff {
            v.push(
                "switch_hysteresis",
                self.switch_hysteresis,
                "must be shorter than the homing backoff, or the switch never releases while homing",
            );
        }
        let cycle = 4.0 * axis.microsteps as f64;
        if !(self.microstep_phase >= 0.0 && self.microstep_phase < cycle) {
            v.push(
                "microstep_phase",
                self.microstep_phase,
                &format!("must lie in [0, {cycle}): four full steps of microsteps"),
            );
        }
    }
}

impl CalibrationConfig {
    fn check(&self, v: &mut Validator) {
        let cb = &self.board;
        v.at("board", |v| {
            v.range("squares_x", cb.squares_x, 3.0, 100.0);
            v.range("squares_y", cb.squares_y, 3.0, 100.0);
            v.positive("square_m", cb.square_m);
            if !(cb.marker_m > 0.0 && cb.marker_m < cb.square_m) {
                v.push("marker_m", cb.marker_m, "must be positive and smaller than square_m");
            }
            let markers = (cb.squares_x * cb.squares_y / 2) as usize;
            if cb.dictionary.size() < markers {
                v.push(
                    "dictionary",
                    cb.dictionary,
                    &format!("holds {} markers; the board needs {markers}", cb.dictionary.size()),
                );
            }
        });
        v.range("min_corners", self.min_corners, 6.0, 10000.0);
        v.range("min_views", self.min_views, 3.0, 1000.0);
    }
}

impl CaptureConfig {
    fn check(&self, v: &mut Validator) {
        let rp = &self.rpicam;
        v.at("rpicam", |v| {
            if rp.command.trim().is_empty() {
                v.push("command", "\"\"", "empty: name the program (rpicam-vid)");
            }
            v.range("framerate", rp.framerate, 0.1, 120.0);
            v.range("shutter_us", rp.shutter_us, 10.0, 1.0e7);
            if (rp.shutter_us as f64) * 1e-6 > 1.0 / rp.framerate {
                v.push(
                    "shutter_us",
                    rp.shutter_us,
                    &format!("longer than a frame at {} fps", rp.framerate),
                );
            }
            v.range("analogue_gain", rp.analogue_gain, 1.0, 16.0);
            v.range("discard_frames", rp.discard_frames, 0.0, 100.0);
            v.at("lock", |v| {
                // Camera Module 3: 0 (infinity) to about 15 dioptres (its close limit).
                v.range("lens_position", rp.lock.lens_position, 0.0, 32.0);
                let parts: Vec<&str> = rp.lock.mode.split(':').collect();
                let numeric = |s: &str| s.parse::<u32>().is_ok_and(|n| n > 0);
                if parts.len() != 4 || !parts[..3].iter().all(|p| numeric(p)) {
                    v.push(
                        "mode",
                        &rp.lock.mode,
                        "must be width:height:bit-depth:packing (1536:864:10:P)",
                    );
                }
            });
        });
        let vc = &self.v4l2;
        v.at("v4l2", |v| {
            v.range("device", vc.device, 0.0, 63.0);
            v.range("framerate", vc.framerate, 0.1, 240.0);
            v.range("discard_frames", vc.discard_frames, 0.0, 100.0);
        });
    }
}

impl DetectorConfig {
    fn check(&self, v: &mut Validator) {
        v.range("refine_win_cells", self.refine_win_cells, 0.05, 0.9);
        v.range("refine_win_max_px", self.refine_win_max_px, 1.0, 31.0);
        v.range("refine_max_iterations", self.refine_max_iterations, 1.0, 1000.0);
        v.positive("refine_min_accuracy", self.refine_min_accuracy);
        v.range("adaptive_thresh_win_min", self.adaptive_thresh_win_min, 3.0, 255.0);
        if self.adaptive_thresh_win_max < self.adaptive_thresh_win_min {
            v.push(
                "adaptive_thresh_win_max",
                self.adaptive_thresh_win_max,
                "smaller than adaptive_thresh_win_min",
            );
        }
        v.range("adaptive_thresh_win_step", self.adaptive_thresh_win_step, 1.0, 255.0);
        v.range("min_marker_perimeter_rate", self.min_marker_perimeter_rate, 0.001, 4.0);
        v.range("search_every", self.search_every, 1.0, 1e6);
        v.range("guide_max_px", self.guide_max_px, 0.01, 10.0);
    }
}

impl NaturalConfig {
    fn check(&self, v: &mut Validator) {
        if self.map.is_empty() {
            v.push("map", &self.map, "empty: name the natural map file");
        }
        let orb = &self.orb;
        v.at("orb", |v| {
            v.range("features", orb.features, 10.0, 100000.0);
            v.range("scale_factor", orb.scale_factor, 1.01, 2.0);
            v.range("levels", orb.levels, 1.0, 16.0);
            v.range("fast_threshold", orb.fast_threshold, 1.0, 255.0);
            v.range("edge_px", orb.edge_px, 3.0, 255.0);
            v.range("subpixel_win_px", orb.subpixel_win_px, 0.0, 15.0);
        });
        let rn = &self.repeat_noise;
        v.at("repeat_noise", |v| {
            v.nonnegative("light_px_per_deg", rn.light_px_per_deg);
            v.nonnegative("view_px_per_deg", rn.view_px_per_deg);
            v.nonnegative("turn_mrad_per_deg", rn.turn_mrad_per_deg);
            v.nonnegative("range_um_per_deg", rn.range_um_per_deg);
            if !(0.0..self.sigma_px).contains(&rn.white_px) {
                v.push(
                    "white_px",
                    rn.white_px,
                    "must lie in [0, natural.sigma_px): it is the part of sigma_px new every frame",
                );
            }
        });
        let klt = &self.klt;
        v.at("klt", |v| {
            v.range("window_px", klt.window_px, 5.0, 101.0);
            v.range("levels", klt.levels, 0.0, 8.0);
            v.positive("max_forward_backward_px", klt.max_forward_backward_px);
        });
        let a = &self.association;
        v.at("association", |v| {
            v.range("ratio", a.ratio, 0.1, 1.0);
            v.range("max_hamming", a.max_hamming, 1.0, 256.0);
            v.positive("window_sigma", a.window_sigma);
            v.positive("min_window_px", a.min_window_px);
            if a.max_window_px <= a.min_window_px {
                v.push("max_window_px", a.max_window_px, "must exceed min_window_px");
            }
            v.range("map_sigma_m", a.map_sigma_m, 0.0, 0.01);
            v.positive("truth_tolerance_m", a.truth_tolerance_m);
        });
        if self.max_tracks == 0 {
            v.push("max_tracks", self.max_tracks, "must be at least 1");
        }
        if self.redetect_below > self.max_tracks {
            v.push(
                "redetect_below",
                self.redetect_below,
                "larger than max_tracks: it would re-detect on every frame",
            );
        }
        v.positive("sigma_px", self.sigma_px);
        v.range("shared_px", self.shared_px, 0.0, 100.0);
        let d = &self.direct;
        v.at("direct", |v| {
            // The patch (testbed_scene::natural_map::PATCH_PX, 25) must hold the window warped
            // to 1.5 times its scale.
            if !(5..=13).contains(&d.window_px) || d.window_px.is_multiple_of(2) {
                v.push("window_px", d.window_px, "must be odd, 5 to 13");
            }
            v.range("max_shift_px", d.max_shift_px, 0.1, 20.0);
            v.range("min_ncc", d.min_ncc, -1.0, 1.0);
        });
        v.range("min_accepted", self.min_accepted, 6.0, 1000.0);
        v.range("marker_margin_m", self.marker_margin_m, 0.0, 0.02);
        v.range("max_incidence_deg", self.max_incidence_deg, 1.0, 89.0);
        let mb = &self.map_build;
        v.at("map_build", |v| {
            v.positive("merge_radius_m", mb.merge_radius_m);
            v.range("max_hamming", mb.max_hamming, 1.0, 256.0);
            v.range("min_observations", mb.min_observations, 1.0, 1e6);
            v.range("min_stations", mb.min_stations, 1.0, 1e6);
            v.positive("max_pose_sigma_m", mb.max_pose_sigma_m);
            v.positive("surface_sigma_m", mb.surface_sigma_m);
            v.range("min_parallax_deg", mb.min_parallax_deg, 0.0, 90.0);
        });
    }
}

impl IpcConfig {
    fn check(&self, v: &mut Validator) {
        if let Some(why) = super::domain_problem(&self.domain, super::MAX_DOMAIN_LEN) {
            v.push("domain", &self.domain, &why);
        }
        v.range("frame_buffers", self.frame_buffers, 1.0, 64.0);
        v.range("observation_buffers", self.observation_buffers, 1.0, 1024.0);
        v.range("estimate_buffers", self.estimate_buffers, 1.0, 4096.0);
    }
}
