name: tune-per-joint
backend: arm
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
  duration: 2.0
  camera_rate: 30.0
  physics_dt: 0.001
  latency_frames: 0
  interaction: paper
  depth_source: estimated
  depth_rule: null
  depth_method: paper
  rounding: true
  noise_px: 0.0
  z_const: 0.3
  gain:
    l0: 1.0
    linf: 1.0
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
  damping_max: 0.05
  settle_px: 1.0
  settle_dwell_s: 0.5
  joint_limits: false
  compare_rules: false
  lens: null
  calibration: null
  calibration_method: ANDREFF
  seed: 0
  dtype: float64
poses:
  offset_xy_m: 0.02
  offset_z_m:
  - -0.06
  - -0.02
  tilt_deg: 5.0
  roll_deg:
  - -20.0
  - 20.0
  attempts: 4
train_episodes: 4
heldout_episodes: 8
heldout_every: 2
gain_form: constant
tune_pi: per_joint
also_tune: []
bounds: []
early_stop: 0
loss:
  velocity_weight: 0.1
  image_weight: 1.0
  image_margin_px: 40.0
  torque_weight: 10.0
optimizer:
  name: adam
  learning_rate: 0.25
  steps: 12
  schedule: cosine
  final_fraction: 0.1
  clip_norm: null
gradient: reverse
grid:
  points: 0
  span: 4.0
  batch: 8
baselines:
  random_search: true
  cma: true
  cma_sigma0: 0.5
  cma_popsize: 8
  seed: 0
seed: 0
