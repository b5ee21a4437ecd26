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
  l0: 3.6067170594989104
  linf: 3.6067170594989104
  l0_slope: 0.0
kp:
- 243.91377724705822
- 301.2669958021734
- 224.91788417453546
- 10.157134827147239
- 9.288865384870652
- 42.10760449669665
ki:
- 6888.111008966374
- 4095.3220777665565
- 4403.215599182993
- 908.2486212918573
- 388.1986241504438
- 54.77061820668488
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
