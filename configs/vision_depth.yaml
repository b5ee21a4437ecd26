# jaxservo vision depth: Tables VII-VIII from rendered images (the built-in default).
# The 2 cm square at the paper's three depth ranges, random tilts up to 30 deg, rendered
# by MuJoCo (2x supersampled), its vertices detected by OpenCV; depths from triplets
# (1,2,3) and (1,2,4) of the detected, the rounded and the exact vertices.
depth_ranges:
- - 0.34
  - 0.39
- - 0.24
  - 0.29
- - 0.59
  - 0.64
poses_per_range: 200
max_tilt_deg: 30.0
centre_fraction: 0.6
detector:
  min_area_px: 200.0
  border_px: 3.0
  min_contrast: 40.0
  band_px: 4.0
  edge_margin: 0.15
  max_line_rms_px: 0.35
  max_corner_shift_px: 3.0
  marker_fraction: 0.45
  marker_radius_fraction: 0.075
supersample: 2
seed: 0
