# jaxservo's depth solvers against cv2.solveP3P (P3P, AP3P) and solvePnP(IPPE_SQUARE).
poses: 10000
depth_range: [0.2, 0.7]
max_tilt_deg: 60.0
side: 0.02
wrong_root_threshold: 0.05
seed: 1
dtype: float64
