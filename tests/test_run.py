"""``jaxservo run``, the main job: the paper's arm experiment converges and
writes its figures, summary and resolved config; bad configs name their field."""

import hashlib
import json
import os
from pathlib import Path

import hypothesis
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml
from jax import monitoring

from jaxservo import _export
from jaxservo import config as cfgmod
from jaxservo.cli import main
from jaxservo.geometry import Rectangle, Target
from jaxservo.scenario import RunConfig, build_scenario

ROOT = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"
#: One entry per XLA compilation (or persistent-cache load) in this process.
COMPILES: list[float] = []
monitoring.register_event_duration_secs_listener(
    lambda event, duration, **kw: (
        COMPILES.append(duration) if event == "/jax/core/compile/backend_compile_duration" else None
    )
)


@pytest.mark.tier2
def test_jaxservo_run_converges_and_writes_its_outputs(tmp_path, capsys):
    out = tmp_path / "run"
    n0 = len(COMPILES)
    assert main(["run", "--out", str(out)]) == 0  # the built-in paper scenario
    # A handful of XLA programs (issue 27): the scenario's setup (both poses' inverse
    # kinematics and the desired image in one program, built twice: the check, then
    # the run), the rollout, and no eager operation per array.
    assert len(COMPILES) - n0 <= 10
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


# The traced programs kept in the cache folder (jaxservo._export.kept_program):
# checked on a tiny function (the rollout's compile is long).


def _tiny(x, target, d):
    _TRACES.append(1)
    face = jax.tree.map(lambda v: v * 2, target.face)
    return {"t": Target(target.p_o * x, face), "l": [x + 1, None, (jnp.sin(d["a"]),)], "n": None}


_TRACES: list[int] = []
_TINY_ARGS = (
    np.float64(1.5),
    Target(np.arange(12.0).reshape(4, 3), Rectangle(np.float64(0.02), np.float64(0.03))),
    {"a": np.linspace(0.0, 1.0, 5)},
)


def _tiny_run():
    """``_tiny`` through its kept program, or None (the caller's jit)."""
    return _export.kept_program("tiny", _tiny, _TINY_ARGS, ("test",))


def _assert_same(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    assert isinstance(a["t"], Target) and isinstance(a["t"].face, Rectangle)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.fixture
def export_cache(tmp_path):
    """A fresh cache folder for the kept programs; the process's one restored after."""
    old = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path))
    try:
        yield tmp_path / "jaxservo_export"
    finally:
        jax.config.update("jax_compilation_cache_dir", old)
        for p in [p for p in _export._KEPT if tmp_path in p.parents]:
            del _export._KEPT[p]


def _forget(path):
    """As a new process: nothing compiled or traced in this one."""
    _export._KEPT.pop(path, None)
    jax.clear_caches()


def test_kept_program_loads_with_the_jits_results(export_cache):
    want = jax.jit(_tiny)(*_TINY_ARGS)
    n = len(_TRACES)
    run = _tiny_run()  # traced, lowered, written
    assert run is not None and len(_TRACES) == n + 1
    (path,) = export_cache.glob("tiny-*.jxe")
    assert path.read_bytes().startswith(_export._EXPORT_MAGIC)
    _assert_same(run(), want)
    _forget(path)
    run = _tiny_run()  # loaded: not traced again
    assert run is not None and len(_TRACES) == n + 1
    _assert_same(run(), want)
    assert _tiny_run() is not None and len(_TRACES) == n + 1  # this process's compiled one


def test_kept_program_takes_new_arguments_of_its_shapes(export_cache):
    """A kept program runs on other values of the same tree and shapes (what a
    tuning loop does with each new theta), PRNG keys included; other shapes
    raise, naming the program."""
    run = _tiny_run()
    other = (
        np.float64(-2.0),
        Target(np.ones((4, 3)), Rectangle(np.float64(0.05), np.float64(0.01))),
        {"a": np.linspace(-1.0, 0.0, 5)},
    )
    _assert_same(run(*other), jax.jit(_tiny)(*other))
    with pytest.raises(ValueError, match="tiny"):
        run(np.float64(1.0), _TINY_ARGS[1], {"a": np.zeros(6)})

    def noisy(k, x):
        return x + jax.random.normal(k, x.shape)

    args = (jax.random.key(3), np.zeros(4))
    kept = _export.kept_program("keyed", noisy, args, ())
    assert kept is not None
    for seed in (3, 4):
        a = (jax.random.key(seed), np.zeros(4))
        np.testing.assert_array_equal(np.asarray(kept(*a)), np.asarray(jax.jit(noisy)(*a)))


def test_kept_program_waits_for_a_thread_tracing_the_same_entry(export_cache):
    """While another thread traces and compiles the entry (kept_program, as
    jaxservo run's prepare thread), a second kept_program waits on its lock and
    takes that thread's executable: traced once, never twice."""
    import threading

    started, release = threading.Event(), threading.Event()

    def slow(x, target, d):
        started.set()
        assert release.wait(60)
        return _tiny(x, target, d)

    n = len(_TRACES)
    t = threading.Thread(target=_export.kept_program, args=("slow", slow, _TINY_ARGS, ()))
    t.start()
    assert started.wait(60)
    box = {}
    main_call = threading.Thread(
        target=lambda: box.update(run=_export.kept_program("slow", slow, _TINY_ARGS, ()))
    )
    main_call.start()
    main_call.join(0.5)
    assert main_call.is_alive()  # waiting for the tracing thread's lock
    release.set()
    t.join(60)
    main_call.join(60)
    assert box["run"] is not None and len(_TRACES) == n + 1
    _assert_same(box["run"](), jax.jit(_tiny)(*_TINY_ARGS))


def test_prepare_run_compiles_the_program_the_run_takes(export_cache, monkeypatch):
    """jaxservo run's prepare (the rollout traced and compiled beside the
    preflight, on a placeholder scenario) compiles the same kept entry as the
    run's own rollout, so the run takes its executable and compiles nothing."""
    from jaxservo import scenario
    from jaxservo._chunks import n_chunks, split

    cfg = RunConfig()
    sc = build_scenario(cfg)
    _, eps, key_data = scenario._rule_batch(cfg, sc)
    chunk = split((eps, key_data), n_chunks(len(key_data)))[0]
    kind, fun, args, parts = scenario._rollout_entry(
        sc.arm, sc.target, *chunk, frames=cfg.frames(sc.arm), settings=cfg.settings()
    )
    compiled = []  # the entries compiled (traced and XLA-compiled), without the work

    def fake_compile(path, *a):
        compiled.append(path)
        return (lambda *xs: xs), jax.tree.structure(0)

    monkeypatch.setattr(_export, "_compile", fake_compile)
    scenario.prepare_run(cfg)
    path = _export._kept_key(kind, args, parts)[0]
    assert compiled == [path]
    run = _export.kept_program(kind, fun, args, parts)  # the run's own request
    assert run is not None and run.path == path and compiled == [path]


def _entry(export_cache):
    """The kept program's file, its bytes and its results (written once)."""
    run = _tiny_run()
    (path,) = export_cache.glob("tiny-*.jxe")
    return path, path.read_bytes(), run()


def _assert_falls_back(path, data, want):
    """An entry of ``data`` is not loaded (and deleted): the caller's jit runs,
    with the kept program's results ``want``."""
    path.write_bytes(data)
    _forget(path)
    n = len(_TRACES)
    run = _tiny_run()
    assert run is None and len(_TRACES) == n and not path.exists()
    _assert_same(jax.jit(_tiny)(*_TINY_ARGS), want)


def test_corrupt_kept_program_falls_back_to_the_jit(export_cache):
    path, good, want = _entry(export_cache)
    magic = _export._EXPORT_MAGIC

    @hypothesis.settings(max_examples=40, deadline=None, derandomize=True)
    @hypothesis.given(
        st.one_of(
            st.binary(max_size=300),  # random bytes
            st.binary(max_size=300).map(lambda b: magic + b),  # a random header
            st.integers(0, len(good) - 1).map(lambda i: good[:i]),  # truncated
            st.tuples(st.integers(0, len(good) - 1), st.integers(1, 255)).map(  # one byte changed
                lambda t: good[: t[0]] + bytes([good[t[0]] ^ t[1]]) + good[t[0] + 1 :]
            ),
        )
    )
    def check(data):
        _assert_falls_back(path, data, want)

    check()


def _with_tree(good: bytes, old: str, new: str) -> bytes:
    """``good`` with ``old`` replaced by ``new`` in its tree's JSON, checksummed
    again (a well-formed entry naming another type)."""
    m = _export._EXPORT_MAGIC
    lengths = _export._EXPORT_LENGTHS
    n_tree, n_blob = lengths.unpack(good[len(m) : len(m) + lengths.size])
    body = good[len(m) + lengths.size + 32 :]
    tree = body[:n_tree].decode()
    assert old in tree
    tree = tree.replace(old, new).encode()
    body = tree + body[n_tree:]
    return m + lengths.pack(len(tree), n_blob) + hashlib.sha256(body).digest() + body


@pytest.mark.parametrize(
    "name",
    [
        "os:system",
        "builtins:eval",
        "subprocess:Popen",
        "urllib.parse:DefragResult",  # a NamedTuple of two fields, not jaxservo's
        "jaxservo.sim_arm:ArmRollout.__new__",
        "jaxservo.scenario:RunConfig",  # a jaxservo dataclass, but no pytree
        "jaxservo.scenario:os.system",  # reached through a jaxservo module
        "jaxservo.__main__:Target",
        "jaxservo.geometry:Rectangle",  # a dataclass as a NamedTuple
        "jaxservo.geometry:<locals>.Target",
    ],
)
def test_foreign_kept_program_is_not_loaded(export_cache, monkeypatch, name):
    called = []
    monkeypatch.setattr(os, "system", lambda *a: called.append(a))
    with pytest.raises((TypeError, AttributeError)):
        _export._jaxservo_type(name, "namedtuple")
    path, good, want = _entry(export_cache)
    # The untouched entry written back loads (the edit below is the only change).
    _forget(path)
    path.write_bytes(_with_tree(good, '"jaxservo.geometry:Target"', '"jaxservo.geometry:Target"'))
    assert _tiny_run() is not None
    _assert_falls_back(path, _with_tree(good, '"jaxservo.geometry:Target"', json.dumps(name)), want)
    assert not called


# The results kept next to a kept program (jaxservo._export.kept_outputs).


def _tiny_outputs(args=_TINY_ARGS):
    return _export.kept_outputs("tiny", _tiny, args, ("test",))


def test_kept_outputs_are_the_programs_results_for_the_same_values(export_cache, monkeypatch):
    """Computed once by the kept program, then read for the same argument values
    without tracing or compiling anything; other values are computed afresh."""
    want = jax.jit(_tiny)(*_TINY_ARGS)
    first = _tiny_outputs()
    _assert_same(first, want)
    (path,) = export_cache.glob("tiny-*.out")
    assert path.read_bytes().startswith(_export._OUTPUTS_MAGIC)
    _forget(next(export_cache.glob("tiny-*.jxe")))
    n = len(_TRACES)
    monkeypatch.setattr(_export, "kept_program", lambda *a: pytest.fail("compiled again"))
    again = _tiny_outputs()
    _assert_same(again, want)
    assert len(_TRACES) == n
    for x in jax.tree.leaves(again):
        assert isinstance(x, np.ndarray)
    monkeypatch.undo()
    other = (np.float64(-2.0), *_TINY_ARGS[1:])
    _assert_same(_tiny_outputs(other), jax.jit(_tiny)(*other))
    assert len(list(export_cache.glob("tiny-*.out"))) == 2


def test_corrupt_kept_outputs_are_computed_again(export_cache):
    """Whatever else the file holds (generated bytes, a truncation, one byte
    changed), it is not read: the values are computed again and the file rewritten."""
    want = jax.jit(_tiny)(*_TINY_ARGS)
    _tiny_outputs()
    (path,) = export_cache.glob("tiny-*.out")
    good = path.read_bytes()
    magic = _export._OUTPUTS_MAGIC

    @hypothesis.settings(max_examples=40, deadline=None, derandomize=True)
    @hypothesis.given(
        st.one_of(
            st.binary(max_size=300),
            st.binary(max_size=300).map(lambda b: magic + b),
            st.integers(0, len(good) - 1).map(lambda i: good[:i]),
            st.tuples(st.integers(0, len(good) - 1), st.integers(1, 255)).map(
                lambda t: good[: t[0]] + bytes([good[t[0]] ^ t[1]]) + good[t[0] + 1 :]
            ),
        )
    )
    def check(data):
        path.write_bytes(data)
        _assert_same(_tiny_outputs(), want)
        _assert_same(_export._read_outputs(path), want)  # written again

    check()
