# Per-joint PI tuning on the MJX arm: the constant vision gain and the twelve
# PI gains (kp_j, ki_j), 13 log-parameters, by forward-mode gradients through
# 2 s episodes (physics at 1 kHz, vision at 30 Hz), against random search and
# CMA-ES given the gradient's measured compute (forward-episode equivalents,
# compiles apart). A 13-parameter grid is not affordable (5^13 points): that is
# where the gradient should pay off, and what this run measures. About 2.4
# minutes on 2 CPU cores with a cold compile cache (3 in reverse mode: the
# same results, twice the compile). Adam's
# steps are about learning_rate in log units: at 0.1, 12 cosine-decayed steps
# moved lambda by a factor 2 where the baselines found 2.8 (and both baselines
# beat it); at 0.25 see README "Gain tuning".
#   jaxservo tune configs/tune_per_joint.yaml      (run again to resume)
name: tune-per-joint
backend: arm
scenario:
  target: square
  desired_depth: 0.30
  duration: 2.0
  camera_rate: 30.0
  physics_dt: 0.001
  rounding: true
  noise_px: 0.0
  interaction: paper
  depth_source: estimated
  gain: {l0: 1.0, linf: 1.0, l0_slope: 0.0}
  v_max: 0.25
  w_max_deg: 30.0
  settle_px: 1.0
  compare_rules: false
poses:
  offset_xy_m: 0.02
  offset_z_m: [-0.06, -0.02]
  tilt_deg: 5.0
  roll_deg: [-20.0, 20.0]
  attempts: 4
train_episodes: 4
heldout_episodes: 8
heldout_every: 2          # the tuned gains are chosen on the held-out loss
early_stop: 0
gain_form: constant
tune_pi: per_joint
loss:
  velocity_weight: 0.1
  image_weight: 1.0
  image_margin_px: 40.0
  torque_weight: 10.0
optimizer: {name: adam, learning_rate: 0.25, steps: 12, schedule: cosine, final_fraction: 0.1, clip_norm: null}
gradient: forward        # jax.jacfwd: the same gradient as reverse mode, half the compile (README, "Gain tuning")
grid: {points: 0, span: 4.0, batch: 8}
baselines: {random_search: true, cma: true, cma_sigma0: 0.5, cma_popsize: 8, seed: 0}
seed: 0
