# jaxservo calibrate: camera and hand-eye calibration from rendered ChArUco views
# (the built-in default). A 7 x 5 board of 25 mm squares on the table; the probe
# camera (the FLEA3 intrinsics, a barrel lens) views it from 20 random poses for
# cv2.calibrateCameraExtended, and the arm's eye camera from 12 joint configurations
# for cv2.calibrateHandEye (every method); results against the rendering's truth.
board:
  squares_x: 7
  squares_y: 5
  square_mm: 25.0
  marker_mm: 18.0
  dictionary: DICT_4X4_50
  margin_squares: 0.5
  texels_per_square: 96
  thickness_mm: 2.0
lens:  # all zero: MuJoCo's pinhole
  k1: -0.25
  k2: 0.12
  p1: 0.0008
  p2: -0.0005
  k3: 0.0
views: 20
depth_range:
- 0.3
- 0.55
max_tilt_deg: 40.0
centre_fraction: 0.7
min_corners: 8
fix_k3: true
supersample: 2
hand_eye:
  views: 12
  depth_range:
  - 0.3
  - 0.45
  max_tilt_deg: 25.0
  max_roll_deg: 60.0
seed: 0
