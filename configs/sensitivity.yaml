# A Monte Carlo sensitivity study of the paper's scenario on the free-flying
# camera: convergence and depth accuracy against pixel quantization and noise,
# for each rule, from 64 initial poses per condition (rotations of up to
# +-90 deg about the optical axis). 4 noise levels x 2 roundings x 3 forms of
# L_hat (current, the paper's, desired) x 2 depth sources (the true depths, the
# estimated ones) = 48 conditions, 3072 episodes of 20 s at 30 Hz. The form and
# the depth error are separate factors (desired/true and desired/estimated are
# the same law: L(s*, Z*) uses no current depth).
#   jaxservo study configs/sensitivity.yaml      (run again to resume)
name: sensitivity
backend: camera
scenario:
  target: square
  desired_depth: 0.30
  duration: 20.0
  camera_rate: 30.0
  v_max: 0.25
  w_max_deg: 30.0
  settle_px: 1.0
  settle_dwell_s: 0.5
episodes_per_condition: 64
poses:
  offset_xy_m: 0.04
  offset_z_m: [-0.20, -0.05]
  tilt_deg: 10.0
  roll_deg: [-90.0, 90.0]
  attempts: 4
rounding: [true, false]
noise_px: [0.0, 0.5, 1.0, 2.0]
interaction: [current, paper, desired]    # the form of L_hat
depth_source: ["true", estimated]         # its depths (quote "true": YAML reads it as a boolean)
gain:
  - {l0: 0.5, linf: 0.5, l0_slope: 0.0}
latency_frames: [0]
focal_error: [0.0]
side_error: [0.0]
hand_eye_mm: [0.0]
hand_eye_deg: [0.0]
chunk_size: 512
seed: 0
