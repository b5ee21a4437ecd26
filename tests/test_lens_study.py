"""Lens distortion in the scenario and a calibration error of it as a study
factor (issue 18): the true camera projects through ``scenario.lens``, the
controller undistorts with its own lens, and ``lens_k1_error`` is the error of
that lens's ``k1``.

Oracles: the camera model's own projection (the desired image of a distorted
camera equals ``project`` through the lens), and closed-form facts: a
controller told the true lens estimates the depths as well as the pinhole
does (to DEPTH_SAME), one told a wrong ``k1`` estimates them worse.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from jaxservo import config as cfgmod
from jaxservo.camera import project
from jaxservo.distortion import LensConfig
from jaxservo.scenario import RunConfig, build_scenario
from jaxservo.study import CONDITION_COLUMNS, StudyConfig, condition_arrays, condition_fields
from jaxservo.study_runner import run_study
from jaxservo.transforms import world_to_camera

#: The second tier (pyproject.toml): see the README's test commands.
pytestmark = pytest.mark.tier2

#: Relative depth error (rms over the episode) a controller told the true lens
#: may add over the pinhole's on the same poses.
DEPTH_SAME = 1e-6
#: A barrel lens like a 6 mm lens on the FLEA3 sensor would have.
LENS = LensConfig(k1=-0.3, k2=0.12, p1=0.001, p2=-0.0005)


def _scenario(**kw) -> RunConfig:
    return RunConfig(duration=2.0, compare_rules=False, **kw)


def test_the_scenario_projects_through_its_lens():
    sc = build_scenario(_scenario(lens=LENS, rounding=False))
    cam = sc.arm.camera
    assert cam.distortion is not None and float(cam.distortion.k1) == LENS.k1
    pinhole = dataclasses.replace(cam, distortion=None)
    # The desired image is the lens's projection of the vertices at the desired pose.
    p_c = world_to_camera(sc.T_w_c_star, sc.target_points_w)
    np.testing.assert_allclose(np.asarray(sc.episode.uv_star), np.asarray(project(cam, p_c)), atol=1e-9)
    # Near the image centre the lens moves the vertices by about |k1| r^3 f = 0.07 px
    # (r = 0.047 at the corners): small, but not zero.
    assert np.abs(np.asarray(project(pinhole, p_c)) - np.asarray(sc.episode.uv_star)).max() > 0.03


def test_a_bad_lens_field_is_named():
    with pytest.raises(cfgmod.ConfigError, match=r"scenario\.lens\.k2"):
        cfgmod.from_dict(StudyConfig, {"scenario": {"lens": {"k2": 50.0}}})
    with pytest.raises(cfgmod.ConfigError, match="lens_k1_error"):
        cfgmod.from_dict(StudyConfig, {"lens_k1_error": [2.0]})


def test_the_factor_sets_the_controllers_lens():
    cfg = StudyConfig(scenario=_scenario(), lens_k1_error=(0.0, 0.25))
    assert "lens_k1_error" in CONDITION_COLUMNS
    base = cfg.base_scenario()
    assert base.lens == LensConfig()  # an ideal lens, so the model can carry one
    sc = build_scenario(base)
    conds = condition_arrays(cfg, np.float64)
    for c, err in enumerate((0.0, 0.25)):
        model = condition_fields(sc, conds, jnp.asarray(c))["camera_model"]
        assert float(model.distortion.k1) == err and float(model.distortion.k2) == 0.0
    # Without the factor, the scenario (and every program) stays the pinhole's.
    assert StudyConfig(scenario=_scenario()).base_scenario().lens is None


@pytest.fixture(scope="module")
def lens_study(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("lens")
    common = dict(episodes_per_condition=6, chunk_size=12, rounding=(False,))
    cfg = StudyConfig(name="lens", scenario=_scenario(lens=LENS), lens_k1_error=(0.0, 0.2), **common)
    run_study(cfg, tmp / "lens", progress=False)
    pin = StudyConfig(name="pinhole", scenario=_scenario(), **common)
    run_study(pin, tmp / "pin", progress=False)
    return pd.read_parquet(tmp / "lens" / "episodes.parquet"), pd.read_parquet(
        tmp / "pin" / "episodes.parquet"
    )


def test_a_lens_error_degrades_the_depths(lens_study):
    lens, pin = lens_study
    assert lens["start_ok"].all() and pin["start_ok"].all()
    right = lens[lens["lens_k1_error"] == 0.0].sort_values("pose")
    wrong = lens[lens["lens_k1_error"] == 0.2].sort_values("pose")
    pin = pin.sort_values("pose")
    assert len(right) == len(wrong) == len(pin) == 6
    # Told the true lens, the controller's depths are as good as the pinhole's.
    assert (right["depth_error_rms"].to_numpy() < pin["depth_error_rms"].to_numpy() + DEPTH_SAME).all()
    # Told k1 0.2 too high, it undistorts wrongly and its depths are worse on every pose.
    assert (wrong["depth_error_rms"].to_numpy() > right["depth_error_rms"].to_numpy() + 10 * DEPTH_SAME).all()
