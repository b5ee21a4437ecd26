"""Fail-safe entry points, as properties: every shipped config under generated
corruptions, through the command line; small valid configs of each job; output
folders; Ctrl-C.

The contract (README, "Bad input"): a bad config exits with status 2 and one
line on stderr naming the file and the field, prints no traceback and creates
nothing. The corruptions run with ``--check`` (the validation a run does before
it writes anything, then stop) and, when rejected, again without it, which must
fail the same way.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import io as stdio
import json
import math
import os
import signal
import stat
import subprocess
import sys
import tempfile
from pathlib import Path
from unittest import mock

import hypothesis.strategies as st
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, assume, given, note, settings

from jaxservo import config as cfgmod
from jaxservo import io
from jaxservo.cli import main
from tests.test_api_cli import CONFIG_CLASSES

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted(p.name for p in (ROOT / "configs").glob("*.yaml"))
#: Generated corruptions per test run (spread over the shipped configs).
CORRUPTIONS = 400


def _command(name: str) -> list[str]:
    stem = name.removesuffix(".yaml")
    if stem.startswith("vision_"):
        return ["vision", stem.removeprefix("vision_").split("_")[0]]  # vision_servo_real: servo
    return {
        "calibrate": ["calibrate"],
        "compare_opencv": ["compare-opencv"],
        "sensitivity": ["study"],
        "sensitivity_sobol": ["study"],
        "tune": ["tune"],
        "tune_per_joint": ["tune"],
    }.get(stem, ["depth-tables"] if stem.startswith("depth_tables") else ["run"])


def _config_class(name: str):
    stem = name.removesuffix(".yaml")
    return CONFIG_CLASSES.get(stem) or CONFIG_CLASSES[stem.split("_")[0]]


def _field_names(cls, acc: set | None = None) -> set[str]:
    """Every field name of ``cls`` and of the config dataclasses it nests."""
    import typing

    acc = set() if acc is None else acc
    for f in dataclasses.fields(cls):
        acc.add(f.name)
        tp = typing.get_type_hints(cls)[f.name]
        for t in (tp, *typing.get_args(tp)):
            if dataclasses.is_dataclass(t) and t is not cls:
                _field_names(t, acc)
    return acc


ALL_FIELDS = set().union(*(_field_names(c) for c in CONFIG_CLASSES.values()))


def _cli(argv: list[str]) -> tuple[int, str, str]:
    """``main(argv)`` in this process with stdout and stderr captured; JAX's global
    configuration is left alone (``configure_jax`` would switch precision)."""
    out, err = stdio.StringIO(), stdio.StringIO()
    with (
        mock.patch("jaxservo.runtime.configure_jax", lambda *a, **k: None),
        contextlib.redirect_stdout(out),
        contextlib.redirect_stderr(err),
    ):
        try:
            rc = main(argv)
        except SystemExit as e:  # argparse
            rc = e.code
    return rc, out.getvalue(), err.getvalue()


def _tree(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*")}


# --------------------------------------------------------------------------- corruptions


def _paths(data, prefix=()):
    """Every (path, value) of a parsed config; a path is a tuple of keys and indices."""
    yield prefix, data
    if isinstance(data, dict):
        for k, v in data.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(data, list):
        for i, v in enumerate(data):
            yield from _paths(v, (*prefix, i))


def _label(path) -> str:
    """A path as the error messages write it: ``scenario.gain.l0``, ``kp[2]``."""
    s = ""
    for p in path:
        s += f"[{p}]" if isinstance(p, int) else (("." if s else "") + p)
    return s


def _get(data, path):
    for p in path:
        data = data[p]
    return data


def _swaps(value) -> list:
    """Values of another type than ``value`` that no field of its type accepts."""
    if isinstance(value, bool):
        return ["abc", 3, [True], {"a": 1}]
    if isinstance(value, int | float):
        return ["abc", [1, 2], {"a": 1}, True]
    if isinstance(value, str):
        return [3, 2.5, [1], {"a": 1}, True]
    if value is None:
        return ["abc", [1], {"a": 1}, True]
    if isinstance(value, list):
        return ["abc", 3.5, {"a": 1}, True]
    return ["abc", 3, [1, 2], True]  # a mapping


@pytest.mark.tier2
@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_config_passes_its_check(name, tmp_path):
    """The uncorrupted files are the baseline of the corruptions: each one is a
    valid config of its command (poses reachable and in view) and nothing is
    written by ``--check``."""
    out = tmp_path / "out"
    rc, stdout, stderr = _cli(
        [*_command(name), "--config", str(ROOT / "configs" / name), "--check", "--out", str(out)]
    )
    assert rc == 0, stderr
    assert "valid" in stdout and not out.exists()


@st.composite
def corruptions(draw):
    """(file name, corrupted data, kind, path label the message must name or None
    where the result may be valid)."""
    name = draw(st.sampled_from(SHIPPED))
    data = cfgmod.read_yaml(ROOT / "configs" / name)
    data = copy.deepcopy(data)
    paths = [p for p, _ in _paths(data) if p]
    numbers = [
        p for p in paths if isinstance(_get(data, p), int | float) and not isinstance(_get(data, p), bool)
    ]
    keyed = [p for p in paths if isinstance(p[-1], str)]
    mappings = [()] + [p for p in paths if isinstance(_get(data, p), dict)]
    kind = draw(
        st.sampled_from(["swap", "nonfinite", "negative", "zero", "unknown", "misspelled", "delete", "nest"])
    )
    if kind in ("nonfinite", "negative", "zero") and not numbers:
        kind = "swap"
    if kind == "swap":
        path = draw(st.sampled_from(paths))
        new = draw(st.sampled_from(_swaps(_get(data, path))))
        _get(data, path[:-1])[path[-1]] = new
        return name, data, kind, _label(path)
    if kind in ("nonfinite", "negative", "zero"):
        path = draw(st.sampled_from(numbers))
        old = _get(data, path)
        new = {
            "nonfinite": draw(st.sampled_from([math.inf, -math.inf, math.nan])),
            "negative": -old if old else -1,
            "zero": 0,
        }[kind]
        _get(data, path[:-1])[path[-1]] = new
        return name, data, kind, _label(path) if kind == "nonfinite" else None
    if kind == "unknown":
        where = draw(st.sampled_from(mappings))
        key = draw(st.sampled_from(["bogus", "extra_field", "Seed", "gain_l0", "z"]))
        assume(key not in _get(data, where))
        _get(data, where)[key] = draw(st.sampled_from([1, "x", [1], None]))
        return name, data, kind, _label((*where, key))
    if kind == "misspelled":
        path = draw(st.sampled_from(keyed))
        key = path[-1]
        i = draw(st.integers(0, len(key) - 1))
        new = draw(
            st.sampled_from(
                [key[:i] + key[i + 1 :], key[:i] + key[i] + key[i:], key[:i] + "_" + key[i:], key.upper()]
            )
        )
        parent = _get(data, path[:-1])
        assume(new and new not in ALL_FIELDS and new not in parent)
        parent[new] = parent.pop(key)
        return name, data, kind, _label((*path[:-1], new))
    if kind == "delete":
        path = draw(st.sampled_from(keyed))
        del _get(data, path[:-1])[path[-1]]
        return name, data, kind, None
    # "nest": wrap a value in a mapping of its own name, or move a nested field up.
    path = draw(st.sampled_from(keyed))
    parent = _get(data, path[:-1])
    if len(path) >= 2 and isinstance(path[-2], str) and draw(st.booleans()):
        grand = _get(data, path[:-2])
        key = path[-1]
        collides = key in grand
        grand[key] = parent.pop(key)
        return name, data, "nest-up", None if collides else _label((*path[:-2], key))
    parent[path[-1]] = {path[-1]: parent[path[-1]]}
    return name, data, "nest-wrap", _label(path)


_TALLY: dict[str, int] = {"generated": 0, "rejected": 0, "accepted": 0, "must_reject": 0}


@pytest.mark.tier2
@settings(
    max_examples=CORRUPTIONS,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
    database=None,
)
@given(corruptions())
def test_corrupted_shipped_configs_fail_safe(case):
    name, data, kind, field = case
    note(f"{name} {kind} {field}: {data}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        path = tmp / name
        path.write_text(yaml.safe_dump(data, sort_keys=False))
        out = tmp / "out"
        before = _tree(tmp)
        cmd = _command(name)
        rc, stdout, stderr = _cli([*cmd, "--config", str(path), "--out", str(out), "--check"])
        _TALLY["generated"] += 1
        _TALLY[kind] = _TALLY.get(kind, 0) + 1
        _TALLY["must_reject"] += field is not None
        assert "Traceback" not in stderr + stdout
        assert _tree(tmp) == before, "a checked config created or changed files"
        if rc == 0:
            assert field is None, f"{kind} of {field} in {name} was accepted"
            assert stderr == "" and "a valid" in stdout
            _TALLY["accepted"] += 1
            return
        assert rc == 2, (rc, stderr)
        _TALLY["rejected"] += 1
        lines = stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("jaxservo: error: "), stderr
        assert str(path) in lines[0] and stdout == ""
        if field is not None:
            assert f"'{field}" in lines[0] or f", {field}" in lines[0], (field, lines[0])
        # The run itself validates the same way before writing anything.
        rc2, stdout2, stderr2 = _cli([*cmd, "--config", str(path), "--out", str(out)])
        assert (rc2, stdout2, stderr2) == (rc, stdout, stderr)
        assert _tree(tmp) == before


@pytest.mark.tier2
def test_corruption_tally():
    """Runs after the property (file order): what it tried, for the record."""
    if _TALLY["generated"]:
        print(f"\ncorrupted configs: {_TALLY}")
        assert _TALLY["rejected"] >= _TALLY["must_reject"]


@pytest.mark.parametrize(
    "text,expect",
    [
        ("", "an empty file"),
        ("# only a comment\n", "an empty file"),
        ("duration: [1,\n", "valid YAML"),
        ("duration: 5\nduration: 6\n", "'duration' twice"),
        ("- 1\n- 2\n", "a mapping"),
        ("physics_dt: 1e-3\nduration: 1e+1\nnoise_px: 5E-1\n", None),  # YAML 1.2 floats
        ("physics_dt: '1e-3'\n", None),  # a number Python's float() reads
        ("seed: 4294967296\n", "'seed'"),
        ("seed: -1\n", "'seed'"),
        ("duration: .inf\n", "'duration'"),
        ("noise_px: .nan\n", "'noise_px'"),
        ("desired_tilt_deg: [.nan, 0]\n", "'desired_tilt_deg[0]'"),
        ("desired_depth: 0.95\n", "'desired_depth, desired_tilt_deg, desired_roll_deg'"),
        ("initial_offset: [0.2, 0.0, -0.1]\n", "'initial_offset, initial_rotation_deg'"),
        ("kp: [1, 2, 3, 4, 5, .inf]\n", "'kp[5]'"),
        ("dtyp: float32\n", "did you mean 'dtype'"),
    ],
)
def test_config_file_errors(tmp_path, text, expect):
    p = tmp_path / "c.yaml"
    p.write_text(text)
    rc, stdout, stderr = _cli(["run", "--config", str(p), "--out", str(tmp_path / "o"), "--check"])
    if expect is None:
        assert rc == 0, stderr
        return
    assert rc == 2 and stdout == "" and len(stderr.strip().splitlines()) == 1, stderr
    assert str(p) in stderr and expect in stderr
    assert not (tmp_path / "o").exists()


def test_unreadable_config_files(tmp_path):
    (tmp_path / "d.yaml").mkdir()
    (tmp_path / "b.yaml").write_bytes(b"duration: \xff\xfe\n")
    for name, expect in (("missing.yaml", "no such file"), ("d.yaml", "a folder"), ("b.yaml", "UTF-8")):
        rc, _, stderr = _cli(["depth-tables", "--config", str(tmp_path / name), "--check"])
        assert rc == 2 and expect in stderr and len(stderr.strip().splitlines()) == 1


def test_numbers_as_yaml_12_reads_them():
    load = cfgmod.parse_yaml
    assert load("a: 1e-3\nb: 1.5e3\nc: -2E+2\nd: .5\n") == {"a": 1e-3, "b": 1500.0, "c": -200.0, "d": 0.5}
    assert load("a: 017\nb: 0o17\nc: 0x1F\nd: 1_000\ne: 1:30\n") == {
        "a": 17,
        "b": 15,
        "c": 31,
        "d": 1000,
        "e": "1:30",
    }


# --------------------------------------------------------------------------- valid configs


@st.composite
def valid_overrides(draw):
    """(command, config class, small valid overrides of its built-in config)."""
    job = draw(st.sampled_from(["run", "depth-tables", "compare-opencv", "study", "tune"]))
    f = lambda lo, hi: draw(st.floats(lo, hi, allow_nan=False))  # noqa: E731
    if job == "run":
        return job, {
            "noise_px": f(0, 1),
            "gain": {"l0": 0.8, "linf": f(0.3, 0.8)},
            "seed": draw(st.integers(0, 2**32 - 1)),
        }
    if job == "depth-tables":
        return job, {
            "poses_per_range": draw(st.integers(1, 64)),
            "max_tilt_deg": f(0, 60),
            "rounding": draw(st.booleans()),
        }
    if job == "compare-opencv":
        return job, {"poses": draw(st.integers(1, 50)), "depth_range": [0.2, f(0.2, 0.8)]}
    if job == "study":
        return job, {"episodes_per_condition": draw(st.integers(1, 8)), "noise_px": [f(0, 2)], "name": "s-1"}
    return job, {"train_episodes": draw(st.integers(1, 4)), "optimizer": {"steps": draw(st.integers(1, 3))}}


@settings(max_examples=40, deadline=None, database=None)
@given(valid_overrides())
def test_small_valid_configs_load(case):
    job, over = case
    cls = {
        "run": "jaxservo.scenario:RunConfig",
        "depth-tables": "jaxservo.paper:DepthTablesConfig",
        "compare-opencv": "jaxservo.compare:CompareConfig",
        "study": "jaxservo.study:StudyConfig",
        "tune": "jaxservo.tune:TuneConfig",
    }[job]
    mod, _, attr = cls.partition(":")
    cls = getattr(__import__(mod, fromlist=[attr]), attr)
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "c.yaml"
        p.write_text(yaml.safe_dump(over))
        cfg = cfgmod.load(cls, p)
        assert cfgmod.from_dict(cls, cfgmod.to_dict(cfg)) == cfg
        rc, stdout, stderr = _cli([job, "--config", str(p), "--out", str(Path(tmp) / "o"), "--check"])
        assert rc == 0 and stderr == "", stderr
        assert not (Path(tmp) / "o").exists()


#: Each job promises these files (job.json is written last).
PROMISED = {
    "depth-tables": ["config.yaml", "job.json", "results.json", "tables.txt"],
    "run": [
        "config.yaml",
        "job.json",
        "summary.json",
        "summary.txt",
        "trajectory.npz",
        "fig6_image_trajectories.png",
        "errors.png",
    ],
}


@pytest.mark.tier2
@settings(max_examples=3, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    job=st.sampled_from(["depth-tables", "run"]),
    seed=st.integers(0, 2**32 - 1),
    noise=st.floats(0, 0.5),
)
def test_small_valid_configs_run_to_completion(job, seed, noise):
    """A few drawn configs run to the end and write every promised file, readable
    by others (mode 0644 under the usual umask); the same compiled shapes as the
    other tests (the quick depth tables; the built-in 20 s arm run)."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        p = tmp / "c.yaml"
        if job == "depth-tables":
            over = {
                **yaml.safe_load((ROOT / "configs/depth_tables_quick.yaml").read_text()),
                "noise_px": noise,
            }
        else:
            over = {"noise_px": noise, "compare_rules": True}
        p.write_text(yaml.safe_dump({**over, "seed": seed}))
        out = tmp / "o"
        old = os.umask(0o022)
        try:
            rc, stdout, stderr = _cli([job, "--config", str(p), "--out", str(out)])
        finally:
            os.umask(old)
        assert rc == 0, stderr
        assert "Traceback" not in stderr
        for f in PROMISED[job]:
            assert (out / f).is_file(), f
            assert stat.S_IMODE((out / f).stat().st_mode) == 0o644, f
        assert io.read_job(out)["state"] == "complete"
        assert not list(out.rglob("*.tmp"))
        summary = json.loads(
            (out / ("results.json" if job == "depth-tables" else "summary.json")).read_text()
        )
        assert {"jax", "jaxlib", "mujoco", "mujoco-mjx", "jaxservo"} <= set(summary["versions"])
        assert "date" in summary and summary["devices"]["local"] >= 1
        # A finished folder is not overwritten without --force.
        rc, _, stderr = _cli([job, "--config", str(p), "--out", str(out), "--check"])
        assert rc == 2 and "finished" in stderr


# --------------------------------------------------------------------------- folders


def test_output_folder_errors(tmp_path):
    cfg = str(ROOT / "configs/depth_tables_quick.yaml")
    (tmp_path / "file").write_text("x")
    user = tmp_path / "user"
    user.mkdir()
    (user / "notes.txt").write_text("mine")
    before = _tree(tmp_path)
    for out, expect in (
        (tmp_path / "file", "is a file"),
        (tmp_path / "file" / "sub", "lies under"),
        (user, "did not write"),
        (Path("/proc/jaxservo-test"), "not writable"),
    ):
        rc, stdout, stderr = _cli(["depth-tables", "--config", cfg, "--out", str(out)])
        assert rc == 2 and expect in stderr and len(stderr.strip().splitlines()) == 1, stderr
        assert stdout == ""
    assert _tree(tmp_path) == before
    assert (user / "notes.txt").read_text() == "mine"
    assert _cli(["depth-tables", "--config", cfg, "--out", str(user), "--check", "--force"])[0] == 0


def test_study_name_cannot_leave_the_results_folder(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text("name: ../../x\n")
    rc, _, stderr = _cli(["study", "--config", str(p), "--check"])
    assert rc == 2 and "'name'" in stderr
    rc, _, stderr = _cli(["tune", str(p), "--check"])  # the positional form too
    assert rc == 2 and "'name'" in stderr


def test_merge_of_a_folder_that_is_not_a_study(tmp_path):
    (tmp_path / "x.txt").write_text("x")
    for d in (tmp_path, tmp_path / "missing", tmp_path / "x.txt"):
        rc, _, stderr = _cli(["merge", str(d)])
        assert rc == 2 and len(stderr.strip().splitlines()) == 1 and "study" in stderr, stderr


@pytest.mark.tier2
def test_a_failed_run_leaves_no_folder_and_the_corrected_one_runs(tmp_path):
    """A job that fails before its first result removes its claim, so a
    corrected config is not refused as another job's."""
    out = tmp_path / "a" / "b"

    def boom(*a, **k):
        raise cfgmod.ConfigError("poses_per_range", "something the job found late", 1)

    with mock.patch("jaxservo.paper.run_depth_tables", boom):
        rc, _, stderr = _cli(
            ["depth-tables", "--config", str(ROOT / "configs/depth_tables_quick.yaml"), "--out", str(out)]
        )
    assert rc == 2 and not (tmp_path / "a").exists()
    assert _cli(["depth-tables", "--out", str(out), "--check"])[0] == 0


def test_job_folder_keeps_results_and_says_incomplete(tmp_path):
    out = tmp_path / "o"
    with pytest.raises(RuntimeError), io.job_folder(out, "run", {"a": 1}):
        (out / "summary.txt").write_text("partial")
        raise RuntimeError("late failure")
    assert (out / "summary.txt").exists() and io.read_job(out)["state"] == "running"
    with io.job_folder(out, "run", {"a": 1}):  # an unfinished folder of the same job is redone
        pass
    assert io.read_job(out)["state"] == "complete"
    with pytest.raises(io.FolderError, match="finished"):
        io.check_folder(out, "run")


def test_resumable_folder_removes_partial_files(tmp_path):
    out = tmp_path / "s"
    assert io.claim_folder(out, {"a": 1}, job="study")  # a killed study's folder
    (out / "chunks").mkdir(parents=True)
    (out / "chunks" / "chunk-000001.parquet.abc123.tmp").write_bytes(b"half")
    (out / "chunks" / "chunk-000000.parquet").write_bytes(b"done")
    with io.job_folder(out, "study", {"a": 1}, resumable=True):
        assert not list(out.rglob("*.tmp"))
        assert (out / "chunks" / "chunk-000000.parquet").exists()
    with (
        pytest.raises(io.FolderError, match="another config"),
        io.job_folder(out, "study", {"a": 2}, resumable=True),
    ):
        pass


def test_non_finite_json_is_told_apart():
    assert io.plain_data({"never": math.inf, "nan": math.nan, "x": np.float64(-np.inf)}) == {
        "never": "inf",
        "nan": None,
        "x": "-inf",
    }


# --------------------------------------------------------------------------- Ctrl-C


@pytest.mark.tier2
def test_ctrl_c_in_process(tmp_path):
    out = tmp_path / "o"

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    with mock.patch("jaxservo.paper.run_depth_tables", interrupted):
        rc, _, stderr = _cli(
            ["depth-tables", "--config", str(ROOT / "configs/depth_tables_quick.yaml"), "--out", str(out)]
        )
    assert rc == 130 and "nothing was written" in stderr and "Traceback" not in stderr
    assert not out.exists()


#: Runs ``python ARGS`` with SIGINT as a shell leaves it for a command (default
#: disposition, not blocked), whatever this test session's process has: in the
#: full CI run both Ctrl-C tests lost the interrupt although each passes alone
#: and after the same modules in one process (cause not found; the session's
#: background jobs differ), so the command must not inherit that state. (Not a
#: ``preexec_fn``: a fork of a process running JAX warns.)
_AS_FROM_A_TERMINAL = [
    sys.executable,
    "-c",
    "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL);"
    " signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT});"
    " os.execv(sys.executable, [sys.executable, *sys.argv[1:]])",
]


@pytest.mark.tier2
def test_ctrl_c_from_the_terminal(tmp_path):
    """SIGINT to a real ``jaxservo depth-tables`` process mid-job: exit 130, one
    final line, no traceback, no folder left."""
    out = tmp_path / "o"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [
            *_AS_FROM_A_TERMINAL,
            "-m",
            "jaxservo.cli",
            "depth-tables",
            "--config",
            str(ROOT / "configs/depth_tables.yaml"),
            "--out",
            str(out),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    for line in proc.stdout:  # wait until the job has started
        if "writing to" in line:
            break
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=3600)  # a hang guard: the interrupt stops it at once
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert stderr.strip().splitlines()[-1].startswith("jaxservo: interrupted")
    assert not out.exists()


_BOOL_METRICS = ("start_ok", "converged", "left_image", "joint_limit", "singular")


def _fake_chunks(cfg, sc, conds, chunks, devices=None):
    """Stand-in for the compiled chunk program: every episode converges at 1 s
    (or, for odd episodes, never), so the study's files are made in seconds."""
    from jaxservo.study import METRIC_DOCS

    S = cfg.chunk_size
    idx = np.concatenate([np.minimum(np.arange(k * S, (k + 1) * S), cfg.n_episodes - 1) for k in chunks])
    out = {"index": idx.astype(np.int32)}
    for name in METRIC_DOCS:
        out[name] = np.ones(len(idx), bool) if name in _BOOL_METRICS[:2] else np.zeros(len(idx))
    out["left_image"] = out["joint_limit"] = out["singular"] = np.zeros(len(idx), bool)
    out["converged"] = idx % 2 == 0
    out["settling_time_s"] = np.where(out["converged"], 1.0, np.inf)
    return out


@pytest.mark.tier2
def test_ctrl_c_in_a_study_keeps_its_chunks_and_resumes(tmp_path):
    """Ctrl-C after the first chunk: exit 130, the chunk and the claim stay, a
    half-written chunk is removed on resume, and the same command finishes the
    study (summary.json with "inf" for the never-settled, job.json complete)."""
    from jaxservo import study_runner

    cfg = tmp_path / "s.yaml"
    cfg.write_text("name: s\nepisodes_per_condition: 6\nchunk_size: 2\nnoise_px: [0.0, 1.0]\n")
    out = tmp_path / "study"
    real_write = study_runner._write_parquet
    calls = []

    def write_then_stop(path, table):
        calls.append(path)
        if len(calls) == 2:
            (path.parent / (path.name + ".x1y2.tmp")).write_bytes(b"half")  # what a kill leaves
            raise KeyboardInterrupt
        real_write(path, table)

    argv = ["study", "--config", str(cfg), "--out", str(out), "--no-progress", "--host-devices", "1"]
    with mock.patch.object(study_runner, "run_chunks", _fake_chunks):
        with mock.patch.object(study_runner, "_write_parquet", write_then_stop):
            rc, _, stderr = _cli(argv)
        assert rc == 130, stderr
        assert stderr.strip().splitlines()[-1] == (
            f"jaxservo: interrupted; the finished chunks are kept in {out}: run the same command to resume"
        )
        assert [p.name for p in (out / "chunks").glob("*.parquet")] == ["chunk-000000.parquet"]
        assert io.read_job(out)["state"] == "running"
        rc, stdout, stderr = _cli(argv)
    assert rc == 0, stderr
    assert not list(out.rglob("*.tmp"))
    assert io.read_job(out)["state"] == "complete"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failed"] == [] and summary["episodes"] == 12
    assert {r["converged"] for r in summary["by_condition"]} == {3}
    assert {r["settling_median_s"] for r in summary["by_condition"]} == {1.0}  # over the settled ones


_GC_INTERRUPT = """
import gc, sys, time
from unittest import mock
from jaxservo.cli import main

def cb(phase, info):
    if phase == "start":
        gc.callbacks.remove(cb)
        raise KeyboardInterrupt

def job(*a, **k):
    gc.callbacks.append(cb)
    gc.collect()
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < 5:  # the re-raised interrupt lands here
        time.sleep(0.01)
    raise AssertionError("the interrupt was lost")

with mock.patch("jaxservo.paper.run_depth_tables", job):
    sys.exit(main(["depth-tables", "--config", sys.argv[1], "--out", sys.argv[2]]))
"""


@pytest.mark.tier2
def test_ctrl_c_in_a_gc_callback_is_not_lost(tmp_path):
    """Python swallows a KeyboardInterrupt raised in a garbage-collection callback
    (printing "Exception ignored"); the command re-raises it and stops. Run in a
    fresh interpreter started as from a terminal (:data:`_AS_FROM_A_TERMINAL`):
    the re-raise needs Python's own SIGINT handler, which a command always has."""
    out = tmp_path / "o"
    proc = subprocess.run(
        [*_AS_FROM_A_TERMINAL, "-c", _GC_INTERRUPT, str(ROOT / "configs/depth_tables_quick.yaml"), str(out)],
        capture_output=True,
        text=True,
        timeout=3600,
    )
    stderr = proc.stderr
    assert proc.returncode == 130, stderr
    assert "Exception ignored" not in stderr and "Traceback" not in stderr, stderr
    assert not out.exists()
