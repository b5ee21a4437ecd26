"""Calibration from rendered ChArUco views (issue 18): the board scene, camera
intrinsics (pinhole and a barrel lens) and hand-eye, against the values the
images were rendered with; the ``jaxservo calibrate`` command.

Tolerances (each test also states what it measured, on this file's settings:
16 pinhole views, 20 lens views and 10 arm poses at supersample 1, seed 0):
  BOARD_TOL      detected ChArUco corners vs the projected board corners [px]
                 (the texture and the board frame of jaxservo.scene; measured 0.05).
  FOCAL_TOL      |fx - true|, |fy - true| [px] (0.13 % of 2264; measured <= 0.53).
  CENTRE_TOL     |cx - true|, |cy - true| [px] (measured <= 1.6: with 16-20 views
                 OpenCV's own standard deviation of the principal point is ~0.8 px).
  SIGMAS         every estimated parameter within this many of OpenCV's standard
                 deviations of the truth (the deviations come from the residuals,
                 RMS 0.03-0.05 px; measured <= 2.0).
  K1_TOL, P_TOL  |k1 - true|, |p1 - true|, |p2 - true| (measured 2.6e-3, 1.2e-4);
                 k2 is only held to SIGMAS (its deviation is 0.02).
  RMS_TOL        RMS reprojection error [px] (measured 0.034-0.045).
  HE_T_TOL_MM, HE_R_TOL_DEG  the best hand-eye method vs the MJCF's T_flange_camera
                 (measured 0.058 mm, 0.031 deg); HE_ALL_* for every method
                 (measured <= 0.104 mm, 0.031 deg).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from jaxservo import config as cfgmod
from jaxservo import render, scene
from jaxservo.calibrate import (
    HAND_EYE_METHODS,
    CalibrateConfig,
    HandEyeConfig,
    detect_charuco,
    load_calibration,
    run_calibration,
)
from jaxservo.cli import main
from jaxservo.distortion import LensConfig
from jaxservo.scenario import RunConfig, build_scenario

#: The second tier (pyproject.toml): see the README's test commands.
pytestmark = pytest.mark.tier2

BOARD_TOL = 0.15
FOCAL_TOL = 3.0
CENTRE_TOL = 4.0
SIGMAS = 4.0
K1_TOL = 0.01
P_TOL = 5e-4
RMS_TOL = 0.1
HE_T_TOL_MM = 0.3
HE_R_TOL_DEG = 0.1
HE_ALL_T_TOL_MM = 1.0
HE_ALL_R_TOL_DEG = 0.2
LENS = LensConfig(k1=-0.25, k2=0.12, p1=8e-4, p2=-5e-4)
ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def pinhole():
    return run_calibration(
        CalibrateConfig(lens=LensConfig(), views=16, supersample=1, hand_eye=HandEyeConfig(views=0))
    )


@pytest.fixture(scope="module")
def lens():
    return run_calibration(
        CalibrateConfig(lens=LENS, views=20, supersample=1, hand_eye=HandEyeConfig(views=10))
    )


def test_board_scene_projects_onto_detected_corners():
    board = scene.Board()
    m = scene.board_model(board)
    assert m.camera("eye").id >= 0 and m.camera("probe").id >= 0 and m.site("eye_site").id >= 0
    R_w_b, t_w_b = scene.board_pose(m, board)
    R_new = cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0] @ R_w_b
    scene.set_board_pose(m, board, R_new, t_w_b + [0.01, 0.0, 0.02])
    R_back, t_back = scene.board_pose(m, board)
    np.testing.assert_allclose(R_back, R_new, atol=1e-9)
    np.testing.assert_allclose(t_back, t_w_b + [0.01, 0.0, 0.02], atol=1e-12)
    scene.set_board_pose(m, board, R_w_b, t_w_b)
    c_b = np.array([board.size[0] / 2, board.size[1] / 2, 0.0])
    with render.Renderer(m) as r:
        cam = r.camera
        for roll in (0.0, 0.4, 2.5):
            R_b_c = cv2.Rodrigues(np.array([0.3, -0.2, roll]))[0]
            R_w_c = R_w_b @ R_b_c
            t_w_c = t_w_b + R_w_b @ (c_b - R_b_c @ np.array([0.0, 0.0, 0.4]))
            ids, uv = detect_charuco(r.render_at(R_w_c, t_w_c), board)
            assert len(ids) == (board.squares_x - 1) * (board.squares_y - 1)
            p_c = (board.corners()[ids] @ R_w_b.T + t_w_b - t_w_c) @ R_w_c
            proj = p_c[:, :2] / p_c[:, 2:] * float(cam.fx) + [float(cam.cx), float(cam.cy)]
            assert np.abs(uv - proj).max() < BOARD_TOL


def _check_intrinsics(res: dict) -> None:
    i = res["intrinsics"]
    e = i["error"]
    assert i["rms_px"] < RMS_TOL
    assert abs(e["fx"]) < FOCAL_TOL and abs(e["fy"]) < FOCAL_TOL, e
    assert abs(e["cx"]) < CENTRE_TOL and abs(e["cy"]) < CENTRE_TOL, e
    assert abs(e["k1"]) < K1_TOL and abs(e["p1"]) < P_TOL and abs(e["p2"]) < P_TOL, e
    for n in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"):
        assert abs(e[n + "_sigmas"]) < SIGMAS, (n, e)


def test_intrinsics_of_a_pinhole(pinhole):
    _check_intrinsics(pinhole)
    assert pinhole["intrinsics"]["true"]["dist_coeffs"] == [0.0] * 5
    assert "hand_eye" not in pinhole


def test_intrinsics_with_a_lens(lens):
    _check_intrinsics(lens)
    i = lens["intrinsics"]
    assert i["true"]["dist_coeffs"][:4] == [LENS.k1, LENS.k2, LENS.p1, LENS.p2]
    # the lens is recovered: the pinhole's k1 = 0 is far outside the deviation
    assert abs(LENS.k1) > 50 * i["std"]["k1"]


def test_hand_eye_every_method(lens):
    h = lens["hand_eye"]
    assert h["views_used"] >= 8
    methods = h["methods"]
    assert set(methods) == set(HAND_EYE_METHODS)
    best = min(methods.values(), key=lambda v: v["translation_error_mm"])
    assert best["translation_error_mm"] < HE_T_TOL_MM and best["rotation_error_deg"] < HE_R_TOL_DEG
    for v in methods.values():
        assert v["translation_error_mm"] < HE_ALL_T_TOL_MM and v["rotation_error_deg"] < HE_ALL_R_TOL_DEG
    # the truth is the MJCF's: the eye 6 cm off the flange axis and 3.5 cm out
    np.testing.assert_allclose(h["true"]["t_f_c"], [0.0, 0.06, 0.035], atol=1e-9)
    np.testing.assert_allclose(h["true"]["R_f_c"], np.eye(3), atol=1e-9)


def test_shipped_config_is_the_default():
    assert cfgmod.load(CalibrateConfig, ROOT / "configs" / "calibrate.yaml") == CalibrateConfig()
    assert main(["calibrate", "--config", str(ROOT / "configs/calibrate.yaml"), "--check"]) == 0


def test_calibrate_command(tmp_path, capsys):
    cfg = {
        "views": 8,
        "supersample": 1,
        "lens": {"k1": -0.2, "k2": 0.0, "p1": 0.0, "p2": 0.0},
        "hand_eye": {"views": 5},
    }
    p = tmp_path / "tiny.yaml"
    p.write_text(yaml.safe_dump(cfg))
    out = tmp_path / "out"
    assert main(["calibrate", "--config", str(p), "--out", str(out)]) == 0
    res = yaml.safe_load((out / "calibration.yaml").read_text())
    assert (out / "config.yaml").exists()
    assert cfgmod.from_dict(CalibrateConfig, res["config"]) == cfgmod.load(CalibrateConfig, p)
    i = res["intrinsics"]
    K, K_true = np.asarray(i["K"]), np.asarray(i["true"]["K"])
    np.testing.assert_allclose(K_true[[0, 1, 0, 1], [0, 1, 2, 2]], [2264.150943, 2264.150943, 639.5, 511.5])
    assert np.abs(K - K_true).max() < 3 * CENTRE_TOL  # 8 views: looser
    assert abs(i["dist_coeffs"][0] - (-0.2)) < 3 * K1_TOL
    assert i["true"]["dist_coeffs"][0] == -0.2
    for v in res["hand_eye"]["methods"].values():
        assert v["translation_error_mm"] < 5 * HE_ALL_T_TOL_MM
    assert "calibration:" in capsys.readouterr().out
    # the file as the controller's model
    cam, R_f_c, t_f_c = load_calibration(out / "calibration.yaml", "PARK")
    assert (cam.width, cam.height) == (1280, 1024)
    np.testing.assert_allclose(np.asarray(cam.K), K, rtol=1e-12)
    assert float(cam.distortion.k1) == i["dist_coeffs"][0]
    np.testing.assert_allclose(R_f_c, res["hand_eye"]["methods"]["PARK"]["R_f_c"], rtol=1e-12)
    assert np.abs(t_f_c - [0.0, 0.06, 0.035]).max() < 5e-3
    # ... and as a scenario's: the controller is told the calibrated camera and
    # hand-eye transform; the true camera keeps its lens.
    path = str(out / "calibration.yaml")
    sc = build_scenario(
        RunConfig(lens=LensConfig(k1=-0.2), calibration=path, calibration_method="PARK", compare_rules=False)
    )
    np.testing.assert_allclose(np.asarray(sc.episode.camera_model.K), K, rtol=1e-12)
    assert float(sc.episode.camera_model.distortion.k1) == i["dist_coeffs"][0]
    np.testing.assert_allclose(np.asarray(sc.episode.R_f_c_model), R_f_c, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(sc.episode.t_f_c_model), t_f_c, rtol=1e-12)
    assert float(sc.arm.camera.distortion.k1) == -0.2
    assert not np.allclose(np.asarray(sc.episode.R_f_c_model), np.asarray(sc.arm.R_f_c), rtol=0, atol=1e-9)
    with pytest.raises(cfgmod.ConfigError, match="calibration"):
        cfgmod.from_dict(RunConfig, {"calibration": str(tmp_path / "missing.yaml")})
    garbage = tmp_path / "garbage.yaml"
    garbage.write_text("intrinsics: 3\n")
    with pytest.raises(cfgmod.ConfigError, match="calibration"):
        build_scenario(RunConfig(calibration=str(garbage), compare_rules=False))
    # a bad field: exit 2, one line naming the file and the field
    p.write_text(yaml.safe_dump({**cfg, "hand_eye": {"views": 2}}))
    assert main(["calibrate", "--config", str(p), "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(p) in err and "hand_eye.views" in err
    p.write_text(yaml.safe_dump({**cfg, "board": {"marker_mm": 30.0}}))
    assert main(["calibrate", "--config", str(p), "--out", str(tmp_path / "o3")]) == 2
    assert "board.marker_mm" in capsys.readouterr().err


def test_too_few_views_is_a_clean_failure(tmp_path, capsys):
    """A board too small to detect: exit 1, one error line after the progress, no traceback."""
    cfg = {
        "views": 4,
        "supersample": 1,
        "lens": {"k1": 0.0},
        "board": {"square_mm": 3.0, "marker_mm": 2.4},
        "depth_range": [1.9, 2.0],
    }
    p = tmp_path / "far.yaml"
    p.write_text(yaml.safe_dump(cfg))
    assert main(["calibrate", "--config", str(p), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("jaxservo: error: CalibrationError") and "need 3" in last, err
