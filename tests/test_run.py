"""``jaxservo run``, the main job: the paper's arm experiment converges and
writes its figures, summary and resolved config; bad configs name their field."""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from jaxservo import config as cfgmod
from jaxservo.cli import main
from jaxservo.scenario import RunConfig, build_scenario, solve_ik_compiled

ROOT = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"


def test_jaxservo_run_converges_and_writes_its_outputs(tmp_path, capsys):
    out = tmp_path / "run"
    solve_ik_compiled.clear_cache()
    assert main(["run", "--out", str(out)]) == 0  # the built-in paper scenario
    # Both poses' inverse kinematics (built twice: the check, then the run) ran one program.
    assert solve_ik_compiled._cache_size() == 1
    printed = capsys.readouterr().out
    assert str(out) in printed and "settled: True" in printed
    res = json.loads((out / "summary.json").read_text())
    s = res["summary"]
    assert s["settled"] and s["final_pixel_error_px"] <= 1.0 < s["initial_pixel_error_px"]
    assert 5.0 < s["settling_time_s"] < 20.0
    assert not any(s["flags"].values())
    assert s["depth_error"]["relative_rms"] < 0.02  # integer pixels: below the paper's 2 %
    assert all(0 < f <= 1 for f in s["peak_torque_fraction_of_limit"])
    assert all(r["settled"] for r in s["rules"].values())  # every depth rule converges here
    # The end-effector comes to rest: the last second's speeds are zero.
    with np.load(out / "trajectory.npz") as traj:
        assert np.abs(traj["v_ee"][-30:]).max() < 1e-6
        assert np.abs(traj["uv"][-1] - np.asarray(s["scenario"]["uv_star_px"])).max() <= 1.0
    for name in (
        "fig6_image_trajectories.png",
        "fig7_end_effector_trajectory.png",
        "fig8_translational_velocity.png",
        "fig9_angular_velocity.png",
        "errors.png",
    ):
        data = (out / name).read_bytes()
        assert data.startswith(PNG) and len(data) > 10_000, name
    saved = cfgmod.from_dict(RunConfig, yaml.safe_load((out / "config.yaml").read_text()))
    assert saved == RunConfig() and res["config"] == cfgmod.to_dict(RunConfig())


@pytest.mark.parametrize(
    "yaml_text,field",
    [
        ("latency_frames: 2\n", "latency_frames"),
        ("kp: [1, 2, 3]\n", "kp"),
        ("ki: [1, 1, 1, 1, -1, 1]\n", "ki[4]"),
        ("depth_rule: median\n", "depth_rule"),
        ("interaction: median\n", "interaction"),
        ("depth_source: guess\n", "depth_source"),
        ("camera_rate: 900\n", "camera_rate"),
        ("gain: {l0: 0.1, linf: 0.5}\n", "gain.l0"),
        ("target: sphere\n", "target"),
        ("wobble: 1\n", "wobble"),
        ("desired_depth: 0.95\n", "desired_depth"),  # out of the arm's reach
        ("initial_offset: [0.2, 0.0, -0.1]\n", "initial_offset"),  # square out of view
    ],
)
def test_bad_run_config_names_the_field(tmp_path, capsys, yaml_text, field):
    p = tmp_path / "bad.yaml"
    p.write_text(yaml_text)
    with pytest.raises(cfgmod.ConfigError) as e:
        build_scenario(cfgmod.load(RunConfig, p))
    assert field in e.value.field.split(", ")  # a pose is named by the fields that define it
    assert main(["run", "--config", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert f"'{e.value.field}'" in err and str(p) in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("rule", ["true", "current", "desired", "paper", "mean", "constant"])
def test_legacy_depth_rule_maps_to_its_pair(tmp_path, rule):
    """``depth_rule:`` (deprecated for one release) loads as its ``(interaction,
    depth_source)`` pair with a FutureWarning naming both, and resolves to the
    same config as the pair written out (so the saved config has the pair)."""
    from jaxservo.ibvs import LEGACY_RULES

    form, source = LEGACY_RULES[rule]
    p = tmp_path / "old.yaml"
    p.write_text(f'depth_rule: "{rule}"\n')
    with pytest.warns(FutureWarning, match=f"interaction: {form}.*depth_source: {source}"):
        old = cfgmod.load(RunConfig, p)
    assert old == RunConfig(interaction=form, depth_source=source) and old.depth_rule is None
