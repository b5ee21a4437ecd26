# jaxservo vision servo: the paper's arm episode with rendered images in the loop
# (the built-in default): MuJoCo C physics and renderer, OpenCV detection, jaxservo's
# depth and control; compared with the batched MJX run of the same scenario.
scenario:
  target: square
  desired_depth: 0.3
  desired_tilt_deg:
  - 0.0
  - 0.0
  desired_roll_deg: 0.0
  initial_offset:
  - 0.03
  - -0.02
  - -0.15
  initial_rotation_deg:
  - 4.0
  - -6.0
  - 30.0
  duration: 20.0
  camera_rate: 30.0
  physics_dt: 0.001
  latency_frames: 0
  interaction: paper
  depth_source: estimated
  depth_method: paper
  rounding: true
  noise_px: 0.0
  z_const: 0.3
  gain:
    l0: 0.5
    linf: 0.5
    l0_slope: 0.0
  kp:
  - 200.0
  - 200.0
  - 100.0
  - 20.0
  - 20.0
  - 20.0
  ki:
  - 2000.0
  - 2000.0
  - 1000.0
  - 200.0
  - 200.0
  - 200.0
  v_max: 0.25
  w_max_deg: 30.0
  continuity_rate: null
  settle_px: 1.0
  settle_dwell_s: 0.5
  joint_limits: false
  compare_rules: false
  seed: 0
  dtype: float64
detector:
  min_area_px: 200.0
  border_px: 3.0
  min_contrast: 40.0
  band_px: 4.0
  edge_margin: 0.15
  max_line_rms_px: 0.35
  max_corner_shift_px: 3.0
  marker_fraction: 0.45
  marker_radius_fraction: 0.075
supersample: 2
compare_mjx: true
strip_frames: 8
video: true
video_scale: 0.5
