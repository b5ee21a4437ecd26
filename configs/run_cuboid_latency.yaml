# The arm servoing on the cuboid's top face (4 x 3 cm) with a one-frame vision
# latency, 0.3 px Gaussian pixel noise on top of rounding, and an adaptive gain.
target: cuboid
desired_depth: 0.28
initial_offset: [0.02, 0.0, -0.12]
initial_rotation_deg: [-5.0, 5.0, -40.0]
duration: 15.0
latency_frames: 1
noise_px: 0.3
gain:
  l0: 1.5
  linf: 0.4
  l0_slope: 30.0
compare_rules: false
