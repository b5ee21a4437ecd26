# A global sensitivity analysis (Sobol' indices, Saltelli's sampling through
# SALib) of the free-flying camera's servo on the paper's square: seven
# continuous factors sampled in their ranges instead of a grid, one episode
# per design row (its factor values and one initial pose, shared by the rows
# that the estimators compare). 256 base samples x (7 + 2) = 2304 episodes of
# 10 s at 30 Hz. Writes indices.json / indices.csv / indices.txt (first-order
# S1 and total ST of each output, with 95 % bootstrap intervals) and
# sensitivity_indices.png besides the episode table.
#   jaxservo study configs/sensitivity_sobol.yaml      (run again to resume)
name: sensitivity-sobol
backend: camera
scenario:
  target: square
  desired_depth: 0.30
  duration: 10.0
  camera_rate: 30.0
  v_max: 0.25
  w_max_deg: 30.0
  settle_px: 1.0
  settle_dwell_s: 0.5
poses:
  offset_xy_m: 0.04
  offset_z_m: [-0.20, -0.05]
  tilt_deg: 10.0
  roll_deg: [-60.0, 60.0]
  attempts: 4
# The factors the design does not sample: one level each.
rounding: [false]
interaction: [paper]
depth_source: [estimated]
side_error: [0.0]
chunk_size: 576
seed: 0
design:
  method: sobol
  samples: 256             # base samples N (a power of 2)
  factors:                 # [low, high], uniform
    noise_px: [0.0, 1.0]          # pixel noise sigma [px]
    focal_error: [-0.10, 0.10]    # relative focal-length error of the controller
    lens_k1_error: [-0.20, 0.20]  # error of the controller's k1
    hand_eye_mm: [0.0, 20.0]      # hand-eye translation error [mm]
    hand_eye_deg: [0.0, 5.0]      # hand-eye rotation error [deg]
    gain: [0.5, 2.0]              # the constant gain lambda [1/s]
    latency_prob: [0.0, 1.0]      # probability of the one-frame latency
  seed: 1
  bootstrap: 200
  conf_level: 0.95
  outputs: [converged, settling_time_s, final_true_pixel_error_px, peak_speed_m_s]
