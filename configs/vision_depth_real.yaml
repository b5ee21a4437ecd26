# jaxservo vision depth --config configs/vision_depth_real.yaml: the same experiment
# as configs/vision_depth.yaml through a real camera: a barrel lens (rendered through
# it, detected through it: the image is undistorted with the lens model, the square
# detected there, its vertices mapped back), then a sensor with optical blur
# (sigma 1 px), photon noise (5000 e full well) and read noise (10 e), gamma 2.2
# (the detector is told) and JPEG at quality 90.
depth_ranges:
- [0.34, 0.39]
- [0.24, 0.29]
- [0.59, 0.64]
poses_per_range: 200
max_tilt_deg: 30.0
centre_fraction: 0.6
detector:
  gamma: 2.2
supersample: 2
lens: {k1: -0.25, k2: 0.12, p1: 0.0008, p2: -0.0005}
sensor:
  exposure: 0.9
  blur_sigma_px: 1.0
  full_well_e: 5000.0
  read_noise_e: 10.0
  gamma: 2.2
  jpeg_quality: 90
  seed: 0
seed: 0
