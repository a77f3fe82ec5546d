# Testbed configuration: every hardware, camera, body, estimator, sweep and IPC parameter.
# Units are SI (m, rad, s) unless the field's name says otherwise (_deg, _px, _hz, ...).
# `testbed config check` validates this file; every tool reads it, so derived outputs
# (landmark map, diagram, CAD) cannot drift from what runs.

camera:
  # Camera Module 3 (standard lens), 1536x864 sensor mode, 66 deg horizontal FOV.
  # Placeholder intrinsics until `testbed calibrate solve` writes measured ones.
  width_px: 1536
  height_px: 864
  fx_px: 1182.61
  fy_px: 1182.61
  cx_px: 767.5              # pixel (0, 0) is the centre of the top-left pixel
  cy_px: 431.5
  distortion: { k1: 0.012, k2: -0.03, p1: 0.0005, p2: -0.0003, k3: 0.0 }   # OpenCV model
  hfov_deg: 66.0            # reference only; must agree with fx_px within 1 deg
  calibrated_at: null       # the capture.rpicam.lock these intrinsics hold at (`calibrate solve --write` records it)

body:
  semi_axes_m: [0.080, 0.065, 0.050]   # body x (toward the camera at turntable 0), y, z (up)
  marker_dictionary: DICT_4X4_50
  marker_size_m: 0.011      # black square, border included
  quiet_zone_cells: 1       # white margin in marker cells; OpenCV 4.6 needs at least 1
  placement:
    count: 35               # 35 markers x 4 corners = 140 landmarks
    seed: 2
    min_separation_m: 0.021 # pad centres; pads are 14.7 mm, so at least 20.7 mm
    density_bias: 0.9       # feature density is uneven on purpose: markers crowd toward
    dense_direction: [1.0, 0.0, 0.0]  # this side (the camera's at turntable 0)
    bald_patch:             # no markers here: the interesting failure is a bald patch in view
      direction: [-0.6, 0.8, 0.0]     # unit vector, body frame; faces the camera at turntable 233 deg
      half_angle_deg: 30

stage:
  rail:                     # leadscrew; linear quantities in m, m/s, m/s^2
    driver: tmc2209
    steps_per_rev: 200
    microsteps: 16
    unit_per_rev: 0.008     # lead: 8 mm per revolution -> 2.5 um per microstep
    travel: 0.60
    max_speed: 0.02
    acceleration: 0.05
    backlash: 0.0001        # expected; measure it with `approach: direct` (the overshoot must exceed it)
    drive_error: { microstep: 0.03, per_motor_rev: 2.0e-6 }   # expected amplitudes: of a full step; the screw's wobble (m)
    # trigger_phase: stepper-phase homing, the driver's phase where the switch stops the axis (`testbed stage phase`)
    homing: { seek_speed: 0.01, slow_speed: 0.0005, backoff: 0.003, timeout_s: 90, max_travel: 0.65, debounce_s: 0.002, trigger_phase: 13 }
    approach: { direction: positive, overshoot: 0.002 }   # positive | negative | direct
    pins: { step: 17, dir: 27, enable: 22, limit: 5 }
    uart: { device: /dev/ttyAMA0, address: 3 }   # PDN_UART through 1 kOhm to GPIO 14/15; MS1 = MS2 = high: address 3, 16 microsteps
  turntable:                # angular quantities in rad, rad/s, rad/s^2
    driver: tmc2209
    steps_per_rev: 200
    microsteps: 16
    unit_per_rev: 0.10471975511965977   # 2 pi / 60: a printed worm (one start) and 60-tooth wheel
    travel: 6.283185307179586
    max_speed: 0.25         # 7,640 steps/s
    acceleration: 0.5
    backlash: 0.002         # the worm's at the table
    drive_error: { microstep: 0.03, per_motor_rev: 1.5e-5 }   # of a full step; the worm's once-per-turn error (rad)
    homing: { seek_speed: 0.2, slow_speed: 0.005, backoff: 0.03, timeout_s: 90, max_travel: 6.5, debounce_s: 0.002, trigger_phase: 52 }
    approach: { direction: positive, overshoot: 0.01 }
    pins: { step: 23, dir: 24, enable: 25, limit: 6 }
    uart: { device: /dev/ttyAMA3, address: 3 }   # a second UART (GPIO 8/9, dtoverlay=uart3-pi5): both drivers are address 3 at 16 microsteps
  geometry:                 # measure on the assembled rig (calibration step 2)
    rail_axis: [1.0, 0.0, 0.0]        # rig frame, from the body toward the camera
    rail_zero_m: 0.65                 # optical centre's stand-off at rail position 0 (homed, pulled off)
    mount_offset_m: [0.0, 0.0, 0.0]   # optical centre off the rail line
    mount_offset_sigma_m: 0.0005      # how well that is known (calipers against a printed part)
    mount_rotation_deg: [0.0, 0.0, 0.0]
    up_axis: [0.0, 0.0, 1.0]
    turntable_axis: [0.0, 0.0, 1.0]
    turntable_pivot_m: [0.0, 0.0, 0.0]
    turntable_error_deg: [0.0, 0.0]   # the table's once-per-turn angle error (the wheel off centre)
    turntable_error_sigma_deg: 0.03   # how large it may be uncalibrated (16 um of eccentricity at the 30 mm pitch radius)
    angle_sigma_deg: 0.5              # how well the mounting and the axes are known by hand, per axis
    calibrated: null                  # written by `testbed calibrate rig --write`
  settle_s: 0.3

light:                      # the arm's settings are sweep axes: run.light_arm_deg, run.light_elevation_deg
  distance_m: 0.5
  pwm_frequency_hz: 25000   # far above the rolling shutter's line rate: no banding
  pwm_pin: 18

estimator:
  sigma_pixel: 0.7          # measure it with `testbed calibrate noise`
  oblique_noise: true       # noise / cos(incidence): foreshortened markers give noisier corners
  # A station's frames repeat each landmark's error: a bias held at the station (px per m of
  # the landmark's distance, at any incidence) + white noise per frame (face-on px); replaces
  # sigma_pixel. `calibrate rig --write` measures the bias. Off: every frame counts as independent with sigma_pixel. marker_shared:
  # the part of a corner's bias its marker's four corners share (RMS ratio; 0.5 if
  # independent; measured 0.20 to 0.27 by `corner_repeat_probe`): the rest shrinks or shears
  # a marker.
  repeat_noise: { enabled: true, white_px: 0.027, bias_px_per_m: 0.088, marker_shared: 0.24 }
  # Frames are taken with the stage settled: between two of one station the camera has not
  # moved (the pose carried without process noise, and a zero-velocity update to within what
  # a settled stage's vibration leaves).
  at_rest: { enabled: true, velocity_sigma_mps: 1.0e-5 }
  process_noise:
    accel_psd: 1.0e-9       # m^2/s^3, constant-velocity model
    attitude_psd: 1.0e-10   # rad^2/s, attitude random walk
    feed_forward_fraction: 0.02   # 1-sigma error of a fed-forward stage move, per unit of move
  iterations: { max: 10, tol_position_m: 1.0e-7, tol_attitude_rad: 1.0e-7 }
  gate: { enabled: true, probability: 0.999 }
  starvation:
    enabled: true
    min_accepted: 4         # one marker, once converged
    min_accepted_wide_prior: 8   # two markers while the prior is wide: one marker's four coplanar
    wide_prior_attitude_deg: 1.0 # corners admit a flipped pose (BENCHMARKS.md, "Consistency")
    gate_growth: 1.5
    max_gate_factor: 1000.0
    covariance_inflation: 10.0
  covariance_floor: { position_m: 2.0e-6, attitude_deg: 0.0005 }   # a guard against collapse, below the
                            # best the filter reaches (7 um, 0.0026 deg at 0.2 m); not the truth's resolution
  initial:
    source: config          # config: offset from the first station's nominal pose; pnp: PnP on the first frame (pipeline)
    position_offset_m: [0.066, -0.066, 0.066]          # 114 mm
    attitude_offset_axis: [0.57735, -0.57735, 0.57735]
    attitude_offset_deg: 10
    sigma_position_m: 0.10
    sigma_velocity_mps: 0.01
    sigma_attitude_deg: 10
  stage_feed_forward: true  # propagate through the commanded stage move between stations
  restart_inflation: 4.0    # variance scale on the last estimate when a restarted estimator resumes from it

run:
  mode: aruco               # aruco | natural
  stations_m: [0.6, 0.5, 0.4, 0.3, 0.2]   # stand-off, visited far to near
  turntable_deg: [0]
  light_levels: [1.0]
  light_arm_deg: [40]       # protractor: azimuth of the light from the rail axis, about up (set by hand on the rig)
  light_elevation_deg: [30] # above the horizontal plane through the pivot (set by hand on the rig)
  frames_per_station: 20
  frame_interval_s: 0.1
  steady_state_after: 10    # updates; the summary's "steady state" starts here
  converged_position_m: 0.005
  max_restarts: 2           # daemons that die mid-sweep are restarted (this many in all) and the station redone

simulator:
  pixel_noise_px: 0.7
  oblique_noise: true       # the direct simulator's noise grows as 1 / cos(incidence) too
  dropout: 0.05
  outlier_fraction: 0.0     # fraction of reported landmarks carrying another's pixel
  seed: 1
  max_incidence_deg: 75
  edge_margin_px: 4
  render:                   # the simulated camera (scene renderer)
    exposure_dn: 200        # white surface facing a level-1 light at light.distance_m
    gain: 1.0
    ambient: 0.02           # fill light: a fraction of the key light
    full_well_e: 6000       # electrons at 255 DN: shot noise
    read_noise_dn: 1.5
    specular: 0.0           # 0: matte print; > 0: highlights that move with the camera
    shininess: 40
    defocus_sigma_px: 0.0
    supersample: 3          # rays per pixel side: a sensor integrates over its pixels; one
                            # ray per pixel aliases marker edges into a range bias
    supersample_contrast_dn: 0.5  # ... where a pixel's centre differs from a neighbour's by
                            # more than this (DN, before noise) or an object's edge crosses it
    texture_px: 2048        # surface maps (albedo, relief, shadows): texels around the equator
    surface_seed: 5
    crater_count: 400
    boulder_count: 800
    post_in_view: false     # a light-arm post in frame (clutter)
    relief:                 # the craters and boulders as topography: shading and cast shadows
      enabled: true
      crater_depth_to_diameter: 0.15   # bowl depth below the rim over the rim's diameter
      rim_to_depth: 0.3                # rim height above the surroundings over the depth
      boulder_height_to_diameter: 0.25
      light_radius_m: 0.025            # the LED panel's radius: every shadow's penumbra
  stage:                    # the simulated stage's physics (the stage: section is what the rig believes)
    switch_latency_s: 0.02        # actuation to input: 0.2 mm late at seek speed, 10 um at slow
    switch_latency_jitter_s: 0.001
    missed_step_probability: 0.0
    seed: 3                 # the budget's homings; a run's stage draws from the run's seed
    rail: { backlash: 0.0001, switch_repeatability: 2.0e-6, switch_hysteresis: 0.0003, microstep_phase: 37.6 }
    turntable: { backlash: 0.002, switch_repeatability: 3.0e-5, switch_hysteresis: 0.01, microstep_phase: 21.3 }
  as_built:                 # the rig as it was really built; stage.geometry is what it believes
    rail_axis: [0.9999802, 0.0052359, -0.0034907]  # 0.3 deg yaw, 0.2 deg pitch off the design
    rail_zero_m: 0.6508                             # the rail's zero 0.8 mm farther out
    mount_offset_m: [0.0004, -0.0005, 0.0003]       # what calipers miss
    mount_rotation_deg: [0.3, -0.2, 0.4]
    turntable_axis: [0.0043633, -0.002618, 0.9999871]  # 0.25 and 0.15 deg off vertical
    turntable_pivot_m: [0.0006, -0.0004, 0.002]     # the height along the axis changes nothing
    turntable_error_deg: [0.012, -0.018]            # the wheel 11 um off its bearing's centre
    drive:                                          # what the motors and reductions repeat
      rail: { microstep: [0.015, 0.02], per_motor_rev: [1.0e-6, -1.5e-6] }
      turntable: { microstep: [0.02, -0.015], per_motor_rev: [8.0e-6, -1.0e-5] }

detector:                   # OpenCV 4.6 ArUco (contrib)
  aruco3: false             # 4.6 skips the sub-pixel refinement under ArUco3: corners come out integer
  refine_win_cells: 0.5     # cornerSubPix half-window, in marker cells as imaged
  refine_win_max_px: 8
  edge_refinement: true     # then intersect sub-pixel edge lines: no inward corner bias
  refine_max_iterations: 50
  refine_min_accuracy: 0.01
  adaptive_thresh_win_min: 3
  adaptive_thresh_win_max: 33
  adaptive_thresh_win_step: 10
  min_marker_perimeter_rate: 0.02
  search_every: 20          # frames between whole-frame searches at most; between them the markers
                            # found are tracked from the filter's prior (1: search every frame)
  guide_max_px: 1.0         # a prior more uncertain than this at a corner (px, 3 sigma) does not guide

natural:                    # natural features (run.mode: natural, or run --mode natural)
  map: data/natural_map.bin # built by `testbed map build` from a fiducial run with recorded frames
  orb: { features: 3000, scale_factor: 1.2, levels: 8, fast_threshold: 12, edge_px: 31, subpixel_win_px: 0 }   # 0: positions from
                            # the pyramid level, corrected for its pixel centres (measured best); > 0 also cornerSubPix at level 0
  klt: { window_px: 21, levels: 0, max_forward_backward_px: 0.5 }   # levels 0: KLT only runs between frames at rest
                            # (sub-pixel motion): coarser levels cost a third of its time and moved no station's error (BENCHMARKS)
  association:
    ratio: 0.8              # Lowe's ratio test on Hamming distances
    max_hamming: 64         # of 256 bits
    window_sigma: 3.0       # search window: sigmas of the predicted innovation covariance
    min_window_px: 4
    max_window_px: 150      # a wider prior is no prior: match the whole map and solve PnP
    map_sigma_m: 0.000001   # a landmark's own position error, apart from its survey view's (a consider term): enters the pixel noise
                            # (the simulated print is its model; on the rig, how far the print may be from it off the surface)
    truth_tolerance_m: 0.002  # simulator: an association off by more than this is counted wrong
  sigma_px: 0.012           # a natural landmark's pixel noise, face-on, aligned (natural.direct): a first update's residuals
                            # are 0.013 to 0.019 px RMS (0.76 to 0.84 of their sigma); keypoints (direct off): 1.2
  min_accepted: 10          # an update, and a PnP without a prior, need this many (fiducials: starvation.min_accepted)
  shared_px: 0.0            # an image shift all of a frame's landmarks share, per axis, on top of sigma_px (0: off)
  direct: { enabled: true, window_px: 13, max_shift_px: 3.0, min_ncc: 0.8 }   # locate each associated landmark by
                            # aligning its surveyed patch (warped to the prior's view) to the frame; off: at its keypoint
  # Of sigma_px, white_px is new every frame (natural_repeat_probe: 0.01 px at rest) and the rest
  # an offset from the map point held for the station. Off the survey, held too and per
  # landmark: light_px_per_deg per degree of the frame's light off the survey's lights (the
  # relief's shading moves what aligns), view_px_per_deg per degree of its view off the survey's
  # views at 0.4 m, as 0.4 m / depth elsewhere (the relief is not the plane a patch is warped
  # by, and what it moves is a length at the landmark); each angle what an interpolation
  # between the surveyed ones leaves (beyond the last: the angle to the nearest). What a
  # frame's landmarks share off the survey is a pose error, added to the estimate as a consider
  # term: turn_mrad_per_deg of apparent turn about the body's vertical through the surface in
  # view (across the view against pan) and range_um_per_deg of range, per degree of the frame's
  # view and light off the survey, at 0.4 m (as sqrt(depth) and depth^2 elsewhere). All four
  # are sized on runs turned and lit off their survey and on the natural Monte Carlos, per
  # camera axis (BENCHMARKS.md, "Natural path"). Off: every frame independent.
  repeat_noise: { enabled: true, white_px: 0.01, light_px_per_deg: 0.045, view_px_per_deg: 0.075, turn_mrad_per_deg: 0.18, range_um_per_deg: 50 }
  max_tracks: 800           # at most MAX_OBSERVATIONS (1024), an observation batch
  redetect_below: 400
  marker_margin_m: 0.001    # the fiducials are not natural features: ignore keypoints on pads
  max_incidence_deg: 70
  map_build:
    merge_radius_m: 0.0015
    max_hamming: 60
    min_observations: 4
    min_stations: 2
    max_pose_sigma_m: 0.002
    triangulate: false      # true: refine by the rays (a turntable survey gives the parallax), the
    surface_sigma_m: 0.0003 #   ellipsoid a prior of this 1-sigma (the print's tolerance)
    min_parallax_deg: 3

capture:                    # the rig's camera (testbed daemon capture --source rpicam)
  rpicam:
    command: rpicam-vid
    extra_args: []
    framerate: 10
    shutter_us: 20000         # fixed exposure, gain and white balance: repeatable frames
    analogue_gain: 1.0
    discard_frames: 3         # after each capture request: frames exposed while moving
    lock: { lens_position: 2.5, mode: "1536:864:10:P" }   # manual focus (dioptres: 1 / 0.4 m) and sensor mode: the intrinsics hold only here
  v4l2:                     # a webcam (testbed daemon capture --source v4l2): set camera: to its size
    device: 0               # /dev/video0
    framerate: 30
    discard_frames: 5         # the driver queues 4 (OpenCV's V4L2 default), the pipe 1

calibration:                # testbed calibrate capture / solve (calibration step 1)
  board: { squares_x: 9, squares_y: 6, square_m: 0.030, marker_m: 0.022, dictionary: DICT_5X5_100 }   # fits A4
  min_corners: 12
  min_views: 15

ipc:
  domain: testbed
  frame_buffers: 4
  observation_buffers: 16
  estimate_buffers: 64
