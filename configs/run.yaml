# The paper's eye-in-hand experiment (section IV-C, Figs. 5-9) on the shipped
# UR5e-class arm; these are the built-in defaults of `jaxservo run`.
target: square                  # the 2 cm black square (or: cuboid, its top face)
desired_depth: 0.30             # camera to square at the goal [m]
desired_tilt_deg: [0.0, 0.0]    # fronto-parallel goal
desired_roll_deg: 0.0
initial_offset: [0.03, -0.02, -0.15]     # start, in the desired camera frame [m]
initial_rotation_deg: [4.0, -6.0, 30.0]  # rotation vector of the start [deg]
duration: 20.0                  # [s]
camera_rate: 30.0               # vision loop [Hz] (33 physics steps: 30.3 Hz)
physics_dt: 0.001               # inner PI loop and physics [s]
latency_frames: 0
interaction: paper              # L_hat = L(s, (Z* + Z) / 2), the paper's form
depth_source: estimated         # Z: the depth solver's, from the image
depth_method: paper             # the paper's two triplets
rounding: true                  # integer pixels, as the paper's simulation
noise_px: 0.0
z_const: 0.3
gain:                           # constant P-type vision gain
  l0: 0.5
  linf: 0.5
  l0_slope: 0.0
kp: [200.0, 200.0, 100.0, 20.0, 20.0, 20.0]        # [N m s/rad]
ki: [2000.0, 2000.0, 1000.0, 200.0, 200.0, 200.0]  # [N m/rad]
v_max: 0.25                     # camera twist saturation [m/s]
w_max_deg: 30.0                 # [deg/s]
continuity_rate: null
settle_px: 1.0
settle_dwell_s: 0.5             # settled: inside the band for this long up to the end [s]
joint_limits: false             # flag episodes that leave the joint ranges
compare_rules: true             # the same episode under the six legacy rules' pairs
seed: 0
dtype: float64
