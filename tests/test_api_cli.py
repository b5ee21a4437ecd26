"""The public API, the README example, the command line and the study configs."""

import json
import re
from pathlib import Path

import numpy as np
import pytest

import jaxservo
from jaxservo import config as cfgmod
from jaxservo.calibrate import CalibrateConfig
from jaxservo.cli import main
from jaxservo.compare import CompareConfig, compare_with_opencv
from jaxservo.paper import DepthTablesConfig
from jaxservo.scenario import RunConfig
from jaxservo.study import StudyConfig
from jaxservo.tune import TuneConfig
from jaxservo.vision import VisionDepthConfig, VisionServoConfig

ROOT = Path(__file__).resolve().parents[1]


def test_public_api():
    assert len(jaxservo.__all__) == len(set(jaxservo.__all__))
    for name in jaxservo.__all__:
        assert hasattr(jaxservo, name), name
    assert not any(n.startswith("_") for n in jaxservo.__all__)


def test_readme_example_runs():
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks
    ns: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), ns)
    assert bool(ns["res"].valid)
    np.testing.assert_allclose(ns["res"].z, ns["p_c"][:, 2], rtol=0.02)
    assert ns["dz_duv"].shape == (4, 4, 2)


def test_readme_commands_are_those_ci_runs():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    assert "pip install -e '.[test]'" in readme and "pip install -q -e '.[test]'" in ci
    assert ".venv/bin/python -m pytest" in readme and ".venv/bin/python -m pytest" in ci
    # Both tiers: the fast one (the default) and the second (pyproject.toml's tier2 marker).
    assert ".venv/bin/python -m pytest -m tier2" in readme and ".venv/bin/python -m pytest -m tier2\n" in ci
    assert ".venv/bin/pip install -e . && .venv/bin/jaxservo run\n" in readme


@pytest.mark.tier2
def test_depth_tables_command(tmp_path, capsys):
    out = tmp_path / "dt"
    rc = main(["depth-tables", "--config", str(ROOT / "configs/depth_tables_quick.yaml"), "--out", str(out)])
    assert rc == 0
    assert str(out) in capsys.readouterr().out
    res = json.loads((out / "results.json").read_text())
    assert (out / "config.yaml").exists() and (out / "tables.txt").exists()
    assert res["config"]["poses_per_range"] == 512
    t = res["results"]["tables_1_6"]
    for name in ("I", "II", "III"):
        assert max(t[name]["real"]["error"]) < 1e-12  # "zero error" with real pixels
        assert max(t[name]["integer"]["error"]) < 0.02  # below 2 % with integer pixels
    assert min(t["I"]["real"]["newton_from_start"]["z"]) < 0  # paper's Newton from 0.5: wrong root
    for ex in res["results"]["tables_7_8"]["experiments"]:
        assert ex["refine"]["valid_rate"] > 0.99
        pred = ex["rounding_prediction_rms"]
        assert 0.5 * pred < ex["refine"]["depth_error"]["rms"] < 1.3 * pred


@pytest.mark.parametrize(
    "yaml_text,field",
    [
        ("poses_per_range: 0\n", "poses_per_range"),
        ("side: -0.02\n", "side"),
        ("bogus: 1\n", "bogus"),
        ("dtype: float16\n", "dtype"),
        ("depth_ranges: [[0.5, 0.3]]\n", "depth_ranges[0]"),
        ("rounding: 3\n", "rounding"),
    ],
)
def test_bad_config_names_the_field(tmp_path, capsys, yaml_text, field):
    p = tmp_path / "bad.yaml"
    p.write_text(yaml_text)
    with pytest.raises(cfgmod.ConfigError) as e:
        cfgmod.load(DepthTablesConfig, p)
    assert e.value.field == field
    assert main(["depth-tables", "--config", str(p), "--out", str(tmp_path / "o")]) == 2
    assert f"'{field}'" in capsys.readouterr().err


CONFIG_CLASSES = {
    "calibrate": CalibrateConfig,
    "compare": CompareConfig,
    "depth": DepthTablesConfig,
    "run": RunConfig,
    "sensitivity": StudyConfig,
    "sensitivity_sobol": StudyConfig,
    "tune": TuneConfig,
    "tune_per_joint": TuneConfig,
    "vision_depth": VisionDepthConfig,
    "vision_depth_real": VisionDepthConfig,
    "vision_servo": VisionServoConfig,
    "vision_servo_marker": VisionServoConfig,
    "vision_servo_board": VisionServoConfig,
    "vision_servo_real": VisionServoConfig,
}


@pytest.mark.parametrize("name", sorted(p.name for p in (ROOT / "configs").glob("*.yaml")))
def test_shipped_configs_load(name):
    stem = name.removesuffix(".yaml")
    cls = CONFIG_CLASSES.get(stem) or CONFIG_CLASSES[stem.split("_")[0]]
    cfg = cfgmod.load(cls, ROOT / "configs" / name)
    assert cfgmod.from_dict(cls, cfgmod.to_dict(cfg)) == cfg


def test_default_config_files_equal_built_in_defaults():
    assert cfgmod.load(DepthTablesConfig, ROOT / "configs/depth_tables.yaml") == DepthTablesConfig()
    assert cfgmod.load(RunConfig, ROOT / "configs/run.yaml") == RunConfig()
    assert cfgmod.load(TuneConfig, ROOT / "configs/tune.yaml") == TuneConfig()
    assert cfgmod.load(VisionDepthConfig, ROOT / "configs/vision_depth.yaml") == VisionDepthConfig()
    assert cfgmod.load(VisionServoConfig, ROOT / "configs/vision_servo.yaml") == VisionServoConfig()


@pytest.mark.tier2
def test_against_opencv_small():
    """Section 6 of the issue at small size: same poses, jaxservo vs OpenCV."""
    res = compare_with_opencv(CompareConfig(poses=300))["results"]
    exact, rounded = res["exact"], res["rounded"]
    ours, cv = exact["jaxservo P3P triplet (1,2,3)"], exact["cv2.solveP3P P3P (1,2,3)"]
    assert ours["failure_rate"] == 0 and ours["wrong_root_rate"] == 0
    assert ours["worst_error"] <= max(cv["worst_error"], 1e-12)  # equal or better accuracy
    assert exact["jaxservo face refine"]["worst_error"] < 1e-10
    # Rounded pixels: the triplet solvers see the same problems and pick the same roots.
    a, b = rounded["jaxservo P3P triplet (1,2,3)"], rounded["cv2.solveP3P P3P (1,2,3)"]
    assert a["wrong_root_rate"] <= b["wrong_root_rate"]
    np.testing.assert_allclose(a["median_error"], b["median_error"], rtol=1e-6)
    # The four-point refinement beats the three-point solution with rounding.
    assert rounded["jaxservo face refine"]["median_error"] < a["median_error"]


def test_readme_and_docs_links_resolve():
    """Every relative link of the README and docs/ names a file that exists."""
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", page.read_text()):
            if "://" in target:
                continue
            assert (page.parent / target).exists(), f"{page.name}: {target}"
    readme = (ROOT / "README.md").read_text()
    for doc in ("model.md", "conventions.md", "api.md", "scale.md", "extending.md", "visp.md"):
        assert f"(docs/{doc})" in readme


def test_api_reference_is_current():
    """docs/api.md is what docs/build_api.py makes from today's docstrings, and
    every public name has a docstring."""
    import importlib.util
    import inspect

    for name in jaxservo.__all__:
        obj = getattr(jaxservo, name)
        if callable(obj):
            assert len(inspect.getdoc(obj) or "") >= 20, name
    spec = importlib.util.spec_from_file_location("build_api", ROOT / "docs" / "build_api.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--check"]) == 0, "run: python docs/build_api.py"


def test_the_executable_exits_with_its_status_after_the_exit_handlers(tmp_path):
    """``jaxservo`` (cli.console) skips only the interpreter's teardown: the exit
    handlers run, buffered output is written, the status is main's."""
    import subprocess
    import sys

    code = (
        "import atexit, sys\n"
        "from jaxservo.cli import exit_now\n"
        "atexit.register(lambda: print('handler ran'))\n"
        "sys.stdout.write('buffered, no newline')\n"
        "exit_now(3)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 3 and r.stdout == "buffered, no newlinehandler ran\n", r
    bad = tmp_path / "bad.yaml"
    bad.write_text("duration: -1\n")
    r = subprocess.run(
        [sys.executable, "-m", "jaxservo.cli", "run", "--config", str(bad), "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "duration" in r.stderr, r
    assert not (tmp_path / "o").exists()
