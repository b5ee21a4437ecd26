"""Fiducial targets (jaxservo.fiducial): ArUco and AprilTag markers found by
cv2.aruco and refined by the square's edge fit, against exact ground truth.

Oracle: each marker is drawn from its bit pattern through the exact homography of
its pose in the FLEA3 camera, every pixel the mean of 8 x 8 point samples of the
pattern (the coverage of jaxservo.synthetic, no interpolation of a texture); an
all-black marker drawn so is synthetic.square_image of the same corners. The
sampling quantizes an edge along the pixel grid to 1/16 px and averages out
along oblique ones: the refined corners of 6 poses moved by 0.0012 px median,
0.0026 px max between 8 x 8 and 24 x 24 samples, so the oracle is exact to
about 0.003 px as the fit sees it.

Tolerances (px unless stated; measured on 12 poses per dictionary, 2 cm markers
at 0.24-0.5 m, tilt up to 35 deg, 92-190 px a side):
  SHARP_MEDIAN_TOL, SHARP_MAX_TOL   refined corners, exact images (measured
                   0.0018 / 0.0069 for both dictionaries; 0.0021 / 0.0070 from
                   OpenCV's CORNER_REFINE_SUBPIX corners).
  OPENCV_FACTOR    the refined median error is at least this many times below
                   OpenCV's own corners (measured: 390x below its contour
                   corners, 0.705 px median; 89-95x below CORNER_REFINE_SUBPIX,
                   0.19 px; under a blur of sigma 2, 456-539x and 307-318x).
  BLUR_MEDIAN_TOL  the issue's bound under a Gaussian blur of sigma 1.5-2 px
                   (measured 0.0016-0.0019 median).
  BLUR_MAX_TOL     the largest error under that blur (measured 0.0104; 0.0105
                   from the SUBPIX corners; ~5x margin).
  NOISY_MEDIAN_TOL median under blur 1.5 px plus photon and read noise (5000 e-
                   full well, 10 e- read noise): measured 0.017-0.020, max 0.052.
  DEPTH_RTOL       relative error of depth_from_face's corner depths from the
                   refined corners (measured 9.3e-6 median, 1.0e-4 max; from
                   OpenCV's corners 7.2e-3 median, 1.6e-2 max).
"""

from __future__ import annotations

import cv2
import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxservo as js
from jaxservo import config, detect, fiducial, synthetic
from jaxservo.fiducial import FiducialConfig, detect_board, detect_markers
from jaxservo.sensor import SensorModel, apply_sensor

SHARP_MEDIAN_TOL = 0.01
SHARP_MAX_TOL = 0.03
OPENCV_FACTOR = 20.0
BLUR_MEDIAN_TOL = 0.1
BLUR_MAX_TOL = 0.05
NOISY_MEDIAN_TOL = 0.1
DEPTH_RTOL = 1e-3

SIDE = 0.02
DICTS = ["DICT_APRILTAG_36h11", "DICT_4X4_50"]
DARK, LIGHT = synthetic.DARK, synthetic.LIGHT
CAM = js.flea3()
K = np.array([[float(CAM.fx), 0, float(CAM.cx)], [0, float(CAM.fy), float(CAM.cy)], [0, 0, 1.0]])


# ----------------------------------------------------------------------------- oracle


def _homography(R, t, p1, p2, p3) -> np.ndarray:
    """Marker plane (s, t) in [0, 1]^2 (s right, t down as printed) -> pixels, for a
    marker with object-frame corners p1 (vertex 1, top-left), p2 (vertex 2,
    bottom-left) and p3 (vertex 3, top-right) at the pose (R, t)."""
    M = np.stack([R @ (p3 - p1), R @ (p2 - p1), R @ p1 + t], axis=1)
    return K @ M


def _render(markers, size=(1280, 1024), ss=8) -> np.ndarray:
    """Grey (H, W) uint8: markers [(bits (n, n), 1 white; homography)] on a LIGHT
    plate, each pixel the mean of ss x ss point samples of the patterns."""
    w, h = size
    img = np.full((h, w), LIGHT)
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    for bits, H in markers:
        n = bits.shape[0]
        c = np.array([[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1.0]]) @ H.T
        c = c[:, :2] / c[:, 2:]
        lo = np.maximum(np.floor(c.min(axis=0)).astype(int) - 1, 0)
        hi = np.minimum(np.ceil(c.max(axis=0)).astype(int) + 2, [w, h])
        Hi = np.linalg.inv(H)
        levels = np.where(bits > 0, LIGHT, DARK)
        xs = (np.arange(lo[0], hi[0])[:, None] + offs[None, :]).reshape(-1)
        for y0 in range(lo[1], hi[1], 32):
            y1 = min(y0 + 32, hi[1])
            ys = (np.arange(y0, y1)[:, None] + offs[None, :]).reshape(-1)
            X, Y = np.meshgrid(xs, ys)
            q = [Hi[r, 0] * X + Hi[r, 1] * Y + Hi[r, 2] for r in range(3)]
            s, tt = q[0] / q[2], q[1] / q[2]
            inside = (s >= 0) & (s < 1) & (tt >= 0) & (tt < 1)
            si = np.clip((s * n).astype(int), 0, n - 1)
            ti = np.clip((tt * n).astype(int), 0, n - 1)
            val = np.where(inside, levels[ti, si], LIGHT)
            blk = val.reshape(y1 - y0, ss, hi[0] - lo[0], ss).mean(axis=(1, 3))
            win = img[y0:y1, lo[0] : hi[0]]
            covered = blk != LIGHT
            win[covered] = blk[covered]
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _pose(i, depth=(0.24, 0.5)):
    """A random pose of a face seen from its front (its +z towards the camera)."""
    R, t = js.sample_face_pose(jax.random.PRNGKey(i), CAM, depth_range=depth, max_tilt=0.61)
    return np.asarray(R) @ np.diag([1.0, -1.0, -1.0]), np.asarray(t)


def _marker(name, mid, R, t, side=SIDE):
    """(bits, homography, true uv (4, 2) label order, camera-frame corners (4, 3))."""
    p = fiducial.marker_points(side)
    p_c = p @ R.T + t
    uv = np.asarray(js.project(CAM, p_c))
    return fiducial.marker_bits(name, mid), _homography(R, t, p[0], p[1], p[2]), uv, p_c


@pytest.fixture(scope="module", params=DICTS)
def views(request):
    """12 single-marker images of one dictionary: (name, [(id, uv, p_c, image)])."""
    name = request.param
    out = []
    for i in range(12):
        mid = 3 + 2 * i
        bits, H, uv, p_c = _marker(name, mid, *_pose(i))
        out.append((mid, uv, p_c, _render([(bits, H)])))
    return name, out


def _errors(views, model: SensorModel | None = None, **cfg_fields):
    """Corner errors (N,) of the refined and of OpenCV's corners, per view."""
    name, vs = views
    model = SensorModel() if model is None else model
    cfg = FiducialConfig(dictionary=name, **cfg_fields)
    ref, cv = [], []
    for i, (mid, uv, _, img) in enumerate(vs):
        dets = detect_markers(apply_sensor(img, model, frame=i), cfg)
        assert [d.id for d in dets] == [mid], (i, [d.id for d in dets])
        d = dets[0]
        assert d.ok, (i, d.reason)
        ref.append(np.linalg.norm(d.uv - uv, axis=1))
        cv.append(np.linalg.norm(d.opencv_uv - uv, axis=1))
    return np.concatenate(ref), np.concatenate(cv)


# ----------------------------------------------------------------------------- the model


def test_marker_corner_model_is_the_squares():
    p = fiducial.marker_points(0.03)
    assert np.allclose(p, np.asarray(js.square(0.03).vertices()))
    face = fiducial.marker_face(0.03)
    assert float(face.a) == float(face.b) == 0.03
    js.Target.of_points(p, face)  # label order: P4 = P2 + P3 - P1
    assert np.cross(p[1] - p[0], p[2] - p[0])[2] > 0  # normal +z, out of the print
    # OpenCV's corners c0 (top-left) .. c3 (bottom-left) of the print, in (s, t)
    # = (right, down) units; vertex 1 = c0, 2 = c3, 3 = c1, 4 = c2.
    c = np.array([[0, 0], [1, 0], [1, 1], [0, 1]])
    st_ = c[list(fiducial.OPENCV_TO_LABEL)]
    assert np.allclose(st_[:, ::-1] - 0.5, p[:, :2] / 0.03)  # x = t - 1/2, y = s - 1/2


@pytest.mark.parametrize("name", DICTS)
def test_marker_image_is_opencvs(name):
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
    n = fiducial.marker_cells(name)
    assert n == d.markerSize + 2
    img = fiducial.marker_image(name, 5, 10 * n)
    assert img.shape == (10 * n, 10 * n) and img.dtype == np.uint8
    assert np.array_equal(img, cv2.aruco.generateImageMarker(d, 5, 10 * n, borderBits=1))
    bits = fiducial.marker_bits(name, 5)
    assert np.array_equal(np.kron(bits, np.ones((10, 10), np.uint8)) * 255, img)
    assert not bits[0].any() and not bits[-1].any() and not bits[:, 0].any() and not bits[:, -1].any()
    padded = fiducial.marker_image(name, 5, 10 * n, quiet_px=7)
    assert padded.shape == (10 * n + 14,) * 2 and (padded[:7] == 255).all()
    # OpenCV reads its own texture back, corners in its order
    corners, ids, _ = cv2.aruco.ArucoDetector(d).detectMarkers(padded)
    assert ids.ravel().tolist() == [5]
    expect = np.array([[0, 0], [1, 0], [1, 1], [0, 1]]) * (10 * n) + 7 - 0.5
    assert np.abs(corners[0][0] - expect).max() < 1.0


def test_oracle_is_the_synthetic_square():
    """An all-black pattern drawn by the oracle is synthetic.square_image of the
    same corners (the label order and the homography agree), seen from the front."""
    for i in range(3):
        bits, H, uv, _ = _marker("DICT_4X4_50", 0, *_pose(i))
        a = _render([(0 * bits, H)]).astype(int)
        b = synthetic.square_image(uv).astype(int)
        assert np.abs(a - b).max() <= 4 and (a != b).sum() <= 2  # samples on an edge
        assert detect.signed_area(uv[[0, 1, 3, 2]]) < 0


# ----------------------------------------------------------------------------- accuracy


def test_refined_corners_on_exact_images(views):
    ref, cv = _errors(views)
    assert np.median(ref) < SHARP_MEDIAN_TOL, np.median(ref)
    assert ref.max() < SHARP_MAX_TOL, ref.max()
    assert np.median(cv) > OPENCV_FACTOR * np.median(ref), (np.median(cv), np.median(ref))


def test_refined_corners_beat_opencvs_subpix(views):
    ref, cv = _errors(views, opencv_refinement="subpix")
    assert np.median(ref) < SHARP_MEDIAN_TOL, np.median(ref)
    assert np.median(cv) > OPENCV_FACTOR * np.median(ref), (np.median(cv), np.median(ref))


@pytest.mark.parametrize("sigma", [1.5, 2.0])
def test_refined_corners_under_blur(views, sigma):
    ref, cv = _errors(views, SensorModel(blur_sigma_px=sigma))
    assert np.median(ref) < BLUR_MEDIAN_TOL, np.median(ref)
    assert ref.max() < BLUR_MAX_TOL, ref.max()
    assert np.median(cv) > OPENCV_FACTOR * np.median(ref), (np.median(cv), np.median(ref))


def test_refined_corners_under_blur_and_noise(views):
    model = SensorModel(blur_sigma_px=1.5, full_well_e=5000.0, read_noise_e=10.0, seed=3)
    ref, _ = _errors(views, model)
    assert np.median(ref) < NOISY_MEDIAN_TOL, np.median(ref)


@pytest.mark.tier2
def test_depth_from_refined_corners(views):
    name, vs = views
    cfg = FiducialConfig(dictionary=name)
    face = fiducial.marker_face(SIDE)
    solve = jax.jit(lambda uv: js.depth_from_face(CAM, uv, face))
    rel, rel_cv = [], []
    for mid, _, p_c, img in vs:
        (d,) = detect_markers(img, cfg)
        for uv, out in ((d.uv, rel), (d.opencv_uv, rel_cv)):
            res = solve(uv)
            assert bool(res.valid), mid
            out.append(np.abs(np.asarray(res.z) / p_c[:, 2] - 1))
    rel, rel_cv = np.concatenate(rel), np.concatenate(rel_cv)
    assert rel.max() < DEPTH_RTOL, rel.max()
    assert np.median(rel_cv) > 100 * np.median(rel), (np.median(rel_cv), np.median(rel))


# ----------------------------------------------------------------------------- several markers


def test_several_markers_in_one_image():
    name = "DICT_APRILTAG_36h11"
    scene, truth = [], {}
    centres = [(320, 256), (960, 256), (320, 768), (960, 768)]
    for k, (u, v) in enumerate(centres):
        R, _ = _pose(40 + k)
        z = 0.3 + 0.05 * k
        t = z * np.linalg.solve(K, np.array([u, v, 1.0]))
        mid = [11, 2, 30, 7][k]
        bits, H, uv, _ = _marker(name, mid, R, t)
        scene.append((bits, H))
        truth[mid] = uv
    img = apply_sensor(_render(scene), SensorModel(blur_sigma_px=1.5))
    dets = detect_markers(img, FiducialConfig(dictionary=name))
    assert [d.id for d in dets] == sorted(truth)  # sorted by ID
    for d in dets:
        assert d.ok, d.reason
        err = np.linalg.norm(d.uv - truth[d.id], axis=1)
        assert err.max() < BLUR_MAX_TOL, (d.id, err)
        assert d.sigma_px == pytest.approx(1.5, rel=0.1)
    # The other dictionary finds none of them.
    assert detect_markers(img, FiducialConfig(dictionary="DICT_4X4_50")) == []


def test_board_points_match_the_layout():
    board = fiducial.grid_board("DICT_APRILTAG_36h11", (3, 2), 0.02, 0.005, first_id=4)
    pts = fiducial.board_points(board)
    assert pts.shape == (24, 3) and np.all(pts[:, 2] == 0)
    assert np.asarray(board.getIds()).ravel().tolist() == list(range(4, 10))
    for m in range(6):
        p = pts[4 * m : 4 * m + 4]
        js.Target.of_points(p, js.square(0.02))  # each marker a face in label order
        assert np.cross(p[1] - p[0], p[2] - p[0])[2] > 0  # normal out of the board
        row, col = divmod(m, 3)  # OpenCV's ids run row by row, left to right
        assert np.allclose(p[0], [0.025 * row, 0.025 * col, 0.0])  # x down, y right
    opencv = np.asarray(board.getObjPoints()).reshape(-1, 3)
    assert np.allclose(np.sort(pts[:, :2], axis=0), np.sort(opencv[:, [1, 0]], axis=0))


def test_board_points_agree_with_opencvs_board_image():
    """OpenCV's own drawing of the board (0.1 mm a pixel, 25 px cells, a 40 px
    white margin): each matched point lies at 40 - 0.5 + 1e4 (y, x) [px] (the
    outer corner of pixel 0 is at -0.5), so board_points' x runs down the image
    and y to the right (measured 7e-5 px max)."""
    board = fiducial.grid_board("DICT_APRILTAG_36h11", (3, 2), 0.02, 0.005)
    img = board.generateImage((700, 450), marginSize=0, borderBits=1)  # (width, height)
    img = cv2.copyMakeBorder(img, 40, 40, 40, 40, cv2.BORDER_CONSTANT, value=255)
    res = detect_board(img, board)
    assert len(res.object_points) == 24
    expect = 40 - 0.5 + 1e4 * res.object_points[:, [1, 0]]
    assert np.abs(res.image_points - expect).max() < 0.01


def test_detect_board_matches_object_and_image_points():
    name = "DICT_APRILTAG_36h11"
    board = fiducial.grid_board(name, (3, 2), 0.02, 0.005)
    pts = fiducial.board_points(board)
    R, _ = _pose(7)
    t = np.array([0.0, 0.0, 0.45])
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    ids = np.asarray(board.getIds()).ravel()
    scene = []
    for m, mid in enumerate(ids):
        p = pts[4 * m : 4 * m + 4] - centre
        scene.append((fiducial.marker_bits(name, int(mid)), _homography(R, t, p[0], p[1], p[2])))
    img = apply_sensor(_render(scene), SensorModel(blur_sigma_px=2.0))
    res = detect_board(img, board, FiducialConfig())
    assert len(res.object_points) == 24 and res.image_points.shape == (24, 2)
    assert res.ids.tolist() == np.repeat(ids, 4).tolist() and res.labels.tolist() == [1, 2, 3, 4] * 6
    assert np.array_equal(res.object_points, pts)
    uv = np.asarray(js.project(CAM, (res.object_points - centre) @ R.T + t))
    err = np.linalg.norm(res.image_points - uv, axis=1)
    assert err.max() < BLUR_MAX_TOL, err.max()
    # A board of another dictionary matches nothing.
    other = fiducial.grid_board("DICT_4X4_50", (3, 2), 0.02, 0.005)
    assert len(detect_board(img, other).object_points) == 0


# ----------------------------------------------------------------------------- failures


def test_failures_give_nan_corners_and_a_reason(views):
    name, vs = views
    mid, _, _, img = vs[0]
    (d,) = detect_markers(img, FiducialConfig(dictionary=name, min_side_px=1000.0))
    assert not d.ok and np.isnan(d.uv).all() and "min_side_px" in d.reason
    assert np.isfinite(d.opencv_uv).all() and d.id == mid
    # A marker whose white surround is cut by the image border: not made up.
    bits, H, uv, _ = _marker(name, 1, np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 0.3]))
    shift = np.array([[1, 0, -uv[:, 0].min() + 3.0], [0, 1, 0], [0, 0, 1]])  # 3 px from the border
    dets = detect_markers(_render([(bits, shift @ H)]), FiducialConfig(dictionary=name))
    assert [d.id for d in dets] == [1]  # OpenCV finds it
    assert not dets[0].ok and np.isnan(dets[0].uv).all() and "partly outside" in dets[0].reason
    # A blur too wide for the stated white margin: refused, not biased.
    blurred = apply_sensor(img, SensorModel(blur_sigma_px=2.0))
    (d,) = detect_markers(blurred, FiducialConfig(dictionary=name, quiet_zone=0.5))
    assert not d.ok and np.isnan(d.uv).all() and "quiet zone" in d.reason
    assert detect_markers(blurred, FiducialConfig(dictionary=name))[0].ok


@pytest.mark.parametrize(
    "image",
    [
        np.zeros((64, 64), np.float32),
        np.zeros((64, 64, 4), np.uint8),
        np.zeros((64, 64, 3, 1), np.uint8),
        np.zeros((4, 64), np.uint8),
    ],
)
def test_bad_images_are_refused(image):
    with pytest.raises(ValueError, match="detect_markers: image must be"):
        detect_markers(image)
    with pytest.raises(ValueError, match="detect_board: image must be"):
        detect_board(image, fiducial.grid_board("DICT_4X4_50", (2, 2), 0.02, 0.004))


_BAD = {
    "dictionary": ["DICT_5X5", "apriltag", ""],
    "border_bits": [0, -1, 5],
    "opencv_refinement": ["SUBPIX", "edges"],
    "min_side_px": [0.0, -10.0, 4.0],
    "min_contrast": [0.0, 255.0, -3.0],
    "band_px": [0.0, 0.5, -1.0],
    "edge_margin": [-0.1, 0.5, 2.0],
    "quiet_zone": [0.0, -0.2, 101.0],
    "max_line_rms_px": [0.0, -1.0],
    "max_corner_shift_px": [0.0, -2.0],
    "gamma": [0.0, 0.1, 9.0],
}


@settings(max_examples=60, deadline=None)
@given(field=st.sampled_from(sorted(_BAD)), data=st.data())
def test_bad_config_fields_name_the_field(field, data):
    extra = [None, [1], float("nan")] + ([] if field == "dictionary" else ["x", True])
    value = data.draw(st.sampled_from(_BAD[field] + extra))
    with pytest.raises(config.ConfigError) as e:
        config.from_dict(FiducialConfig, {field: value}, prefix="fiducial.")
    assert f"fiducial.{field}" in str(e.value)


def test_bad_config_object_is_refused():
    img = np.zeros((32, 32), np.uint8)
    with pytest.raises(config.ConfigError, match="'dictionary'"):
        detect_markers(img, FiducialConfig(dictionary="DICT_9X9_50"))
    with pytest.raises(TypeError, match="FiducialConfig"):
        detect_markers(img, detect.DetectorConfig())


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: fiducial.marker_image("DICT_4X4_50", 0, 0), "pixels must be an integer >= 6"),
        (lambda: fiducial.marker_image("DICT_4X4_50", 0, -60), "pixels"),
        (lambda: fiducial.marker_image("DICT_4X4_50", 0, 60, quiet_px=-1), "quiet_px"),
        (lambda: fiducial.marker_image("DICT_4X4_50", 50, 60), r"id must be an integer in \[0, 50\)"),
        (lambda: fiducial.marker_image("DICT_4X4_50", 0, 60, border_bits=0), "border_bits"),
        (lambda: fiducial.marker_image("DICT_NOPE", 0, 60), "unknown marker dictionary 'DICT_NOPE'"),
        (lambda: fiducial.marker_face(0.0), "side must be a positive length"),
        (lambda: fiducial.marker_face(-0.02), "side must be a positive length"),
        (lambda: fiducial.marker_points(float("nan")), "side must be a positive length"),
        (lambda: fiducial.grid_board("DICT_4X4_50", (3, 2), 0.0, 0.005), "side must be a positive"),
        (lambda: fiducial.grid_board("DICT_4X4_50", (3, 2), 0.02, -1.0), "separation must be a positive"),
        (lambda: fiducial.grid_board("DICT_4X4_50", (0, 2), 0.02, 0.005), r"size\[0\] must be a positive"),
        (lambda: fiducial.grid_board("DICT_4X4_50", (10, 10), 0.02, 0.005), "exceed the dictionary"),
    ],
)
def test_bad_sizes_and_names_are_refused(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_board_must_be_an_opencv_board():
    with pytest.raises(TypeError, match="cv2.aruco.Board"):
        fiducial.board_points(np.zeros((4, 3)))
