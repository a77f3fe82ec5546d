//! Malformed configuration files: each must be rejected with the YAML path of the field, and
//! the reason, before anything starts.

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use testbed_config::Config;
use testbed_config::ConfigError;

fn shipped() -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml"))
        .unwrap()
}

/// Replace exactly one occurrence of `from` in the shipped config, parse, and return the error.
fn broken(from: &str, to: &str) -> ConfigError {
    let text = shipped();
    assert_eq!(text.matches(from).count(), 1, "the edit {from:?} must match exactly once");
    match Config::parse(&text.replacen(from, to, 1), Path::new("broken.yaml")) {
        Ok(_) => panic!("accepted a config with {from:?} -> {to:?}"),
        Err(e) => e,
    }
}

/// The error names the file, the path and a reason containing `why`.
fn assert_rejects(from: &str, to: &str, path: &str, why: &str) {
    let e = broken(from, to);
    let msg = e.to_string();
    assert!(msg.starts_with("broken.yaml"), "no file name in: {msg}");
    assert!(msg.contains(path), "expected path {path:?} in: {msg}");
    assert!(msg.contains(why), "expected {why:?} in: {msg}");
}

#[test]
fn yaml_syntax_error_reports_line() {
    assert_rejects("  width_px: 1536\n", "  width_px: [1536\n", "camera", "line");
}

#[test]
fn unknown_key_is_an_error_not_a_default() {
    assert_rejects(
        "  sigma_pixel: 0.7 ",
        "  sigma_pixle: 0.7 ",
        "estimator",
        "unknown field `sigma_pixle`",
    );
}

#[test]
fn wrong_type() {
    assert_rejects("  fx_px: 1182.61", "  fx_px: wide", "camera.fx_px", "invalid type");
    // The path once, not twice.
    let msg = broken("  fx_px: 1182.61", "  fx_px: wide").to_string();
    assert_eq!(msg.matches("camera.fx_px").count(), 1, "{msg}");
}

/// A quote left open swallows the rest of the file into one value: the message stays short,
/// keeps the line it names, and says what usually causes it.
#[test]
fn a_quote_left_open_gives_a_short_message_with_its_line() {
    let msg = broken("  marker_dictionary: DICT_4X4_50", "  marker_dictionary: \"DICT_4X4_50")
        .to_string();
    assert!(msg.len() < 500, "{} characters: {msg}", msg.len());
    assert!(msg.contains("body.marker_dictionary") && msg.contains("at line"), "{msg}");
    assert!(msg.contains("quote left open"), "{msg}");
}

#[test]
fn missing_field() {
    assert_rejects("  settle_s: 0.3\n", "\n", "stage", "missing field `settle_s`");
}

#[test]
fn negative_pixel_noise() {
    assert_rejects(
        "  sigma_pixel: 0.7 ",
        "  sigma_pixel: -0.7 ",
        "estimator.sigma_pixel = -0.7",
        "positive",
    );
}

#[test]
fn negative_simulator_noise() {
    assert_rejects(
        "  pixel_noise_px: 0.7",
        "  pixel_noise_px: -1",
        "simulator.pixel_noise_px = -1",
        "positive",
    );
}

#[test]
fn duplicate_gpio_pin() {
    assert_rejects(
        "step: 23,",
        "step: 17,",
        "stage.turntable.pins.step = 17",
        "already used by stage.rail.pins.step",
    );
}

#[test]
fn pin_outside_header() {
    assert_rejects("limit: 6 }", "limit: 40 }", "stage.turntable.pins.limit = 40", "0..=27");
}

#[test]
fn pwm_on_a_pin_without_hardware_pwm() {
    assert_rejects("  pwm_pin: 18", "  pwm_pin: 4", "light.pwm_pin = 4", "no hardware PWM");
}

#[test]
fn station_outside_rail_travel() {
    assert_rejects(
        "stations_m: [0.6, 0.5,",
        "stations_m: [0.9, 0.5,",
        "run.stations_m[0] = 0.9",
        "outside the travel",
    );
}

#[test]
fn station_inside_the_body() {
    // 0.06 m is within travel (rail 0.59 m) but inside the 0.07 m semi-axis.
    assert_rejects("0.3, 0.2]", "0.3, 0.06]", "run.stations_m[4] = 0.06", "inside the body");
}

#[test]
fn probability_out_of_range() {
    assert_rejects(
        "probability: 0.999",
        "probability: 1.5",
        "estimator.gate.probability = 1.5",
        "(0.5, 1)",
    );
}

#[test]
fn rail_axis_not_unit() {
    assert_rejects(
        "rail_axis: [1.0, 0.0, 0.0]",
        "rail_axis: [2.0, 0.0, 0.0]",
        "stage.geometry.rail_axis",
        "unit vector",
    );
}

#[test]
fn hfov_disagrees_with_focal_length() {
    assert_rejects(
        "  hfov_deg: 66.0",
        "  hfov_deg: 75.0",
        "camera.hfov_deg = 75",
        "fx_px and width_px give 66.00 deg",
    );
}

#[test]
fn slow_homing_not_slower_than_seek() {
    assert_rejects(
        "slow_speed: 0.0005",
        "slow_speed: 0.02",
        "stage.rail.homing.slow_speed = 0.02",
        "slower than seek_speed",
    );
}

#[test]
fn microsteps_beyond_driver() {
    let text = shipped().replacen("driver: tmc2209", "driver: a4988", 1).replacen(
        "microsteps: 16",
        "microsteps: 32",
        1,
    );
    let e = Config::parse(&text, Path::new("broken.yaml")).unwrap_err();
    assert!(
        e.to_string().contains("stage.rail.microsteps = 32: the A4988 driver supports at most 16"),
        "{e}"
    );
}

#[test]
fn unknown_enum_variant() {
    assert_rejects(
        "driver: tmc2209\n    steps_per_rev: 200\n    microsteps: 16\n    unit_per_rev: 0.008",
        "driver: l298n\n    steps_per_rev: 200\n    microsteps: 16\n    unit_per_rev: 0.008",
        "stage.rail.driver",
        "unknown variant `l298n`",
    );
}

#[test]
fn unknown_marker_dictionary() {
    assert_rejects(
        "DICT_4X4_50",
        "DICT_9X9_50",
        "body.marker_dictionary",
        "DICT_9X9_50 is not an OpenCV predefined dictionary",
    );
}

#[test]
fn overlapping_marker_pads() {
    assert_rejects(
        "min_separation_m: 0.021",
        "min_separation_m: 0.010",
        "body.placement.min_separation_m = 0.01",
        "would overlap",
    );
}

/// What only the wire knows: an observation batch's capacity (`MAX_OBSERVATIONS`), which the
/// binary checks right after loading.
fn capacity_error(from: &str, to: &str, capacity: usize) -> String {
    let text = shipped();
    assert_eq!(text.matches(from).count(), 1, "the edit {from:?} must match exactly once");
    let config = Config::parse(&text.replacen(from, to, 1), Path::new("broken.yaml")).unwrap();
    let e = config.check_observation_capacity(Path::new("broken.yaml"), capacity);
    e.expect_err("a config whose output overflows a batch was accepted").to_string()
}

#[test]
fn batch_too_small_for_the_map() {
    let msg = capacity_error("count: 35 ", "count: 35 ", 100);
    assert!(msg.contains("body.placement.count = 35") && msg.contains("overflow"), "{msg}");
}

#[test]
fn domain_unfit_for_a_service_name() {
    assert_rejects(
        "domain: testbed",
        "domain: \"my pipeline/1\"",
        "ipc.domain = my pipeline/1",
        "service name",
    );
}

#[test]
fn empty_file() {
    let e = Config::parse("", Path::new("empty.yaml")).unwrap_err();
    assert!(matches!(e, ConfigError::Parse { .. }), "{e}");
}

#[test]
fn every_problem_is_reported_not_just_the_first() {
    let text = shipped().replacen("  sigma_pixel: 0.7 ", "  sigma_pixel: 0 ", 1).replacen(
        "step: 23,",
        "step: 17,",
        1,
    );
    let e = Config::parse(&text, Path::new("broken.yaml")).unwrap_err();
    let paths: Vec<_> = e.problems().iter().map(|p| p.path.as_str()).collect();
    assert!(
        paths.contains(&"estimator.sigma_pixel") && paths.contains(&"stage.turntable.pins.step"),
        "{paths:?}"
    );
}

#[test]
fn missing_file_names_the_file() {
    let e = Config::load(Path::new("/nonexistent/testbed.yaml")).unwrap_err();
    assert!(e.to_string().starts_with("/nonexistent/testbed.yaml: cannot read"), "{e}");
}

#[test]
fn overshoot_that_cannot_take_up_the_backlash() {
    assert_rejects(
        "backlash: 0.0001 ",
        "backlash: 0.003 ",
        "stage.rail.approach.overshoot = 0.002",
        "must exceed the backlash (0.003)",
    );
}

#[test]
fn overshoot_reaching_the_home_switch() {
    assert_rejects(
        "direction: positive, overshoot: 0.002",
        "direction: positive, overshoot: 0.004",
        "stage.rail.approach.overshoot = 0.004",
        "shorter than homing.backoff",
    );
}

#[test]
fn step_rate_beyond_software_stepping() {
    assert_rejects(
        "    max_speed: 0.02\n",
        "    max_speed: 0.2\n",
        "stage.rail.max_speed = 0.2",
        "needs 80000 steps/s",
    );
}

#[test]
fn unknown_approach_direction() {
    assert_rejects(
        "direction: positive, overshoot: 0.002",
        "direction: sideways, overshoot: 0.002",
        "stage.rail.approach.direction",
        "unknown variant `sideways`",
    );
}

#[test]
fn exposure_longer_than_a_frame() {
    assert_rejects(
        "    shutter_us: 20000 ",
        "    shutter_us: 200000 ",
        "capture.rpicam.shutter_us = 200000",
        "longer than a frame at 10 fps",
    );
}

#[test]
fn natural_tracks_beyond_the_batch() {
    let msg = capacity_error("max_tracks: 800 ", "max_tracks: 2000 ", 1024);
    assert!(msg.contains("natural.max_tracks = 2000") && msg.contains("at most 1024"), "{msg}");
}

#[test]
fn a_missing_file_says_why_once() {
    let msg = Config::load(Path::new("no/such/config.yaml")).unwrap_err().to_string();
    assert!(msg.starts_with("no/such/config.yaml: cannot read"), "{msg}");
    assert_eq!(msg.matches("os error").count(), 1, "{msg}");
}

#[test]
fn natural_redetection_above_the_track_budget() {
    assert_rejects(
        "redetect_below: 400",
        "redetect_below: 900",
        "natural.redetect_below = 900",
        "every frame",
    );
}

#[test]
fn natural_search_window_inverted() {
    assert_rejects(
        "max_window_px: 150 ",
        "max_window_px: 2 ",
        "natural.association.max_window_px = 2",
        "min_window_px",
    );
}

#[test]
fn a_lens_lock_that_is_not_a_sensor_mode() {
    assert_rejects(
        "mode: \"1536:864:10:P\"",
        "mode: \"1536x864\"",
        "capture.rpicam.lock.mode = 1536x864",
        "width:height:bit-depth:packing",
    );
}

#[test]
fn the_lens_lock_is_checked_against_what_the_intrinsics_were_calibrated_at() {
    let parse = |text: &str| Config::parse(text, Path::new("c.yaml")).unwrap();
    // Shipped: placeholder intrinsics, no record: a warning that says what to do.
    let w = parse(&shipped()).check_lens_lock().unwrap().unwrap();
    assert!(w.contains("camera.calibrated_at is not set"), "{w}");
    let at = |lens: &str| {
        shipped().replacen(
            "calibrated_at: null",
            &format!("calibrated_at: {{ lens_position: {lens}, mode: \"1536:864:10:P\" }}"),
            1,
        )
    };
    assert_eq!(parse(&at("2.5")).check_lens_lock(), Ok(None));
    // Refocused since: refused, naming both.
    let e = parse(&at("3.0")).check_lens_lock().unwrap_err();
    assert!(e.contains("lens position 2.5") && e.contains("lens position 3"), "{e}");
}

#[test]
fn as_built_rig_checked_like_the_believed_one() {
    assert_rejects(
        "turntable_axis: [0.0043633, -0.002618, 0.9999871]",
        "turntable_axis: [0.0, 0.0, 0.5]",
        "simulator.as_built.turntable_axis",
        "unit vector",
    );
    assert_rejects(
        "mount_offset_m: [0.0004, -0.0005, 0.0003]",
        "mount_offset_m: [0.0004, -0.5, 0.0003]",
        "simulator.as_built.mount_offset_m[1]",
        "must lie in [-0.05, 0.05]",
    );
}

#[test]
fn calibration_record_needs_a_positive_sigma() {
    assert_rejects(
        "calibrated: null",
        "calibrated: { at: \"2026-12-15T00:00:00Z\", views: \"cal\", position_sigma_m: -1.0, attitude_sigma_deg: 0.01, rms_px: 0.3 }",
        "stage.geometry.calibrated.position_sigma_m",
        "positive",
    );
}

#[test]
fn the_light_arm_of_an_older_config_is_told_where_it_went() {
    let text = shipped().replacen("  light_arm_deg: [40]", "", 1).replacen(
        "  distance_m: 0.5",
        "  arm_angle_deg: 40\n  distance_m: 0.5",
        1,
    );
    let msg = Config::parse(&text, Path::new("old.yaml")).unwrap_err().to_string();
    assert!(
        msg.contains("light.arm_angle_deg") && msg.contains("moved to run.light_arm_deg"),
        "{msg}"
    );
    assert!(msg.contains("run.light_arm_deg") && msg.contains("at least one setting"), "{msg}");
}

#[test]
fn light_arm_settings_out_of_range() {
    assert_rejects(
        "  light_elevation_deg: [30]",
        "  light_elevation_deg: [30, 95]",
        "run.light_elevation_deg[1]",
        "must lie in [-89, 89]",
    );
}

#[test]
fn repeat_models_out_of_range() {
    assert_rejects(
        "marker_shared: 0.24 }",
        "marker_shared: 1.0 }",
        "estimator.repeat_noise.marker_shared = 1",
        "strictly between 0 and 1",
    );
    assert_rejects(
        "bias_px_per_m: 0.088,",
        "bias_px_per_m: -0.1,",
        "estimator.repeat_noise.bias_px_per_m = -0.1",
        "must be zero or positive",
    );
    assert_rejects(
        "white_px: 0.01, light_px_per_deg",
        "white_px: 1.5, light_px_per_deg",
        "natural.repeat_noise.white_px = 1.5",
        "new every frame",
    );
}
