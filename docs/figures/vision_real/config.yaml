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
  gamma: 2.2
supersample: 2
lens:
  k1: -0.25
  k2: 0.12
  p1: 0.0008
  p2: -0.0005
  k3: 0.0
  k4: 0.0
  k5: 0.0
  k6: 0.0
sensor:
  exposure: 0.9
  defocus_px: 0.0
  blur_sigma_px: 1.0
  exposure_time_s: 0.0
  full_well_e: 5000.0
  read_noise_e: 10.0
  gamma: 2.2
  jpeg_quality: 90
  seed: 0
seed: 0
