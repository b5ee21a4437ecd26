"""A fiducial marker as the target in the MJCF scene (issue 18): the 2 cm square
printed with an AprilTag (jaxservo.scene.marker_target_model), rendered by
MuJoCo and found by jaxservo.fiducial.detect_markers; the vision jobs' target
choice (target_kind, MarkerTargetConfig).

Oracle: jaxservo.project of the model's vertices (jaxservo.square(0.02) in the
target frame of the MJCF). The marker's outer black border is the square geom's
outline, so its refined corners must land there, and in label order (OpenCV's
c0 the model's vertex 1, c3 vertex 2, c1 vertex 3).

Tolerances (px; 12 poses, 4 at each of the paper's three depth ranges, tilts
up to 30 deg, the probe camera, float64 poses as the tests run them):
  MARKER_TOL     largest corner error at supersample 2. Measured: 0.061 px
                 (median 0.0062, bias (+0.0007, +0.0004)).
  MARKER_TOL_SS1 the same at supersample 1 (the renderer's 4x multisampling
                 alone). Measured: 0.262 px (median 0.018), at the far range
                 (0.59-0.64 m, sides ~70 px). The square detector on the shipped
                 model's black square at the same poses gives the same 0.262
                 (median 0.019): the error is the renderer's on the geometric
                 edge, not the texture's; see SAME_AS_SQUARE.
  SAME_AS_SQUARE largest distance between the marker's refined corners and the
                 square detector's corners of the plain square at the same pose
                 (supersample 1). Measured: 0.0019 px (median 0.0003).
  MARKER_BIAS    mean signed error per coordinate.
  LENS_GAIN      through a barrel lens (6 poses, supersample 1), the median
                 corner error with LensDetector's undistortion is this many
                 times smaller than without. Measured: median 0.019 px (max
                 0.262, the far pose of MARKER_TOL_SS1) through the lens model,
                 0.048 px without (2.5x).
  WRONG_PX       any other labelling of the corners (or the print not turned on
                 the geom) misses by more than this (the sides are >= 60 px).
"""

from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxservo as js
from jaxservo import config as cfgmod
from jaxservo import detect, fiducial, render, scene
from jaxservo.arm import load_mj_model, make_arm
from jaxservo.camera import project
from jaxservo.detect import DetectorConfig
from jaxservo.distortion import LensConfig
from jaxservo.scenario import GainConfig, RunConfig, build_scenario
from jaxservo.vision import (
    MarkerTargetConfig,
    VisionDepthConfig,
    VisionServoConfig,
    detect_marker_target,
    run_vision_depth,
    servo_from_images,
    target_detector,
    target_model,
    target_poses,
)

#: The second tier (pyproject.toml): see the README's test commands.
pytestmark = pytest.mark.tier2

MARKER_TOL = 0.1
MARKER_TOL_SS1 = 0.35
SAME_AS_SQUARE = 0.01
MARKER_BIAS = 0.03
LENS_GAIN = 2.0
WRONG_PX = 5.0
DICT = "DICT_APRILTAG_36h11"
ROOT = Path(__file__).resolve().parents[1]
MARKER_ID = 0


@pytest.fixture(scope="module")
def marker_scene():
    m = scene.marker_target_model(DICT, MARKER_ID)
    arm = make_arm(m)
    with render.Renderer(m) as r:
        yield m, arm, r


def _views(arm, n_per_range=4):
    """(R_c_o, t_c_o, projected vertices (4, 2)) of random target poses."""
    cfg = VisionDepthConfig(poses_per_range=n_per_range)
    p_o = np.asarray(js.square(0.02).vertices())
    out = []
    for e, rng in enumerate(cfg.depth_ranges):
        R_c_o, t_c_o = target_poses(cfg, arm, jax.random.PRNGKey(e), rng)
        for R, t in zip(R_c_o, t_c_o, strict=True):
            out.append((R, t, np.asarray(project(arm.camera, jnp.asarray(p_o @ R.T + t)))))
    return out


def _render(r, arm, R_c_o, t_c_o):
    R_w_o, t_w_o = np.asarray(arm.R_w_o[0]), np.asarray(arm.t_w_o[0])
    R_w_c = R_w_o @ R_c_o.T
    return r.render_at(R_w_c, t_w_o - R_w_c @ t_c_o)


def _one_marker(image):
    dets = fiducial.detect_markers(image, fiducial.FiducialConfig(dictionary=DICT))
    assert [d.id for d in dets] == [MARKER_ID]
    assert dets[0].ok, dets[0].reason
    return dets[0]


def test_model_keeps_the_target_and_drops_the_dot():
    ref = load_mj_model()
    m = scene.marker_target_model()
    names = lambda mm: {mm.geom(i).name for i in range(mm.ngeom)}  # noqa: E731
    assert names(ref) - names(m) == {"marker"}
    sq, sq_ref = m.geom("square"), ref.geom("square")
    np.testing.assert_array_equal(sq.size, sq_ref.size)
    np.testing.assert_array_equal(sq.pos, sq_ref.pos)
    np.testing.assert_array_equal(sq.quat, sq_ref.quat)
    np.testing.assert_array_equal(m.site("target").pos, ref.site("target").pos)
    assert m.opt.disableflags == ref.opt.disableflags and m.nq == ref.nq
    tex = scene.marker_texture(DICT, MARKER_ID)
    assert tex.shape == (16 * 8, 16 * 8) and m.ntex == 1
    # the texture is the print turned a quarter turn: texture[r, c] = print[c, P - 1 - r]
    printed = fiducial.marker_image(DICT, MARKER_ID, 128)
    assert tex[0, 40] == printed[40, 127] and np.array_equal(tex, np.rot90(printed))
    with pytest.raises(ValueError, match="texels_per_cell"):
        scene.marker_texture(DICT, MARKER_ID, texels_per_cell=0)


def test_rendered_marker_corners_land_on_the_projected_vertices(marker_scene):
    m, arm, _ = marker_scene
    errs, cv_errs = [], []
    with render.Renderer(m, supersample=2) as r:
        for R, t, uv in _views(arm):
            d = _one_marker(_render(r, arm, R, t))
            errs.append(d.uv - uv)
            cv_errs.append(d.opencv_uv - uv)
    err = np.asarray(errs)
    vertex = np.linalg.norm(err, axis=-1)
    assert vertex.max() < MARKER_TOL, vertex.max()
    assert np.abs(err.reshape(-1, 2).mean(axis=0)).max() < MARKER_BIAS
    # the refinement is what makes it (OpenCV's contour corners: ~0.6 px median)
    assert np.median(vertex) < np.median(np.linalg.norm(np.asarray(cv_errs), axis=-1)) / 20


def test_marker_corners_are_the_squares_corners(marker_scene):
    """At supersample 1 the marker's corners are the plain square's, detected by
    jaxservo.detect_square on the shipped model at the same poses."""
    m, arm, r = marker_scene
    ref = load_mj_model()
    errs, diffs = [], []
    with render.Renderer(ref) as r0:
        for R, t, uv in _views(arm):
            d = _one_marker(_render(r, arm, R, t))
            sq = detect.detect_square(_render(r0, arm, R, t))
            assert sq.ok, sq.reason
            errs.append(d.uv - uv)
            diffs.append(np.linalg.norm(d.uv - sq.uv, axis=-1).max())
    err = np.asarray(errs)
    assert np.linalg.norm(err, axis=-1).max() < MARKER_TOL_SS1
    assert np.abs(err.reshape(-1, 2).mean(axis=0)).max() < MARKER_BIAS
    assert max(diffs) < SAME_AS_SQUARE, max(diffs)


def test_label_order_is_pinned(marker_scene, monkeypatch):
    """OpenCV's c0 is vertex 1, c3 vertex 2, c1 vertex 3: every other labelling of
    the same corners misses, and so does the print not turned on the geom."""
    m, arm, r = marker_scene
    views = _views(arm, 1)
    for R, t, uv in views:
        d = _one_marker(_render(r, arm, R, t))
        cyc = np.empty((4, 2))
        cyc[list(fiducial.OPENCV_TO_LABEL)] = d.uv  # back to c0-c3
        for perm in itertools.permutations(range(4)):
            miss = np.linalg.norm(cyc[list(perm)] - uv, axis=-1).max()
            if perm == fiducial.OPENCV_TO_LABEL:
                assert miss < MARKER_TOL_SS1
            else:
                assert miss > WRONG_PX, perm
    # the print as OpenCV draws it, not turned: vertex 1 is elsewhere
    monkeypatch.setattr(
        scene,
        "marker_texture",
        lambda name, marker_id, *, border_bits=1, texels_per_cell=16: fiducial.marker_image(
            name, marker_id, texels_per_cell * fiducial.marker_cells(name, border_bits), border_bits
        ),
    )
    unturned = scene.marker_target_model(DICT, MARKER_ID)
    with render.Renderer(unturned) as r2:
        for R, t, uv in views:
            d = _one_marker(_render(r2, arm, R, t))
            assert np.linalg.norm(d.uv - uv, axis=-1).max() > WRONG_PX


def test_marker_target_detection_as_a_detection(marker_scene):
    m, arm, r = marker_scene
    R, t, uv = _views(arm, 1)[0]
    image = _render(r, arm, R, t)
    det = detect_marker_target(image, MarkerTargetConfig(id=MARKER_ID))
    assert det.ok and det.reason == "" and det.label_source == "marker"
    assert det.uv.shape == (4, 2) and np.linalg.norm(det.uv - uv, axis=-1).max() < MARKER_TOL_SS1
    for img, cfg, why in (
        (image, MarkerTargetConfig(id=7), "marker 7 of DICT_APRILTAG_36h11 not found"),
        (np.full_like(image, 200), MarkerTargetConfig(), "not found"),
        (image, MarkerTargetConfig(detector=fiducial.FiducialConfig(min_side_px=5000)), "min_side_px"),
    ):
        det = detect_marker_target(img, cfg)
        assert not det.ok and why in det.reason and det.uv.shape == (4, 2) and np.isnan(det.uv).all()
    # the eye-in-hand camera at the desired pose sees the marker where the scenario projects it
    sc = build_scenario(RunConfig(rounding=False))
    det = detect_marker_target(r.render(np.asarray(sc.q_star)))
    assert det.ok, det.reason
    np.testing.assert_allclose(det.uv, np.asarray(sc.episode.uv_star), atol=MARKER_TOL_SS1)


def test_vision_depth_with_the_marker(marker_scene):
    m, arm, r = marker_scene
    cfg = VisionDepthConfig(poses_per_range=3, supersample=1, target_kind="marker")
    res = run_vision_depth(cfg, r, arm)
    for ex in res["experiments"]:
        assert ex["detected"] == ex["poses"] == 3 and not ex["failures"]
        px = ex["pixel_error"]
        assert px["detection"]["vertex_error_px"]["max"] < MARKER_TOL_SS1
        assert px["detection"]["rms_per_coordinate_px"] < px["rounding_model"]["rms_per_coordinate_px"] / 3
        assert ex["depth"]["detected"]["valid_rate"] == 1.0
        assert ex["depth"]["detected"]["depth_error"]["rms"] < ex["depth"]["rounded"]["depth_error"]["rms"]


def test_servo_from_marker_images(marker_scene):
    """A short arm episode (tests/test_vision.py's, 1 s) with the marker in the
    loop: every frame detected, on the projection, the error shrinking."""
    m, arm, r = marker_scene
    sc = RunConfig(
        initial_offset=(0.01, -0.01, -0.05),
        initial_rotation_deg=(2.0, -2.0, 15.0),
        gain=GainConfig(2.0, 2.0),
        compare_rules=False,
        rounding=False,
        duration=1.0,
    )
    cfg = VisionServoConfig(scenario=sc, supersample=1, compare_mjx=False, target_kind="marker")
    s, h = servo_from_images(cfg, r)
    assert s["detection_failures"] == 0 and h["detected"].all()
    assert s["desired_image"]["detected_minus_projection_max_px"] < MARKER_TOL_SS1
    assert s["detection_error_px"]["max_vertex"] < MARKER_TOL_SS1
    assert s["final_pixel_error_px"] < s["initial_pixel_error_px"] / 3


def test_marker_through_a_lens(marker_scene):
    """The marker detector goes through LensDetector's undistortion: on images
    distorted by OpenCV's model (each pixel takes the pinhole render's value at
    ``cv2.undistortPointsIter`` of it), its corners land on jaxservo's
    projection through the lens; without the lens model they are worse."""
    m, arm, r = marker_scene
    lens = LensConfig(k1=-0.25, k2=0.12, p1=8e-4, p2=-5e-4)
    cam = dataclasses.replace(arm.camera, distortion=lens.distortion(jnp.float64))
    K, D = np.asarray(cam.K, np.float64), np.asarray(cam.dist_coeffs, np.float64)
    grid = np.stack(np.meshgrid(np.arange(cam.width), np.arange(cam.height)), -1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    und = cv2.undistortPointsIter(grid.astype(np.float64), K, D, None, K, crit)
    und = und.reshape(cam.height, cam.width, 2).astype(np.float32)
    through = target_detector(cam, "marker", DetectorConfig(), MarkerTargetConfig())
    p_o = np.asarray(js.square(0.02).vertices())
    errs = {"through": [], "plain": []}
    for R, t, _ in _views(arm, 2):
        image = cv2.remap(_render(r, arm, R, t), und[..., 0], und[..., 1], cv2.INTER_LINEAR)
        uv = np.asarray(project(cam, jnp.asarray(p_o @ R.T + t)))
        for name, got in (("through", through(image)), ("plain", detect_marker_target(image))):
            assert got.ok, got.reason
            errs[name].append(np.linalg.norm(got.uv - uv, axis=-1))
    e = {k: np.concatenate(v) for k, v in errs.items()}
    print({k: (float(np.median(v)), float(v.max())) for k, v in e.items()})
    assert e["through"].max() < MARKER_TOL_SS1
    assert np.median(e["plain"]) > LENS_GAIN * np.median(e["through"])


def test_target_model_and_shipped_marker_config():
    cfg = cfgmod.load(VisionServoConfig, ROOT / "configs" / "vision_servo_marker.yaml")
    assert cfg == VisionServoConfig(target_kind="marker")
    m = target_model("marker", MarkerTargetConfig(texels_per_cell=4), joint_limits=True, timestep=0.002)
    ref = load_mj_model(joint_limits=True, timestep=0.002)
    assert m.opt.disableflags == ref.opt.disableflags and m.opt.timestep == 0.002
    assert m.tex_width[0] == 4 * 8
    assert target_model("square").ntex == 0


@pytest.mark.parametrize(
    "cls,data,field",
    [
        (VisionDepthConfig, {"target_kind": "cube"}, "target_kind"),
        (VisionDepthConfig, {"target_kind": "marker", "marker": {"id": 587}}, "marker.id"),
        (VisionDepthConfig, {"marker": {"id": -1}}, "marker.id"),
        (VisionServoConfig, {"marker": {"texels_per_cell": 0}}, "marker.texels_per_cell"),
        (
            VisionServoConfig,
            {"marker": {"detector": {"dictionary": "DICT_NOPE"}}},
            "marker.detector.dictionary",
        ),
        (VisionServoConfig, {"marker": {"idd": 3}}, "marker.idd"),
    ],
)
def test_bad_marker_config_names_the_field(cls, data, field):
    with pytest.raises(cfgmod.ConfigError) as e:
        cfgmod.from_dict(cls, data)
    assert e.value.field == field


def test_vision_command_names_a_bad_marker_field(tmp_path, capsys):
    from jaxservo.cli import main

    p = tmp_path / "bad.yaml"
    p.write_text("target_kind: marker\nmarker: {id: 9999}\n")
    assert main(["vision", "servo", "--config", str(p), "--out", str(tmp_path / "o")]) == 2
    assert "'marker.id'" in capsys.readouterr().err
