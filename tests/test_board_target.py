"""A marker board as the servo target (issue 18): a 2 x 2 AprilTag 36h11 grid
board printed on the target (jaxservo.scene.board_target_model), found by
jaxservo.fiducial.detect_board, all 16 corners servoed with depths from the
planar pose (jaxservo.depth_from_plane).

Oracle: jaxservo.project of the board's points in the target frame
(BoardTargetConfig.points(), OpenCV's GridBoard object points moved to the
board's centre), so a wrong print orientation, a wrong centre or a wrong
corner order misses by millimetres (tens of pixels).

Tolerances (px; the probe camera at 9 poses, 3 at each of the paper's depth
ranges, tilts up to 30 deg):
  BOARD_TOL   largest corner error at supersample 1 (the renderer's 4x
              multisampling alone), as the marker target's MARKER_TOL_SS1.
              Measured: 0.177 px (median 0.018); at supersample 2: 0.049 px
              (median 0.006).
  WRONG_PX    the next marker's corners are 15 mm away: >= 30 px at 0.64 m.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

from jaxservo import config as cfgmod
from jaxservo import render
from jaxservo.arm import make_arm
from jaxservo.camera import project
from jaxservo.scenario import GainConfig, RunConfig
from jaxservo.vision import (
    BoardTargetConfig,
    VisionDepthConfig,
    VisionServoConfig,
    detect_board_target,
    servo_from_images,
    target_model,
    target_poses,
)

#: The second tier (pyproject.toml): see the README's test commands.
pytestmark = pytest.mark.tier2

BOARD_TOL = 0.35
WRONG_PX = 20.0
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def board_scene():
    m = target_model("board")
    arm = make_arm(m)
    with render.Renderer(m) as r:
        yield m, arm, r


def _views(arm, n_per_range=3):
    cfg = VisionDepthConfig(poses_per_range=n_per_range)
    p_o = BoardTargetConfig().points()
    out = []
    for e, rng in enumerate(cfg.depth_ranges):
        R_c_o, t_c_o = target_poses(cfg, arm, jax.random.PRNGKey(10 + e), rng)
        for R, t in zip(R_c_o, t_c_o, strict=True):
            out.append((R, t, np.asarray(project(arm.camera, jnp.asarray(p_o @ R.T + t)))))
    return out


def _render(r, arm, R_c_o, t_c_o):
    R_w_o, t_w_o = np.asarray(arm.R_w_o[0]), np.asarray(arm.t_w_o[0])
    R_w_c = R_w_o @ R_c_o.T
    return r.render_at(R_w_c, t_w_o - R_w_c @ t_c_o)


def test_rendered_board_corners_land_on_the_projected_points(board_scene):
    _, arm, r = board_scene
    errs = []
    for R, t, uv in _views(arm):
        det = detect_board_target(_render(r, arm, R, t))
        assert det.ok, det.reason
        errs.append(np.linalg.norm(det.uv - uv, axis=-1))
        # any other order of the markers misses by far more
        assert np.linalg.norm(np.roll(det.uv, 4, axis=0) - uv, axis=-1).min() > WRONG_PX
    assert np.max(errs) < BOARD_TOL, np.max(errs)


def test_a_hidden_marker_fails_the_detection_and_names_it(board_scene):
    _, arm, r = board_scene
    R, t, uv = _views(arm, 1)[0]
    image = _render(r, arm, R, t).copy()
    quad = uv[[4, 5, 7, 6]]  # marker ID 1, round its border, grown by 10 % (its neighbours are 25 % away)
    quad = quad.mean(axis=0) + 1.1 * (quad - quad.mean(axis=0))
    cv2.fillConvexPoly(image, np.round(quad).astype(np.int32), (240, 240, 240))
    det = detect_board_target(image)
    assert not det.ok and "[1]" in det.reason
    assert det.uv.shape == (16, 2) and np.isnan(det.uv).all()


def test_servo_from_board_images(board_scene):
    """A short arm episode (tests/test_vision.py's, 1 s) on the board's 16
    corners: every frame detected, the depth estimate on the truth, the error shrinking."""
    _, _, r = board_scene
    sc = RunConfig(
        initial_offset=(0.01, -0.01, -0.05),
        initial_rotation_deg=(2.0, -2.0, 15.0),
        gain=GainConfig(2.0, 2.0),
        compare_rules=False,
        rounding=False,
        duration=1.0,
    )
    cfg = VisionServoConfig(scenario=sc, supersample=1, compare_mjx=False, target_kind="board")
    s, h = servo_from_images(cfg, r)
    assert s["detection_failures"] == 0 and h["detected"].all()
    assert h["uv"].shape[1:] == (16, 2) and h["z_est"].shape[1:] == (16,)
    assert s["detection_error_px"]["max_vertex"] < BOARD_TOL
    # detected corners within BOARD_TOL: the planar pose's depths within 0.5 %
    assert np.abs(h["z_est"] / h["z_true"] - 1).max() < 5e-3
    assert s["final_pixel_error_px"] < s["initial_pixel_error_px"] / 3


def test_shipped_board_config():
    cfg = cfgmod.load(VisionServoConfig, ROOT / "configs" / "vision_servo_board.yaml")
    assert cfg == VisionServoConfig(target_kind="board", compare_mjx=False)
    p = cfg.board.points()
    assert p.shape == (16, 3) and np.allclose(p.mean(axis=0), 0.0) and np.all(p[:, 2] == 0.0)
    m = target_model("board", board=BoardTargetConfig(texels_per_cell=2))
    assert m.tex_width[0] == 2 * 20  # 2 markers of 8 cells and 4 cells between


_BAD_BOARD = [
    ({"board": {"columns": 0}}, "board.columns"),
    ({"board": {"rows": 9}}, "board.rows"),
    ({"board": {"columns": 1, "rows": 1}}, "board.rows"),
    ({"board": {"marker_mm": 0.5}}, "board.marker_mm"),
    ({"board": {"separation_mm": 3.0}}, "board.separation_mm"),
    ({"board": {"separation_mm": -1.25}}, "board.separation_mm"),
    ({"board": {"first_id": 585}}, "board.first_id"),
    ({"board": {"texels_per_cell": 0}}, "board.texels_per_cell"),
    ({"board": {"detector": {"dictionary": "DICT_NOPE"}}}, "board.detector.dictionary"),
    ({"target_kind": "board"}, "compare_mjx"),
    ({"board": {"colums": 2}}, "board.colums"),
]


@settings(max_examples=len(_BAD_BOARD), deadline=None, phases=[Phase.explicit, Phase.reuse, Phase.generate])
@given(case=st.sampled_from(_BAD_BOARD), kind=st.sampled_from(["square", "marker", "board"]))
def test_bad_board_config_names_the_field(case, kind):
    data, field = case
    data = {"target_kind": kind, "compare_mjx": kind != "board", **data}
    if field == "compare_mjx":
        data = {**data, "target_kind": "board", "compare_mjx": True}
    with pytest.raises(cfgmod.ConfigError) as e:
        cfgmod.from_dict(VisionServoConfig, data).check()
    assert e.value.field == field


def test_the_depth_job_refuses_the_board():
    with pytest.raises(cfgmod.ConfigError) as e:
        cfgmod.from_dict(VisionDepthConfig, {"target_kind": "board"}).check()
    assert e.value.field == "target_kind"
