"""Distorted rendering (issue 18): MuJoCo's pinhole render, wider by a margin and
resampled through the lens (jaxservo.render.distortion_maps / distort_image).

Oracle: the square detector fits straight lines, which a lens bends. So each
distorted render is undistorted by OpenCV (``cv2.undistort`` with the same ``K``
and ``distCoeffs``, an independent implementation of the model's inverse
direction), the square is detected there (straight edges again), and its
vertices are distorted back by OpenCV's formula (``cv2.projectPoints`` of the
rays): they must land on jaxservo's ``project`` with the distorted camera. The
test fails if the renderer's lens, margin, fovy or principal point were wrong
(checked: the pinhole projection, or the lens with k1 10 % off, misses by far
more than the tolerance).

Tolerances (px):
  ZERO_LENS_GREY  grey-level difference between the zero-lens path and the plain
                  render (the map is a whole-sub-pixel shift) at all but a
                  fraction ZERO_LENS_FRACTION of the pixels: the wider frustum
                  rounds differently, and a multisample on an edge flips in a
                  handful of pixels (up to 11 of 1.3 M, by up to 37 levels).
  ZERO_LENS_UV    detected vertices of the two renders (measured: 0.003 px).
  LENS_TOL        detected (undistorted by OpenCV, distorted back) vs projected
                  vertices, half tests/test_vision.py's RENDER_TOL; measured on 9
                  poses: worst 0.10 px, rms 0.02 px, mean (0.002, -0.000) px.
  LENS_BIAS       the mean signed error (a half-pixel or principal-point error
                  of the margin render would show here).
"""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxservo as js
from jaxservo import detect, render
from jaxservo.arm import load_mj_model, make_arm
from jaxservo.camera import project
from jaxservo.distortion import Distortion
from jaxservo.vision import VisionDepthConfig, target_poses

#: The second tier (pyproject.toml): see the README's test commands.
pytestmark = pytest.mark.tier2

ZERO_LENS_GREY = 1
ZERO_LENS_FRACTION = 1e-4
ZERO_LENS_UV = 0.02
LENS_TOL = 0.25
LENS_BIAS = 0.05
#: A barrel lens: the image corners see 28 px beyond the pinhole's (margin 25 px).
LENS = Distortion(k1=-0.25, k2=0.12, p1=8e-4, p2=-5e-4)


@pytest.fixture(scope="module")
def scene():
    m = load_mj_model()
    arm = make_arm(m)
    with render.Renderer(m, lens=LENS, supersample=2) as r:
        yield m, arm, r


def _poses(arm, n_per_range: int):
    cfg = VisionDepthConfig(poses_per_range=n_per_range, centre_fraction=0.8)
    out = []
    for e, rng in enumerate(cfg.depth_ranges):
        R_c_o, t_c_o = target_poses(cfg, arm, jax.random.PRNGKey(100 + e), rng)
        out += list(zip(R_c_o, t_c_o, strict=True))
    return out


def _render(r, arm, R_c_o, t_c_o):
    R_w_o, t_w_o = np.asarray(arm.R_w_o[0]), np.asarray(arm.t_w_o[0])
    R_w_c = R_w_o @ R_c_o.T
    return r.render_at(R_w_c, t_w_o - R_w_c @ t_c_o)


def _detected_distorted(image, K, D):
    """Vertices (4, 2) of the square in a distorted image, by the OpenCV oracle."""
    det = detect.detect_square(cv2.undistort(image, K, D))
    assert det.ok, det.reason
    rays = np.concatenate([(det.uv - K[:2, 2]) / np.diag(K)[:2], np.ones((4, 1))], -1)
    uv, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, D)
    return uv.reshape(4, 2)


def test_mujoco_camera_and_margin():
    m = load_mj_model()
    cam = render.mujoco_camera(m)
    ref = js.flea3()
    np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy], [ref.fx, ref.fy, ref.cx, ref.cy], rtol=1e-9)
    lens_cam = render.mujoco_camera(m, lens=LENS)
    margin = render.lens_margin(lens_cam)
    assert 20 < margin < 40, margin
    with pytest.raises(render.RenderError, match="too small"):
        render.distortion_maps(lens_cam, margin // 2)
    map_x, map_y = render.distortion_maps(lens_cam, margin)
    assert map_x.shape == map_y.shape == (1024, 1280)
    # The image centre maps to the margin render's principal point.
    assert abs(map_x[511:513, 639:641].mean() - (639.5 + margin)) < 1e-3
    assert abs(map_y[511:513, 639:641].mean() - (511.5 + margin)) < 1e-3


def test_zero_lens_reproduces_the_plain_render(scene):
    m, arm, _ = scene
    with render.Renderer(m) as plain, render.Renderer(m, lens=Distortion(0.0, 0.0, 0.0, 0.0)) as zero:
        assert zero.margin_px == 2 and zero.camera.distortion is not None
        for R, t in _poses(arm, 1):
            a, b = _render(plain, arm, R, t), _render(zero, arm, R, t)
            diff = np.abs(a.astype(int) - b.astype(int)).max(axis=-1)
            assert np.mean(diff > ZERO_LENS_GREY) < ZERO_LENS_FRACTION
            da, db = detect.detect_square(a), detect.detect_square(b)
            assert da.ok and db.ok
            assert np.abs(da.uv - db.uv).max() < ZERO_LENS_UV


def test_distorted_corners_match_the_projection(scene):
    m, arm, r = scene
    assert r.margin_px == render.lens_margin(r.camera)
    K = np.asarray(r.camera.K, np.float64)
    D = LENS.to_opencv()
    p_o = np.asarray(js.square(0.02).vertices())
    pinhole = render.mujoco_camera(m)
    k1_off = render.mujoco_camera(m, lens=Distortion(1.1 * LENS.k1, LENS.k2, LENS.p1, LENS.p2))
    errs, wrong_pinhole, wrong_k1 = [], [], []
    for R, t in _poses(arm, 3):
        uv_det = _detected_distorted(_render(r, arm, R, t), K, D)
        p_c = jnp.asarray(p_o @ R.T + t)
        errs.append(uv_det - np.asarray(project(r.camera, p_c)))
        wrong_pinhole.append(uv_det - np.asarray(project(pinhole, p_c)))
        wrong_k1.append(uv_det - np.asarray(project(k1_off, p_c)))
    err = np.asarray(errs)
    assert np.abs(err).max() < LENS_TOL, np.abs(err).max()
    assert np.abs(err.reshape(-1, 2).mean(axis=0)).max() < LENS_BIAS
    # The check has power: the pinhole's projection, or k1 10 % off, misses.
    assert np.abs(np.asarray(wrong_pinhole)).max() > 4 * LENS_TOL
    assert np.abs(np.asarray(wrong_k1)).max() > LENS_TOL


#: Vertex error of the image path through the lens and a real sensor (sigma 1 px
#: blur, photon and read noise, gamma 2.2, JPEG 90) [px]: measured 0.03-0.04 px
#: rms per coordinate, 0.10 px at most, on 30 poses.
REAL_RMS_TOL = 0.1
REAL_MAX_TOL = 0.3


def test_depth_experiment_through_the_lens_and_a_sensor(scene):
    """run_vision_depth with the lens rendered and detected through
    (LensDetector) and a noisy sensor: every square found, vertices on the
    projection through the lens, depths better than the rounding model's; the
    plain detector on the same distorted images is measurably worse."""
    from jaxservo.distortion import LensConfig
    from jaxservo.sensor import SensorModel
    from jaxservo.vision import LensDetector, run_vision_depth

    m, arm, r = scene
    lens = LensConfig(k1=-0.25, k2=0.12, p1=8e-4, p2=-5e-4)
    sensor = SensorModel(exposure=0.9, blur_sigma_px=1.0, full_well_e=5000.0, read_noise_e=10.0, gamma=2.2)
    det_cfg = detect.DetectorConfig(gamma=2.2)
    cfg = VisionDepthConfig(poses_per_range=3, supersample=2, lens=lens, sensor=sensor, detector=det_cfg)
    res = run_vision_depth(cfg, r, arm)
    for ex in res["experiments"]:
        assert ex["detected"] == ex["poses"] == 3, ex["failures"]
        px = ex["pixel_error"]["detection"]
        assert px["rms_per_coordinate_px"] < REAL_RMS_TOL and px["vertex_error_px"]["max"] < REAL_MAX_TOL, px
        assert ex["depth"]["detected"]["depth_error"]["rms"] < ex["depth"]["rounded"]["depth_error"]["rms"]
    # Without undistorting first, the straight-line fit meets bent sides.
    cam = js.Camera(arm.camera.fx, arm.camera.fy, arm.camera.cx, arm.camera.cy, 1280, 1024, lens.distortion())
    linear = detect.DetectorConfig()  # the images below are noise-free and linear
    through, plain = (
        LensDetector(cam, linear),
        LensDetector(js.Camera(cam.fx, cam.fy, cam.cx, cam.cy), linear),
    )
    p_o = np.asarray(js.square(0.02).vertices())
    errs = {"through": [], "plain": []}
    for R_c_o, t_c_o in _poses(arm, 2):
        image = _render(r, arm, R_c_o, t_c_o)  # noise-free: the lens's effect alone
        uv = np.asarray(project(cam, jnp.asarray(p_o @ R_c_o.T + t_c_o)))
        for name, d in (("through", through), ("plain", plain)):
            got = d(image)
            assert got.ok, got.reason
            errs[name].append(np.linalg.norm(got.uv - uv, axis=1))
    e = {k: np.concatenate(v) for k, v in errs.items()}
    print({k: (float(np.median(v)), float(v.max())) for k, v in e.items()})
    assert e["through"].max() < LENS_TOL
    # measured: median 0.008 px through the lens model, 0.055 px without (7x)
    assert np.median(e["plain"]) > 3 * np.median(e["through"])
