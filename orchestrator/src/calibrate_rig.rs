//! `testbed calibrate rig`: the rig's geometry from the body itself (calibration step 3).
//! A calibration sweep (rail stations times turntable angles) through a running pipeline's
//! stage, camera and fiducial detector: at each view the corners of a few frames, averaged per
//! corner, beside the stage's reading. The fit (`testbed_scene::rig_fit`) gives every geometry
//! parameter with its covariance; `--write` puts the fitted geometry and its record
//! (`stage.geometry.calibrated`, which `stage budget` then uses) into the config file.
//! `--simulate` runs the same sweep against a simulated pipeline (`testbed up`, the rig as
//! built from `simulator.as_built`) that it starts and stops itself.

use std::collections::BTreeMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use nalgebra::Vector2;
use serde::Serialize;
use testbed_analysis::calibration_figures::StationTruth;
use testbed_config::Config;
use testbed_config::{edit, Mode, RepeatNoiseConfig, RigCalibration, StageGeometry};
use testbed_ipc_types::*;
use testbed_pipeline::channel;
use testbed_pipeline::runner::Runner;
use testbed_scene::rig::Rig;
use testbed_scene::rig_fit::{self, Fit, Noise, RepeatedBias, View, PARAMETERS};

#[derive(Args)]
pub struct RigArgs {
    /// Where the views (views.csv), the fit (calibration.json) and, with --simulate, the
    /// pipeline's logs go (must not exist).
    #[arg(long)]
    pub out: PathBuf,
    /// Start a simulated pipeline (the rig as built: simulator.as_built) and calibrate it.
    #[arg(long)]
    pub simulate: bool,
    /// The running pipeline whose stage and camera to use (default: ipc.domain).
    #[arg(long, conflicts_with = "simulate", value_parser = testbed_pipeline::args::domain)]
    pub domain: Option<String>,
    /// Stand-offs of the sweep (m): spread over the rail, so its direction is observed.
    #[arg(long, value_delimiter = ',', default_value = "0.6,0.5,0.4,0.3,0.25,0.2")]
    pub stations_m: Vec<f64>,
    /// Turntable angles of the sweep (deg, taken modulo 360): spread, so the table's axis is
    /// observed.
    #[arg(
        long,
        value_delimiter = ',',
        allow_hyphen_values = true,
        default_value = "0,30,60,90,120,150,180,210,240,270,300,330"
    )]
    pub turntable_deg: Vec<f64>,
    /// Frames per view, averaged per corner.
    #[arg(long, default_value_t = 4)]
    pub frames: u32,
    /// With --simulate: the simulated stage's time scale (0.05: moves 20x faster).
    #[arg(long, default_value_t = 0.05, requires = "simulate")]
    pub time_scale: f64,
    /// Write the fitted geometry and its record into the config file's stage.geometry.
    #[arg(long)]
    pub write: bool,
    /// Corners seen more obliquely than this are left out of the fit (deg): on rendered
    /// frames every corner is within 0.5 px up to 70 deg from face-on, and off by 1 to 4 px
    /// beyond 75 (README, "Is the filter consistent?"); a calibration can afford to be picky.
    #[arg(long, default_value_t = 70.0)]
    pub max_incidence_deg: f64,
    /// With --simulate: N calibrations with independent noise, and how their errors against the
    /// as-built rig compare with the sigmas they report.
    #[arg(long, requires = "simulate", conflicts_with = "write")]
    pub monte_carlo: Option<u32>,
    /// Fit the views of an earlier calibration (its views.csv) instead of taking new ones.
    #[arg(long, conflicts_with_all = ["simulate", "domain"])]
    pub from: Option<PathBuf>,
}

/// At least this fraction of a view's frames must see a corner for its mean to be kept.
const MIN_SEEN: f64 = 0.5;

pub fn run(config_path: &Path, config: &Config, args: &RigArgs) -> Result<()> {
    if config.run.mode != Mode::Aruco {
        bail!(
            "run.mode is {:?}: the rig is calibrated on the fiducial corners; set run.mode: aruco",
            config.run.mode
        );
    }
    if args.frames == 0 {
        bail!("--frames 0: at least one frame per view");
    }
    if args.write {
        check_writable(config_path, config)?;
    }
    let plan = plan(config, args)?;
    let (moves_s, frames_s) = rig_seconds(config, &plan, args.frames);
    println!(
        "{} views x {} frames; on the rig's stage about {:.1} min ({:.0} s of moves, {:.0} s \
         of frames, besides detection)",
        plan.len(),
        args.frames,
        (moves_s + frames_s) / 60.0,
        moves_s,
        frames_s
    );
    if args.out.exists() {
        bail!("{}: already exists; a calibration is never overwritten", args.out.display());
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    match args.monte_carlo {
        None => {
            let (fit, record, bias) = calibrate(config_path, config, args, &plan, &args.out)?;
            if args.write {
                write_geometry(config_path, &fit.geometry, &record)?;
                println!(
                    "wrote stage.geometry (and stage.geometry.calibrated) into {}",
                    config_path.display()
                );
                if let Some(bias) = bias {
                    write_repeat_bias(config_path, &config.estimator.repeat_noise, bias)?;
                    println!(
                        "wrote estimator.repeat_noise.bias_px_per_m into {}",
                        config_path.display()
                    );
                }
            }
        }
        Some(n) => monte_carlo(config_path, config, args, &plan, n)?,
    }
    println!("wrote {}", args.out.display());
    Ok(())
}

/// One calibration into `out`: the sweep (or the views of --from), the fit, the report and
/// calibration.json.
fn calibrate(
    config_path: &Path,
    config: &Config,
    args: &RigArgs,
    plan: &[(f64, f64)],
    out: &Path,
) -> Result<(Fit, RigCalibration, Option<RepeatedBias>)> {
    let started = Instant::now();
    let views = if let Some(dir) = &args.from {
        read_views(&dir.join("views.csv"))?
    } else if args.simulate {
        let domain = format!("{}-calibrate-{}", config.ipc.domain, std::process::id());
        let pipeline =
            SimulatedPipeline::start(config_path, config, out, &domain, args.time_scale)?;
        let views = collect(config, &domain, plan, args.frames);
        pipeline.stop()?;
        views?
    } else {
        let domain = args.domain.clone().unwrap_or_else(|| config.ipc.domain.clone());
        collect(config, &domain, plan, args.frames)?
    };
    let sweep_s = started.elapsed().as_secs_f64();
    write_views(&out.join("views.csv"), &views)?;
    let body = testbed_scene::body::Body::from_config(&config.body)?;
    let fit = rig_fit::fit(
        &config.stage.geometry,
        &testbed_scene::camera::Camera::from_config(&config.camera),
        &testbed_scene::landmarks::LandmarkMap::from_body(&body),
        noise(config, args),
        &views,
    )?;
    // Simulated views (--simulate, or --from a simulated calibration) came from
    // simulator.as_built: the truth to check against.
    let simulated = match &args.from {
        Some(dir) => std::fs::read_to_string(dir.join("calibration.json"))
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .and_then(|v| v["simulated"].as_bool())
            .unwrap_or(false),
        None => args.simulate,
    };
    let stations = at_stations(config, &fit, simulated);
    let (position_sigma_m, attitude_sigma_deg) = worst_pose_sigma(&fit, &views, &stations);
    print!("{}", report(config, &fit, &views, sweep_s));
    println!(
        "camera pose from the fitted geometry, largest 1-sigma over the sweep's views and the \
         run's stations: position {:.1} um, attitude {:.4} deg",
        position_sigma_m * 1e6,
        attitude_sigma_deg
    );
    let record = RigCalibration {
        at: humantime::format_rfc3339_seconds(std::time::SystemTime::now()).to_string(),
        views: out.display().to_string(),
        position_sigma_m,
        attitude_sigma_deg,
        rms_px: fit.rms_after_px,
        station_position_sigma_m: Some(nearest_and_farthest(&stations)),
        station_attitude_sigma_deg: Some(
            stations.iter().map(|s| s.attitude_sigma_deg).fold(0.0, f64::max),
        ),
    };
    let white = config.estimator.repeat_noise.white_px;
    let bias = rig_fit::repeated_bias(&fit, white, args.frames);
    match bias {
        Some(b) => println!(
            "corners' repeated error, in pixels at any incidence, with white_px {white} over {} \
             frames taken out: {:.3} px per m of depth (estimator.repeat_noise.bias_px_per_m) \
             and, in quadrature, {:.3} px per corner that cancels in the pose (not modelled)",
            args.frames, b.bias_px_per_m, b.bias_px
        ),
        None => println!(
            "corners' repeated error: none left beyond white_px {white} over {} frames",
            args.frames
        ),
    }
    print!("{}", stations_table(&stations));
    let truths: Vec<_> = stations
        .iter()
        .map(|s| StationTruth {
            standoff_m: s.standoff_m,
            position_sigma_m: s.position_sigma_m,
            attitude_sigma_deg: s.attitude_sigma_deg,
            before: s.position_error_before_m.zip(s.attitude_error_before_deg),
            after: s.position_error_m.zip(s.attitude_error_deg),
        })
        .collect();
    testbed_analysis::calibration_figures::calibration(&truths, out)?;
    std::fs::write(
        out.join("calibration.json"),
        serde_json::to_string_pretty(&Record::of(
            &fit, &record, bias, sweep_s, simulated, stations,
        ))? + "\n",
    )?;
    Ok((fit, record, bias))
}

/// N simulated calibrations with independent render and detector noise (simulator.seed, then
/// the next N - 1), each in `out/runs/NNN/`; the report says per run station how the fitted
/// camera pose's error against the as-built rig compares with its reported 1-sigma.
fn monte_carlo(
    config_path: &Path,
    config: &Config,
    args: &RigArgs,
    plan: &[(f64, f64)],
    n: u32,
) -> Result<()> {
    if config.simulator.as_built.is_none() {
        bail!("--monte-carlo checks the fit against simulator.as_built, which is null here");
    }
    // Each parameter's truth in the fit's own terms: the fit of noiseless views of the
    // as-built rig over the same plan (unobserved combinations at their minimum-norm values,
    // as every fit leaves them).
    let body = testbed_scene::body::Body::from_config(&config.body)?;
    let (camera, map) = (
        testbed_scene::camera::Camera::from_config(&config.camera),
        testbed_scene::landmarks::LandmarkMap::from_body(&body),
    );
    let exact = rig_fit::projected_views(
        &Rig::from_config(&config.true_geometry()),
        &camera,
        &map,
        &body.ellipsoid,
        plan,
        args.max_incidence_deg,
        config.simulator.edge_margin_px,
    );
    let truth = rig_fit::fit(&config.stage.geometry, &camera, &map, noise(config, args), &exact)?;
    let mut z: Vec<Vec<Option<f64>>> = Vec::new();
    let mut errors: Vec<Vec<(f64, f64, f64, f64)>> = Vec::new();
    for k in 0..n {
        let dir = args.out.join("runs").join(format!("{k:03}"));
        std::fs::create_dir_all(&dir)?;
        let copy = dir.join("config.yaml");
        std::fs::copy(config_path, &copy)?;
        let seed = config.simulator.seed + k as u64;
        edit::set_in_place(&copy, &[("simulator.seed", seed.to_string())])?;
        let c = Config::load(&copy)?;
        println!("calibration {}/{n} (simulator.seed {seed})", k + 1);
        let (fit, _, _) = calibrate(&copy, &c, args, plan, &dir)?;
        z.push(
            (0..PARAMETERS.len())
                .map(|i| {
                    (!fit.unobserved(i)).then(|| (fit.delta[i] - truth.delta[i]) / fit.sigma(i))
                })
                .collect(),
        );
        errors.push(
            at_stations(&c, &fit, true)
                .iter()
                .map(|s| {
                    (
                        s.position_error_m.unwrap_or(f64::NAN),
                        s.position_sigma_m,
                        s.attitude_error_deg.unwrap_or(f64::NAN),
                        s.attitude_sigma_deg,
                    )
                })
                .collect(),
        );
    }
    let stations = run_stations(config);
    let mut table = format!(
        "\n# Rig calibration Monte Carlo ({n} simulated calibrations)\n\nPer run station, the \
         fitted camera pose against simulator.as_built: RMS error, mean reported 1-sigma, their \
         ratio (1 when the covariance is honest) and how many errors lie within 3 sigma.\n\n\
         | station | position RMS (um) | 1-sigma (um) | ratio | within 3 sigma | attitude RMS \
         (deg) | 1-sigma (deg) | ratio | within 3 sigma |\n|---|---|---|---|---|---|---|---|---|\n"
    );
    let mut json = Vec::new();
    for (i, st) in stations.iter().enumerate() {
        let col = |f: fn(&(f64, f64, f64, f64)) -> f64| -> Vec<f64> {
            errors.iter().map(|e| f(&e[i])).collect()
        };
        let rms = |x: &[f64]| (x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64).sqrt();
        let mean = |x: &[f64]| x.iter().sum::<f64>() / x.len() as f64;
        let (pe, ps, ae, asg) = (col(|e| e.0), col(|e| e.1), col(|e| e.2), col(|e| e.3));
        let within =
            |e: &[f64], s: &[f64]| e.iter().zip(s).filter(|(e, s)| **e < 3.0 * **s).count();
        table += &format!(
            "| {:.2} m, {:.0} deg | {:.1} | {:.1} | {:.2} | {}/{n} | {:.4} | {:.4} | {:.2} | {}/{n} |\n",
            st.0,
            st.1,
            rms(&pe) * 1e6,
            mean(&ps) * 1e6,
            rms(&pe) / mean(&ps),
            within(&pe, &ps),
            rms(&ae),
            mean(&asg),
            rms(&ae) / mean(&asg),
            within(&ae, &asg),
        );
        json.push(serde_json::json!({
            "standoff_m": st.0,
            "turntable_deg": st.1,
            "position_rms_m": rms(&pe),
            "position_sigma_m": mean(&ps),
            "position_within_3_sigma": within(&pe, &ps),
            "attitude_rms_deg": rms(&ae),
            "attitude_sigma_deg": mean(&asg),
            "attitude_within_3_sigma": within(&ae, &asg),
        }));
    }
    table += "\nPer parameter, the fitted change against the as-built rig's (a noiseless fit of \
              the same views) in units of the reported 1-sigma: RMS z (1 when honest) and how \
              many within 3 sigma.\n\n| parameter | RMS z | within 3 sigma |\n|---|---|---|\n";
    let mut per_parameter = Vec::new();
    for (i, name) in PARAMETERS.iter().enumerate() {
        let zs: Vec<f64> = z.iter().filter_map(|run| run[i]).collect();
        if zs.is_empty() {
            table += &format!("| {name} | not observed | |\n");
            continue;
        }
        let rms = (zs.iter().map(|v| v * v).sum::<f64>() / zs.len() as f64).sqrt();
        let within = zs.iter().filter(|v| v.abs() < 3.0).count();
        table += &format!("| {name} | {rms:.2} | {within}/{} |\n", zs.len());
        per_parameter.push(serde_json::json!({ "name": name, "rms_z": rms, "within_3_sigma": within, "n": zs.len() }));
    }
    print!("{table}");
    std::fs::write(args.out.join("monte_carlo.md"), &table)?;
    std::fs::write(
        args.out.join("monte_carlo.json"),
        serde_json::to_string_pretty(&serde_json::json!({
            "calibrations": n,
            "stations": json,
            "parameters": per_parameter,
        }))? + "\n",
    )?;
    Ok(())
}

/// The views of the sweep: (rail m, turntable rad), every one inside the rail's soft limits.
fn plan(config: &Config, args: &RigArgs) -> Result<Vec<(f64, f64)>> {
    let rig = Rig::from_config(&config.stage.geometry);
    let travel = config.stage.rail.travel;
    let mut out = Vec::new();
    // Station by station, the angles serpentine: the rail is the slow axis (all of its travel
    // once), the table turns back and forth between neighbouring angles.
    for (k, &d) in args.stations_m.iter().enumerate() {
        let rail = rig.rail_for_standoff(d);
        if !(0.0..=travel).contains(&rail) || !d.is_finite() {
            bail!(
                "--stations-m {d}: rail position {:.1} mm is outside [0, {:.1}] mm \
                 (stage.rail.travel, stage.geometry.rail_zero_m)",
                rail * 1e3,
                travel * 1e3
            );
        }
        let mut angles: Vec<f64> =
            args.turntable_deg.iter().map(|deg| deg.rem_euclid(360.0).to_radians()).collect();
        angles.sort_by(f64::total_cmp);
        if k % 2 == 1 {
            angles.reverse();
        }
        out.extend(angles.into_iter().map(|a| (rail, a)));
    }
    if args.stations_m.len() < 2 || args.turntable_deg.len() < 2 {
        bail!(
            "--stations-m and --turntable-deg need two values each at least: one station leaves \
             the rail's direction unobserved, one angle the table's axis"
        );
    }
    Ok(out)
}

/// The corners' weights: the estimator's noise model, and the incidence cut of --max-incidence-deg.
fn noise(config: &Config, args: &RigArgs) -> Noise {
    Noise {
        sigma_pixel: config.estimator.sigma_pixel,
        oblique: config.estimator.oblique_noise,
        max_incidence_deg: args.max_incidence_deg,
    }
}

/// How long the sweep takes on the rig's stage (s): the moves by the stage's own plan from
/// home, and the frames at `run.frame_interval_s`.
fn rig_seconds(config: &Config, plan: &[(f64, f64)], frames: u32) -> (f64, f64) {
    let moves: f64 = std::iter::once((0.0, 0.0))
        .chain(plan.iter().copied())
        .collect::<Vec<_>>()
        .windows(2)
        .map(|w| testbed_sim::sweep::move_time(config, w[0], w[1]))
        .sum();
    (moves, plan.len() as f64 * frames as f64 * config.run.frame_interval_s)
}

/// `testbed up` on a private domain, its output in `out/pipeline.log`, its daemons' logs in
/// `out/pipeline/`; stopped (SIGTERM, then waited for) when done.
struct SimulatedPipeline {
    child: Child,
}

impl SimulatedPipeline {
    fn start(
        config_path: &Path,
        config: &Config,
        out: &Path,
        domain: &str,
        time_scale: f64,
    ) -> Result<Self> {
        let log = std::fs::File::create(out.join("pipeline.log"))?;
        let child = Command::new(std::env::current_exe()?)
            .arg("--config")
            .arg(config_path)
            .args(["up", "--domain", domain, "--time-scale", &time_scale.to_string(), "--logs"])
            .arg(out.join("pipeline"))
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .context("starting the simulated pipeline (testbed up)")?;
        let mut pipeline = SimulatedPipeline { child };
        let ready = channel::require_pipeline(config, domain, Duration::from_secs(60));
        if let Some(status) = pipeline.child.try_wait()? {
            bail!(
                "the simulated pipeline exited ({status}); see {}",
                out.join("pipeline.log").display()
            );
        }
        ready?;
        // `up` homes the stage before it idles: wait for that rather than home it twice.
        let runner = Runner::new(channel::node("calibrate-rig-wait")?)?;
        let states = channel::stage_state(runner.node(), config, domain)?.receiver()?;
        let homed = runner.wait_until(
            Instant::now() + Duration::from_secs(120),
            Duration::from_millis(50),
            || Ok(states.latest()?.filter(|s| s.homed == 1)),
        )?;
        if homed.is_none() {
            bail!(
                "the simulated pipeline did not home within 120 s; see {}",
                out.join("pipeline.log").display()
            );
        }
        Ok(pipeline)
    }

    fn stop(mut self) -> Result<()> {
        self.terminate().context("waiting for the simulated pipeline to stop")
    }

    /// SIGTERM (`up` then stops its daemons) and wait, unless it has exited already.
    fn terminate(&mut self) -> std::io::Result<()> {
        if self.child.try_wait()?.is_none() {
            // SAFETY: signalling our own child by its pid.
            unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
            self.child.wait()?;
        }
        Ok(())
    }
}

impl Drop for SimulatedPipeline {
    fn drop(&mut self) {
        // An error path must not leave the pipeline running.
        let _ = self.terminate();
    }
}

/// The sweep through a running pipeline: home if needed, then per view move, settle, take
/// `frames` frames and average each corner seen in at least half of them.
fn collect(config: &Config, domain: &str, plan: &[(f64, f64)], frames: u32) -> Result<Vec<View>> {
    let runner = Runner::new(channel::node("calibrate-rig")?)?;
    let stage = channel::stage_commands(runner.node(), domain)?;
    let capture = channel::capture_commands(runner.node(), domain)?;
    if stage.number_of_servers() == 0 || capture.number_of_servers() == 0 {
        bail!(
            "no stage or capture daemon on domain {domain}: start the pipeline first (`testbed \
             up --domain {domain} --logs DIR`, or on the rig `testbed run`'s daemons)"
        );
    }
    let (stage, capture) = (stage.client()?, capture.client()?);
    let states = channel::stage_state(runner.node(), config, domain)?.receiver()?;
    let input = channel::observations(runner.node(), config, domain)?.receiver()?;
    let _input = runner.waitset.attach_notification(&input.listener)?;
    let _replies = runner.waitset.attach_notification(&capture.listener)?;
    let state = crate::stage_cmd::current_state(&runner, &states, Duration::from_secs(5))?
        .ok_or_else(|| anyhow!("no stage state on domain {domain} within 5 s"))?;
    if state.homed != 1 {
        println!("homing the stage");
        crate::stage_cmd::send_and_wait(
            &runner,
            config,
            &stage,
            StageCommand { kind: STAGE_HOME, ..Default::default() },
        )?;
    }
    let light = config.run.first_light();
    let mut views = Vec::with_capacity(plan.len());
    for (i, &(rail_m, turntable_rad)) in plan.iter().enumerate() {
        let station = 1000 + i as u32;
        let goto = StageCommand {
            kind: STAGE_GOTO,
            station,
            rail_m,
            turntable_rad,
            light_level: light.level,
            light_arm_rad: light.arm_rad,
            light_elevation_rad: light.elevation_rad,
        };
        crate::stage_cmd::send_and_wait(&runner, config, &stage, goto)
            .with_context(|| format!("moving to view {i}"))?;
        // Whatever arrived before this view's frames is not this view's.
        input.take_wakeups()?;
        while input.receive()?.is_some() {}
        let pending = capture.send(CaptureCommand { station, frames, ..Default::default() })?;
        let mut sums: BTreeMap<u32, (Vector2<f64>, u32)> = BTreeMap::new();
        let mut reading = None;
        let mut got = 0;
        let deadline = Instant::now()
            + Duration::from_secs_f64(frames as f64 * (config.run.frame_interval_s + 1.0) + 30.0);
        let done = runner.wait_until(deadline, Duration::MAX, || {
            input.take_wakeups()?;
            while let Some(b) = input.receive()? {
                let h = b.payload().header;
                if h.station != station || h.settled != 1 {
                    continue;
                }
                got += 1;
                reading = Some((h.rail_m, h.turntable_rad));
                for o in b.payload().observations() {
                    let e = sums.entry(o.id).or_insert((Vector2::zeros(), 0));
                    e.0 += Vector2::new(o.u, o.v);
                    e.1 += 1;
                }
            }
            if let Some(r) = capture.try_reply(&pending)?.filter(|r| r.code != REPLY_OK) {
                bail!("capture refused ({}); see the capture daemon's log", reply_meaning(r.code));
            }
            Ok((got >= frames).then_some(()))
        })?;
        let (Some(()), Some((rail_m, turntable_rad))) = (done, reading) else {
            bail!(
                "view {i}: only {got} of {frames} frames arrived (settled, at this view) in time"
            );
        };
        let corners: Vec<_> = sums
            .into_iter()
            .filter(|(_, (_, n))| *n as f64 >= MIN_SEEN * frames as f64)
            .map(|(id, (s, n))| (id, s / n as f64))
            .collect();
        println!(
            "view {:>2}/{}: rail {:7.2} mm, turntable {:6.1} deg: {} corners",
            i + 1,
            plan.len(),
            rail_m * 1e3,
            turntable_rad.to_degrees(),
            corners.len()
        );
        views.push(View { rail_m, turntable_rad, corners });
    }
    Ok(views)
}

fn read_views(path: &Path) -> Result<Vec<View>> {
    let mut r =
        csv::Reader::from_path(path).with_context(|| format!("reading {}", path.display()))?;
    // Rows come grouped by view, in order; a view with no corners has no rows.
    let (mut views, mut last): (Vec<View>, Option<usize>) = (Vec::new(), None);
    for (line, row) in r.deserialize::<(usize, f64, f64, u32, f64, f64)>().enumerate() {
        let (i, rail_m, turntable_rad, id, u, v) =
            row.with_context(|| format!("{}: row {}", path.display(), line + 1))?;
        match last {
            Some(l) if i < l => {
                bail!("{}: row {}: view {i} out of order", path.display(), line + 1)
            }
            Some(l) if i == l => {}
            _ => views.push(View { rail_m, turntable_rad, corners: Vec::new() }),
        }
        last = Some(i);
        if let Some(view) = views.last_mut() {
            view.corners.push((id, Vector2::new(u, v)));
        }
    }
    Ok(views)
}

fn write_views(path: &Path, views: &[View]) -> Result<()> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(f, "view,rail_m,turntable_rad,landmark,u_px,v_px")?;
    for (i, v) in views.iter().enumerate() {
        for (id, p) in &v.corners {
            writeln!(f, "{i},{},{},{id},{},{}", v.rail_m, v.turntable_rad, p.x, p.y)?;
        }
    }
    f.flush()?;
    Ok(())
}

/// The largest camera-pose 1-sigma the fitted geometry leaves, over the sweep's views and the
/// configured run's stations: what the truth inherits from the geometry.
fn worst_pose_sigma(fit: &Fit, views: &[View], stations: &[AtStation]) -> (f64, f64) {
    views
        .iter()
        .map(|v| {
            let (p, a) = fit.pose_sigma(v.rail_m, v.turntable_rad);
            (p, a.to_degrees())
        })
        .chain(stations.iter().map(|s| (s.position_sigma_m, s.attitude_sigma_deg)))
        .fold((0.0, 0.0), |(p, a), (sp, sa)| (f64::max(p, sp), f64::max(a, sa)))
}

/// The camera position's 1-sigma at the run's nearest and farthest stations (the largest
/// over their turntable angles).
fn nearest_and_farthest(stations: &[AtStation]) -> [f64; 2] {
    let at = |pick: fn(f64, f64) -> f64, from: f64| {
        let d = stations.iter().map(|s| s.standoff_m).fold(from, pick);
        stations
            .iter()
            .filter(|s| (s.standoff_m - d).abs() < 1e-9)
            .map(|s| s.position_sigma_m)
            .fold(0.0, f64::max)
    };
    [at(f64::min, f64::MAX), at(f64::max, 0.0)]
}

fn value(i: usize, x: f64) -> String {
    if rig_fit::is_angle(i) {
        format!("{:10.4} deg", x.to_degrees())
    } else {
        format!("{:10.1} um ", x * 1e6)
    }
}

fn report(config: &Config, fit: &Fit, views: &[View], sweep_s: f64) -> String {
    let mut s = format!(
        "{} views, {} corners in {:.0} s; reprojection RMS {:.3} px with the believed geometry, \
         {:.3} px fitted ({} iterations); variance factor {:.3} (chi-square per dof with \
         sigma_pixel {})\n\n{:<24} {:>14} {:>14}\n",
        views.len(),
        fit.corners,
        sweep_s,
        fit.rms_before_px,
        fit.rms_after_px,
        fit.iterations,
        fit.variance_factor,
        config.estimator.sigma_pixel,
        "parameter",
        "change",
        "1-sigma"
    );
    for (i, name) in PARAMETERS.iter().enumerate() {
        let sigma =
            if fit.unobserved(i) { "not observed".to_string() } else { value(i, fit.sigma(i)) };
        s += &format!("{name:<24} {} {sigma:>14}\n", value(i, fit.delta[i]));
    }
    s += "\nresidual RMS by incidence (deg: corners, px):";
    const EDGES: [f64; 7] = [0.0, 30.0, 50.0, 60.0, 70.0, 80.0, 90.0];
    for bin in EDGES.windows(2) {
        let (lo, hi) = (bin[0], bin[1]);
        let r: Vec<f64> = fit
            .residuals
            .iter()
            .filter(|r| (lo..hi).contains(&r.incidence_deg))
            .map(|r| r.px.norm_squared())
            .collect();
        if !r.is_empty() {
            s += &format!(
                "  {lo:.0}-{hi:.0}: {}, {:.3}",
                r.len(),
                (r.iter().sum::<f64>() / r.len() as f64).sqrt()
            );
        }
    }
    s += "\n";
    for d in &fit.unobserved {
        s += &format!(
            "not observed: {} (it moves no camera pose; kept as believed)\n",
            rig_fit::describe(d)
        );
    }
    s
}

/// The fitted geometry at one of the run's stations: the camera pose's 1-sigma, and on the
/// simulated rig (where the truth is known) its error against the as-built rig.
#[derive(Serialize)]
struct AtStation {
    standoff_m: f64,
    turntable_deg: f64,
    position_sigma_m: f64,
    attitude_sigma_deg: f64,
    /// Simulated only: the camera position's error against simulator.as_built, with the
    /// believed (uncalibrated) geometry and with the fitted one.
    position_error_before_m: Option<f64>,
    position_error_m: Option<f64>,
    attitude_error_before_deg: Option<f64>,
    attitude_error_deg: Option<f64>,
}

/// The configured run's stations: (stand-off m, turntable deg).
fn run_stations(config: &Config) -> Vec<(f64, f64)> {
    config
        .run
        .turntable_deg
        .iter()
        .flat_map(|deg| config.run.stations_m.iter().map(move |d| (*d, *deg)))
        .collect()
}

fn at_stations(config: &Config, fit: &Fit, simulated: bool) -> Vec<AtStation> {
    let (fitted, built, believed) = (
        Rig::from_config(&fit.geometry),
        Rig::from_config(&config.true_geometry()),
        Rig::from_config(&config.stage.geometry),
    );
    let known = simulated && config.simulator.as_built.is_some();
    run_stations(config)
        .into_iter()
        .map(|(d, deg)| {
            let (rail, table) = (believed.rail_for_standoff(d), deg.to_radians());
            let b = built.camera_pose(rail, table);
            let (before, after) =
                (believed.camera_pose(rail, table), fitted.camera_pose(rail, table));
            let (sp, sa) = fit.pose_sigma(rail, table);
            AtStation {
                standoff_m: d,
                turntable_deg: deg,
                position_sigma_m: sp,
                attitude_sigma_deg: sa.to_degrees(),
                position_error_before_m: known.then(|| (before.p - b.p).norm()),
                position_error_m: known.then(|| (after.p - b.p).norm()),
                attitude_error_before_deg: known.then(|| before.q.angle_to(&b.q).to_degrees()),
                attitude_error_deg: known.then(|| after.q.angle_to(&b.q).to_degrees()),
            }
        })
        .collect()
}

fn stations_table(rows: &[AtStation]) -> String {
    let mut s = String::from(
        "\nthe camera pose the fitted geometry gives at the run's stations (1-sigma; on the \
         simulated rig, the error against simulator.as_built before -> after):\n",
    );
    for r in rows {
        s += &format!(
            "  {:.2} m, {:5.1} deg: position {:6.1} um, attitude {:.4} deg",
            r.standoff_m,
            r.turntable_deg,
            r.position_sigma_m * 1e6,
            r.attitude_sigma_deg
        );
        if let (Some(b), Some(a), Some(qb), Some(qa)) = (
            r.position_error_before_m,
            r.position_error_m,
            r.attitude_error_before_deg,
            r.attitude_error_deg,
        ) {
            s += &format!(
                "; off by {:7.1} -> {:5.1} um, {:.4} -> {:.4} deg",
                b * 1e6,
                a * 1e6,
                qb,
                qa
            );
        }
        s += "\n";
    }
    s
}

#[derive(Serialize)]
struct Record<'a> {
    calibration: &'a RigCalibration,
    geometry: &'a StageGeometry,
    believed: &'a StageGeometry,
    parameters: Vec<Parameter>,
    unobserved: Vec<String>,
    corners: usize,
    rms_before_px: f64,
    rms_after_px: f64,
    variance_factor: f64,
    /// The corners' repeated error (`rig_fit::repeated_bias`).
    repeat_bias: Option<RepeatedBias>,
    sweep_s: f64,
    /// Whether the views came from the simulated rig (simulator.as_built is their truth).
    simulated: bool,
    stations: Vec<AtStation>,
}

#[derive(Serialize)]
struct Parameter {
    name: &'static str,
    unit: &'static str,
    change: f64,
    /// None where the sweep does not observe it.
    sigma: Option<f64>,
}

impl<'a> Record<'a> {
    fn of(
        fit: &'a Fit,
        calibration: &'a RigCalibration,
        repeat_bias: Option<RepeatedBias>,
        sweep_s: f64,
        simulated: bool,
        stations: Vec<AtStation>,
    ) -> Self {
        Record {
            calibration,
            geometry: &fit.geometry,
            believed: &fit.believed,
            parameters: PARAMETERS
                .iter()
                .enumerate()
                .map(|(i, name)| Parameter {
                    name,
                    unit: if rig_fit::is_angle(i) { "rad" } else { "m" },
                    change: fit.delta[i],
                    sigma: (!fit.unobserved(i)).then(|| fit.sigma(i)),
                })
                .collect(),
            unobserved: fit.unobserved.iter().map(rig_fit::describe).collect(),
            corners: fit.corners,
            rms_before_px: fit.rms_before_px,
            rms_after_px: fit.rms_after_px,
            variance_factor: fit.variance_factor,
            repeat_bias,
            sweep_s,
            simulated,
            stations,
        }
    }
}

fn vec3(a: [f64; 3], digits: usize) -> String {
    format!("[{:.digits$}, {:.digits$}, {:.digits$}]", a[0], a[1], a[2])
}

/// The measured bias per metre into `estimator.repeat_noise`, its other values as configured.
/// (The fixed part is fitted apart so that it does not inflate the slope, and left out: at
/// the pose it cancels, `pose_repeat_probe`.)
fn write_repeat_bias(path: &Path, now: &RepeatNoiseConfig, bias: RepeatedBias) -> Result<()> {
    let value = repeat_bias_value(now, bias.bias_px_per_m);
    edit::set_in_place(path, &[("estimator.repeat_noise", value)]).map_err(|e| anyhow!("{e}"))
}

fn repeat_bias_value(now: &RepeatNoiseConfig, bias_px_per_m: f64) -> String {
    format!(
        "{{ enabled: {}, white_px: {}, bias_px_per_m: {bias_px_per_m:.4}, marker_shared: {} }}",
        now.enabled, now.white_px, now.marker_shared
    )
}

/// The config keys a calibration writes: the fitted geometry and its record.
fn geometry_keys(g: &StageGeometry, record: &RigCalibration) -> Vec<(&'static str, String)> {
    let [near, far] = record.station_position_sigma_m.unwrap_or([record.position_sigma_m; 2]);
    let calibrated = format!(
        "{{ at: \"{}\", views: \"{}\", position_sigma_m: {:.3e}, attitude_sigma_deg: {:.3e}, rms_px: {:.4}, station_position_sigma_m: [{near:.3e}, {far:.3e}], station_attitude_sigma_deg: {:.3e} }}",
        record.at,
        record.views,
        record.position_sigma_m,
        record.attitude_sigma_deg,
        record.rms_px,
        record.station_attitude_sigma_deg.unwrap_or(record.attitude_sigma_deg)
    );
    vec![
        ("stage.geometry.rail_axis", vec3(g.rail_axis, 9)),
        ("stage.geometry.rail_zero_m", format!("{:.7}", g.rail_zero_m)),
        ("stage.geometry.mount_offset_m", vec3(g.mount_offset_m, 7)),
        ("stage.geometry.mount_rotation_deg", vec3(g.mount_rotation_deg, 5)),
        ("stage.geometry.turntable_axis", vec3(g.turntable_axis, 9)),
        ("stage.geometry.turntable_pivot_m", vec3(g.turntable_pivot_m, 7)),
        (
            "stage.geometry.turntable_error_deg",
            format!("[{:.6}, {:.6}]", g.turntable_error_deg[0], g.turntable_error_deg[1]),
        ),
        ("stage.geometry.calibrated", calibrated),
    ]
}

/// Before a calibration that will `--write`: the edit it will make, tried now on the file
/// with the values it has, so a file the edit cannot take is refused before the sweep.
fn check_writable(path: &Path, config: &Config) -> Result<()> {
    let record = RigCalibration {
        at: "now".into(),
        views: "here".into(),
        position_sigma_m: 1e-5,
        attitude_sigma_deg: 1e-3,
        rms_px: 0.1,
        station_position_sigma_m: Some([1e-5, 1e-5]),
        station_attitude_sigma_deg: Some(1e-3),
    };
    let mut keys = geometry_keys(&config.stage.geometry, &record);
    keys.push(("estimator.repeat_noise", repeat_bias_value(&config.estimator.repeat_noise, 0.1)));
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let keys: Vec<(&str, String)> = keys.iter().map(|(k, v)| (*k, v.clone())).collect();
    edit::check_edit(&text, path, &keys).map_err(|e| {
        anyhow!(
            "--write: {}: {e}; refused before the sweep (nothing was calibrated)",
            path.display()
        )
    })?;
    Ok(())
}

fn write_geometry(path: &Path, g: &StageGeometry, record: &RigCalibration) -> Result<()> {
    let keys = geometry_keys(g, record);
    edit::set_in_place(path, &keys).map_err(|e| match e {
        // A config from before the record existed has no line to put it on.
        edit::EditError::Missing { .. } => anyhow!(
            "{e}: add `turntable_error_deg: [0.0, 0.0]` and `calibrated: null` under \
             stage.geometry (the shipped config.yaml has both) and run again with --from {}",
            record.views
        ),
        e => anyhow!(
            "{e}; the fit is kept in {}/calibration.json: fix the file and run again with --from {}",
            record.views,
            record.views
        ),
    })
}
