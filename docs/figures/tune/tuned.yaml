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
duration: 15.0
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
  l0: 2.3095366275443943
  linf: 2.3095366275443943
  l0_slope: 0.0
kp:
- 205.75058608567062
- 205.75058608567062
- 102.87529304283531
- 20.575058608567062
- 20.575058608567062
- 20.575058608567062
ki:
- 15635.500415403547
- 15635.500415403547
- 7817.750207701773
- 1563.5500415403546
- 1563.5500415403546
- 1563.5500415403546
v_max: 0.25
w_max_deg: 30.0
continuity_rate: null
settle_px: 1.0
joint_limits: false
compare_rules: false
seed: 0
dtype: float64
