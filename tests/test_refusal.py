"""A refused config is refused at once (issue 27): every command checks its
config's fields and its output folder without importing JAX, MuJoCo, OpenCV,
matplotlib, pandas or SciPy, which take seconds. Asserted on the modules a fresh
interpreter has loaded after the refusals, not on a time."""

from __future__ import annotations

import ast
import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import yaml
from hypothesis import HealthCheck, given, settings

import jaxservo
from jaxservo import config as cfgmod
from tests.test_fail_safe import SHIPPED, _command, _tree, corruptions

ROOT = Path(__file__).resolve().parents[1]
#: The modules no refusal may import.
HEAVY = ("jax", "jaxlib", "mujoco", "cv2", "matplotlib", "pandas", "scipy")
#: Generated corruptions (those that must be refused) per run.
CORRUPTIONS = 60

#: Calls ``jaxservo.cli.main`` on each argv of the JSON file ``argv[1]`` in this
#: one interpreter and prints, as JSON, each call's status, stdout and stderr
#: and the heavy modules loaded at the end.
_REFUSE_ALL = """
import contextlib, io, json, sys
from jaxservo.cli import main

results = []
for argv in json.loads(open(sys.argv[1]).read()):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as e:
            rc = e.code
    results.append([rc, out.getvalue(), err.getvalue()])
heavy = sorted(m for m in json.loads(sys.argv[2]) if m in sys.modules)
print(json.dumps({"results": results, "heavy": heavy}))
"""


def _refused_cases(tmp: Path) -> list[tuple[list[str], str, str | None]]:
    """(argv, the file the message must name, the field it must name or None)
    for bad configs of every command, bad output folders and bad study folders."""
    cases = []
    drawn = []

    @settings(
        max_examples=CORRUPTIONS,
        deadline=None,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
    )
    @given(corruptions())
    def draw(case):
        if case[3] is not None:  # must be refused by a field check
            drawn.append(case)

    draw()
    # Every shipped config with an unknown field too, so every command is covered.
    for name in SHIPPED:
        data = copy.deepcopy(cfgmod.read_yaml(ROOT / "configs" / name))
        drawn.append((name, {**data, "bogus": 1}, "unknown", "bogus"))
    for i, (name, data, _, field) in enumerate(drawn):
        path = tmp / f"c{i:03d}-{name}"
        path.write_text(yaml.safe_dump(data, sort_keys=False))
        argv = [*_command(name), "--config", str(path), "--out", str(tmp / "out")]
        cases.append((argv, str(path), field))
    # A bad output folder, per command (the built-in config).
    (tmp / "file").write_text("x")
    for name in SHIPPED:
        cases.append(([*_command(name), "--out", str(tmp / "file" / "sub")], "--out", None))
    # A study folder whose config is bad, and a folder that is not a study.
    study = tmp / "study"
    (study / "chunks").mkdir(parents=True)
    (study / "config.yaml").write_text("chunk_size: 0\n")
    cases.append((["merge", str(study)], str(study / "config.yaml"), "chunk_size"))
    cases.append((["merge", str(tmp)], str(tmp), None))
    return cases


def test_refusals_import_no_heavy_module(tmp_path):
    """In one fresh interpreter, started as the command is, every command refuses
    its bad configs (status 2, one line naming the file and the field, nothing
    created or changed) and none of :data:`HEAVY` is imported at the end."""
    cases = _refused_cases(tmp_path)
    assert {a[0] for a, _, _ in cases} == {"run", "depth-tables", "compare-opencv", "study", "tune"} | {
        "vision",
        "calibrate",
        "merge",
    }
    assert {a[1] for a, _, _ in cases if a[0] == "vision"} == {"depth", "servo"}
    argvs = tmp_path / "argv.json"
    argvs.write_text(json.dumps([a for a, _, _ in cases]))
    before = _tree(tmp_path)
    proc = subprocess.run(
        [sys.executable, "-c", _REFUSE_ALL, str(argvs), json.dumps(HEAVY)],
        capture_output=True,
        text=True,
        env=dict(os.environ),
        cwd=tmp_path,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    for (argv, source, field), (rc, stdout, stderr) in zip(cases, got["results"], strict=True):
        lines = stderr.strip().splitlines()
        assert rc == 2, (argv, rc, stderr)
        assert stdout == "" and len(lines) == 1 and lines[0].startswith("jaxservo: error: "), (argv, stderr)
        assert source in lines[0], (argv, lines[0])
        if field is not None:
            assert f"'{field}" in lines[0] or f", {field}" in lines[0], (argv, field, lines[0])
    assert _tree(tmp_path) == before, "a refusal created or changed files"
    assert got["heavy"] == [], f"a refusal imported {got['heavy']}"


def test_import_jaxservo_is_light():
    """``import jaxservo`` and its config modules import no heavy module."""
    code = (
        "import json, sys, jaxservo, jaxservo.config, jaxservo.cli\n"
        "for m in ('scenario', 'study', 'tune', 'vision', 'paper', 'compare', 'calibrate'):\n"
        "    __import__(f'jaxservo.{m}_config')\n"
        "jaxservo.RunConfig, jaxservo.StudyConfig, jaxservo.LEGACY_RULES, jaxservo.load_study\n"
        f"print(json.dumps(sorted(m for m in {HEAVY!r} if m in sys.modules)))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == []


def test_lazy_names_are_the_type_checking_imports():
    """``jaxservo``'s lazy table (``__getattr__``) names the modules its
    ``typing.TYPE_CHECKING`` imports name, and each name is its module's object."""
    tree = ast.parse((ROOT / "jaxservo" / "__init__.py").read_text())
    block = next(n for n in tree.body if isinstance(n, ast.If) and "TYPE_CHECKING" in ast.unparse(n.test))
    imported = {
        (a.asname or a.name): (node.module, a.name)
        for node in block.body
        if isinstance(node, ast.ImportFrom)
        for a in node.names
    }
    lazy = {n: (m, jaxservo._RENAMED.get(n, n)) for m, names in jaxservo._PUBLIC.items() for n in names}
    assert imported == lazy
    assert set(lazy) == set(jaxservo.__all__)
    for name, (module, attr) in lazy.items():
        assert getattr(jaxservo, name) is getattr(__import__(module, fromlist=[attr]), attr), name


def test_dictionary_table_is_opencvs():
    """The marker dictionaries the configs check against (without OpenCV) are the
    installed OpenCV's: names, pattern sizes and marker counts."""
    import cv2

    from jaxservo.fiducial_config import DICTIONARY_SIZES

    names = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
    assert sorted(DICTIONARY_SIZES) == names
    for name in names:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        assert DICTIONARY_SIZES[name] == (d.markerSize, d.bytesList.shape[0]), name
