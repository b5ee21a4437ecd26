# The paper's depth tables (Tables I-VIII); these are the built-in defaults.
focal_px: 2264.1509433962265   # 12 mm lens / 5.3 um pixels (FLEA3 FL3-U3-13E4C-C)
width: 1280
height: 1024
side: 0.02                      # the 2 cm black square
depth_ranges:                   # Table VII, experiments 1-3 [m]
  - [0.34, 0.39]
  - [0.24, 0.29]
  - [0.59, 0.64]
poses_per_range: 5000
max_tilt_deg: 30.0
rounding: true
noise_px: 0.0
newton_start: 0.5
seed: 0
dtype: float64
chunk: 4096
