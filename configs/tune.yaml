# Gain tuning through the rollout: the paper's eye-in-hand experiment on the MJX
# arm (15 s episodes, physics at 1 kHz, vision at 30 Hz, integer pixels), from
# 16 initial poses. Adam tunes the constant vision gain lambda and one factor on
# each of the PI loop's kp and ki (log-parameterised, 3 parameters) by
# forward-mode gradients through the whole episode (jax.jacfwd; `gradient:
# reverse` gives the same gradient at about twice the time), then a
# 5 x 5 x 5 grid over the same parameters (a factor 4 either way) on the same
# scenarios, random search and CMA-ES (at the gradient's measured compute) are
# the baselines, and all run on 16 held-out poses.
#   jaxservo tune configs/tune.yaml      (run again to resume)
name: tune
backend: arm
scenario:
  target: square
  desired_depth: 0.30
  duration: 15.0
  camera_rate: 30.0
  physics_dt: 0.001
  rounding: true
  noise_px: 0.0
  interaction: paper
  depth_source: estimated
  gain: {l0: 0.5, linf: 0.5, l0_slope: 0.0}
  v_max: 0.25
  w_max_deg: 30.0
  settle_px: 1.0
  settle_dwell_s: 0.5
  compare_rules: false
poses:
  offset_xy_m: 0.03
  offset_z_m: [-0.15, -0.05]
  tilt_deg: 8.0
  roll_deg: [-45.0, 45.0]
  attempts: 4
train_episodes: 16
heldout_episodes: 16
heldout_every: 0          # > 0: held-out loss every N steps, tuned gains chosen on it
gain_form: constant
tune_pi: scale
loss:
  velocity_weight: 0.1
  image_weight: 1.0
  image_margin_px: 40.0
  torque_weight: 10.0
optimizer: {name: adam, learning_rate: 0.15, steps: 25, schedule: cosine, final_fraction: 0.1, clip_norm: null}
gradient: forward        # jax.jacfwd: the same gradient as reverse mode, half the compile (README, "Gain tuning")
grid: {points: 5, span: 4.0, batch: 8}
# Random search and CMA-ES get the compute the gradient method spent, measured in
# forward-episode equivalents in the same run; a population of 8 (the grid's
# batch) shares the grid's compiled forward program.
baselines: {random_search: true, cma: true, cma_sigma0: 0.5, cma_popsize: 8, seed: 0}
seed: 0
