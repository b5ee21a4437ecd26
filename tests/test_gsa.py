"""Global sensitivity analysis: the estimators (jaxservo.gsa, through the study's
own design and analysis functions) against the Ishigami function's analytic
indices and, for Morris, functions with exact elementary effects (linear, a
product) and the calibration of its intervals over design seeds; the design's
configuration errors; and studies run end to end: a Sobol' study on the camera
backend through ``jaxservo study``, killed and resumed to the same indices, a
Morris study on the camera through ``js.run_study``, and a tiny arm run."""

from __future__ import annotations

import contextlib
import io as stdio
import itertools
import json
import math
import os
import signal
import time
from pathlib import Path
from unittest import mock

import jax
import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxservo import config as cfgmod
from jaxservo import gsa
from jaxservo.cli import main
from jaxservo.study import DesignConfig, DesignFactors, StudyConfig, design_rows
from jaxservo.study_runner import chunk_path, design_indices, n_chunks, run_study
from tests import _jobs
from tests.test_study_figures import _check_design_report

#: The second tier (pyproject.toml): see the README's test commands.
pytestmark = pytest.mark.tier2

ROOT = Path(__file__).resolve().parents[1]

# --------------------------------------------------------------------------- Ishigami

A, B = 7.0, 0.1


def ishigami(x: np.ndarray) -> np.ndarray:
    return np.sin(x[:, 0]) + A * np.sin(x[:, 1]) ** 2 + B * x[:, 2] ** 4 * np.sin(x[:, 0])


def _analytic():
    """Ishigami's exact S1 and ST (x uniform in [-pi, pi]^3)."""
    pi4 = math.pi**4
    V1 = 0.5 * (1 + B * pi4 / 5) ** 2
    V2 = A**2 / 8
    V13 = B**2 * math.pi**8 * (1 / 18 - 1 / 50)
    V = V1 + V2 + V13
    return np.array([V1, V2, 0.0]) / V, np.array([V1 + V13, V2, V13]) / V


def _ishigami_study(method: str, samples: int, **kw) -> StudyConfig:
    """A study whose design samples three factors whose ranges map affinely onto
    Ishigami's [-pi, pi] (indices do not change under an affine map of a uniform
    input); its 'final_pixel_error_px' column will hold Ishigami's value."""
    factors = DesignFactors(focal_error=(-0.4, 0.4), side_error=(-0.2, 0.2), lens_k1_error=(-1.0, 1.0))
    d = DesignConfig(method=method, samples=samples, factors=factors, outputs=("final_pixel_error_px",), **kw)
    cfg = StudyConfig(name="ishigami", design=d)
    cfg.check()
    return cfg


def _ishigami_indices(cfg: StudyConfig) -> dict:
    """The study's indices (study_runner.design_indices, the runner's own call)
    of a table whose output is Ishigami's function of the design rows."""
    X, _ = design_rows(cfg.design)
    lo, hi = (np.array(v) for v in zip(*cfg.design.factors.bounds().values(), strict=True))
    x = -math.pi + 2 * math.pi * (X - lo) / (hi - lo)
    df = pd.DataFrame({"episode": np.arange(len(X)), "final_pixel_error_px": ishigami(x)})
    return design_indices(cfg, df)["final_pixel_error_px"]


def test_sobol_indices_of_ishigami_contain_the_analytic_values():
    """Saltelli's estimators at N = 1024 (5120 rows) with 95 % bootstrap intervals
    contain each of the six analytic indices, with no widening: the bootstrap
    treats the scrambled Sobol' points as independent, which overstates their
    error (at N = 1024, all six were covered for each of 40 design seeds), and
    the intervals are informative (half-widths below 0.1)."""
    S1, ST = _analytic()
    np.testing.assert_allclose(S1, [0.3139, 0.4424, 0.0], atol=5e-5)
    np.testing.assert_allclose(ST, [0.5576, 0.4424, 0.2437], atol=5e-5)
    r = _ishigami_indices(_ishigami_study("sobol", 1024, seed=0, bootstrap=500))
    assert r["n"] == 1024 * 5 and r["note"] is None
    for name, exact in (("S1", S1), ("ST", ST)):
        est, half = np.array(r[name]), np.array(r[name + "_conf"])
        assert np.all(np.abs(est - exact) <= half), (name, est, half, exact)
        assert np.all((half > 0) & (half < 0.1)), (name, half)


def _grid_mu_star(levels: int) -> np.ndarray:
    """Ishigami's exact Morris mu* on the design's grid: the mean of
    ``|f(x + delta e_i) - f(x)| / delta`` over the grid points that can step up
    by delta = levels / (2 (levels - 1)) of the range, the other factors
    uniform on the grid."""
    g = -math.pi + 2 * math.pi * np.arange(levels) / (levels - 1)
    h, delta = levels // 2, levels / (2 * (levels - 1))
    pts = np.array(list(itertools.product(range(levels), repeat=3)))
    mu = []
    for i in range(3):
        base = pts[pts[:, i] < h]
        up = base.copy()
        up[:, i] += h
        mu.append(np.mean(np.abs(ishigami(g[up]) - ishigami(g[base]))) / delta)
    return np.array(mu)


def test_morris_mu_star_ranks_ishigami_factors():
    """500 trajectories on 8 levels: mu* ranks x1 > x3 > x2 as the exact mu* of
    that grid does, each gap wider than the two intervals. (x2's effect,
    7 sin^2 x2, has period pi: a step of 4/7 of the range barely changes it, so
    Morris ranks x2 last although its total Sobol' index is second.)"""
    exact = _grid_mu_star(8)
    assert list(np.argsort(-exact)) == [0, 2, 1]
    r = _ishigami_indices(_ishigami_study("morris", 500, levels=8, seed=0))
    mu, half = np.array(r["mu_star"]), np.array(r["mu_star_conf"])
    assert list(np.argsort(-mu)) == [0, 2, 1], mu
    assert mu[0] - half[0] > mu[2] + half[2] and mu[2] - half[2] > mu[1] + half[1], (mu, half)
    np.testing.assert_allclose(mu, exact, rtol=0.15)
    assert np.all(np.array(r["sigma_conf"]) > 0) and np.all(np.array(r["sigma"]) > 0)


# --------------------------------------------------------------------------- Morris, exact

#: Four factors of unequal ranges (2, 0.4, 3, 1) for the Morris checks below.
MORRIS_FACTORS = DesignFactors(
    noise_px=(0.0, 2.0), focal_error=(-0.1, 0.3), gain=(1.0, 4.0), latency_prob=(0.0, 1.0)
)
MORRIS_RANGE = np.array([2.0, 0.4, 3.0, 1.0])
#: Round-off bound, relative to the largest elementary effect: the elementary
#: effects of a linear function are exact but for the differencing of the outputs
#: (measured: about 1e-16).
ROUND_OFF = 1e-12
#: z of a 95 % interval (the designs' default conf_level).
Z95 = 1.959963984540054


def _morris_study(samples: int, *, levels: int = 4, seed: int = 0, bootstrap: int = 200) -> StudyConfig:
    d = DesignConfig(
        method="morris", samples=samples, factors=MORRIS_FACTORS, levels=levels, seed=seed,
        bootstrap=bootstrap, outputs=("final_pixel_error_px",),
    )  # fmt: skip
    cfg = StudyConfig(name="morris", design=d)
    cfg.check()
    return cfg


def _indices_of(cfg: StudyConfig, f) -> dict:
    """The study's indices (study_runner.design_indices, the runner's own call)
    of a table whose output is ``f`` of the design rows (in the factors' units)."""
    X, _ = design_rows(cfg.design)
    df = pd.DataFrame({"episode": np.arange(len(X)), "final_pixel_error_px": f(X)})
    return design_indices(cfg, df)["final_pixel_error_px"]


def _grid(lo: float, hi: float, levels: int) -> np.ndarray:
    return lo + (hi - lo) * np.arange(levels) / (levels - 1)


@pytest.mark.parametrize("levels", [4, 6])
def test_morris_of_a_linear_function_is_exact(levels):
    """y = 0.7 + sum a_i x_i, one factor absent (a = 0) and one decreasing: each
    elementary effect is a_i times the factor's range (SALib's unit: output per
    factor range), so mu = a_i range_i, mu* = |a_i| range_i, sigma = 0 and both
    bootstrap half-widths 0, to round-off (ROUND_OFF of the largest effect), on
    grids of 4 and 6 levels (steps of 2/3 and 3/5 of the range). The design is
    one factor at a time: consecutive rows of a trajectory differ in exactly one
    factor, by that step."""
    a = np.array([1.5, -4.0, 0.25, 0.0])
    cfg = _morris_study(20, levels=levels, seed=3, bootstrap=100)
    X, draws = design_rows(cfg.design)
    assert X.shape == (20 * 5, 4) and cfg.n_episodes == 100
    np.testing.assert_array_equal(draws, np.repeat(np.arange(20), 5))
    step = np.diff(X.reshape(20, 5, 4), axis=1) / MORRIS_RANGE  # (r, D, D) in units of the range
    moved = np.abs(step) > ROUND_OFF
    assert (moved.sum(axis=2) == 1).all()  # one factor per step
    assert (np.sort(np.argmax(moved, axis=2), axis=1) == np.arange(4)).all()  # each factor once
    np.testing.assert_allclose(np.abs(step[moved]), levels / (2 * (levels - 1)), rtol=1e-12)
    r = _indices_of(cfg, lambda X: 0.7 + X @ a)
    exact = a * MORRIS_RANGE
    tol = ROUND_OFF * np.max(np.abs(exact))
    assert r["note"] is None and r["n"] == 100 and r["names"] == list(MORRIS_FACTORS.bounds())
    np.testing.assert_allclose(r["mu"], exact, rtol=0, atol=tol)
    np.testing.assert_allclose(r["mu_star"], np.abs(exact), rtol=0, atol=tol)
    for k in ("sigma", "mu_star_conf", "sigma_conf"):
        assert np.all(np.isfinite(r[k])) and np.all(np.abs(r[k]) <= tol), (k, r[k])
    assert r["mu_star"][3] == r["sigma"][3] == 0.0  # the absent factor: exactly no effect


def _product(X: np.ndarray) -> np.ndarray:
    """noise_px x gain interact; focal_error is additive; latency_prob absent."""
    return X[:, 0] * X[:, 2] + 3.0 * X[:, 1]


def _product_exact() -> tuple[np.ndarray, np.ndarray]:
    """The exact mu* and sigma of :func:`_product` on the 4-level grid: the
    elementary effect of noise_px is its range times gain (and that of gain its
    range times noise_px, >= 0), the other factor uniform on its levels."""
    g0, g2 = _grid(0.0, 2.0, 4), _grid(1.0, 4.0, 4)
    mu = np.array([2.0 * g2.mean(), 3.0 * 0.4, 3.0 * g0.mean(), 0.0])
    sigma = np.array([2.0 * g2.std(), 0.0, 3.0 * g0.std(), 0.0])
    return mu, sigma


def test_morris_sigma_flags_exactly_the_interacting_factors():
    """y = noise_px * gain + 3 focal_error, 200 trajectories: sigma (and its
    interval's lower end) is above 0 for the two interacting factors only; the
    additive factor has the exact mu* = 3 x 0.4 with sigma 0 and the absent one
    0, to round-off; the interacting factors' exact mu* and sigma on the grid lie
    in their 95 % intervals (mu_star_conf, SALib's bootstrap; sigma_conf, ours);
    and the elementary effects that sigma_conf bootstraps are SALib's (their
    mean, mean absolute value and standard deviation are its mu, mu*, sigma)."""
    cfg = _morris_study(200, seed=0)
    r = _indices_of(cfg, _product)
    mu_x, sigma_x = _product_exact()
    tol = ROUND_OFF * np.max(mu_x)
    assert r["note"] is None
    mu, half, sigma, s_half = (np.array(r[k]) for k in ("mu_star", "mu_star_conf", "sigma", "sigma_conf"))
    assert np.all(np.isfinite(np.concatenate([mu, half, sigma, s_half])))
    inter = np.array([True, False, True, False])
    assert np.all(sigma[inter] - s_half[inter] > 0), (sigma, s_half)
    assert np.all(np.abs(sigma[~inter]) <= tol) and np.all(s_half[~inter] <= tol), (sigma, s_half)
    np.testing.assert_allclose(mu[~inter], mu_x[~inter], rtol=0, atol=tol)
    assert np.all(np.abs(mu - mu_x)[inter] <= half[inter]), (mu, half, mu_x)
    assert np.all(np.abs(sigma - sigma_x)[inter] <= s_half[inter]), (sigma, s_half, sigma_x)
    X, _ = design_rows(cfg.design)
    ee = gsa._elementary_effects(X, _product(X), MORRIS_FACTORS.bounds(), cfg.design.levels)
    np.testing.assert_allclose(ee.mean(axis=1), r["mu"], rtol=1e-12, atol=tol)
    np.testing.assert_allclose(np.abs(ee).mean(axis=1), mu, rtol=1e-12, atol=tol)
    np.testing.assert_allclose(ee.std(axis=1, ddof=1), sigma, rtol=1e-12, atol=tol)


#: Design seeds of the calibration check, trajectories per design.
CALIBRATION_SEEDS, CALIBRATION_R = 100, 50
#: How far the mean bootstrap half-width may be from z times the spread of the
#: estimates over the seeds (measured: 0.87 to 1.01 of it; the spread of 100
#: estimates is itself known to about 7 %).
CALIBRATION_RTOL = 0.3
#: The least fraction of the seeds whose interval contains the exact value
#: (nominal 0.95; measured 0.90 to 0.95).
MIN_COVERAGE = 0.85


def test_morris_intervals_are_calibrated_over_design_seeds():
    """Over 100 designs (seeds) of 50 trajectories of y = noise_px * gain +
    3 focal_error, the mean half-width of mu_star_conf and sigma_conf of each
    interacting factor is z_95 times the spread of its estimates across the
    designs, within CALIBRATION_RTOL, and the intervals contain the exact values
    in at least MIN_COVERAGE of the designs."""
    mu_x, sigma_x = _product_exact()
    est, half = [], []
    for seed in range(CALIBRATION_SEEDS):
        r = _indices_of(_morris_study(CALIBRATION_R, seed=seed), _product)
        est.append([r["mu_star"][0], r["mu_star"][2], r["sigma"][0], r["sigma"][2]])
        half.append([r["mu_star_conf"][0], r["mu_star_conf"][2], r["sigma_conf"][0], r["sigma_conf"][2]])
    est, half = np.array(est), np.array(half)
    exact = np.array([mu_x[0], mu_x[2], sigma_x[0], sigma_x[2]])
    ratio = half.mean(axis=0) / (Z95 * est.std(axis=0, ddof=1))
    assert np.all(np.abs(ratio - 1) <= CALIBRATION_RTOL), ratio
    coverage = np.mean(np.abs(est - exact) <= half, axis=0)
    assert np.all(coverage >= MIN_COVERAGE), coverage


def test_blocks_share_the_draws_the_estimators_difference():
    """Sobol' rows A_j and AB_ij share a draw and B_j has its own; a Morris
    trajectory shares one; outputs constant or not finite give NaN with a note."""
    np.testing.assert_array_equal(gsa.blocks("sobol", 2, 2), [0, 0, 0, 1, 2, 2, 2, 3])
    np.testing.assert_array_equal(gsa.blocks("morris", 2, 2), [0, 0, 0, 1, 1, 1])
    bounds = {"a": (0.0, 1.0), "b": (0.0, 1.0)}
    X = gsa.sample("sobol", bounds, 4)
    for y, note in ((np.ones(len(X)), "constant"), (np.full(len(X), np.inf), "non-finite")):
        r = gsa.analyze("sobol", bounds, X, y)
        assert note in r["note"] and np.isnan(r["S1"]).all() and np.isnan(r["ST_conf"]).all()


# --------------------------------------------------------------------------- config errors

#: (YAML of a bad design study, the field its error must name).
BAD = [
    ("design: {method: sobol, samples: 48}", "design.samples"),
    ("design: {method: sobol, samples: 0}", "design.samples"),
    ("design: {method: morris, samples: 1}", "design.samples"),
    ("design: {method: morris, levels: 5}", "design.levels"),
    ("design: {method: latin}", "design.method"),
    ("design: {bootstrap: 2}", "design.bootstrap"),
    ("design: {conf_level: 1.5}", "design.conf_level"),
    ("design: {outputs: [converged, nothing]}", "design.outputs[1]"),
    ("design: {outputs: [converged, converged]}", "design.outputs"),
    ("design: {outputs: []}", "design.outputs"),
    ("design: {factors: {}}", "design.factors"),
    ("design: {factors: {noise_px: [2.0, 1.0]}}", "design.factors.noise_px"),
    ("design: {factors: {noise_px: [-1.0, 1.0]}}", "design.factors.noise_px"),
    ("design: {factors: {gain: [0.0, 1.0]}}", "design.factors.gain"),
    ("design: {factors: {latency_prob: [0.0, 1.5]}}", "design.factors.latency_prob"),
    ("design: {factors: {hand_eye_deg: [0.0, 90.0]}}", "design.factors.hand_eye_deg"),
    ("design: {factors: {pixel_noise: [0.0, 1.0]}}", "design.factors.pixel_noise"),
    ("design: {factors: {noise_px: [0.0]}}", "design.factors.noise_px"),
    ("design: {}\nepisodes_per_condition: 8", "episodes_per_condition"),
    ("design: {}\nrounding: [true, false]", "rounding"),
    ("design: {}\nnoise_px: [0.5]", "noise_px"),
    ("design: {factors: {latency_prob: [0.0, 1.0]}}\nlatency_frames: [1]", "latency_frames"),
    ("design: {factors: {gain: [1.0, 2.0]}}\ngain: [{l0: 2.0, linf: 2.0}]", "gain"),
    ("design: [sobol]", "design"),
    ("design: {outputs: [converged, peak_torque_Nm]}", "design.outputs[1]"),
]


def _check_cli(path: Path) -> tuple[int, str]:
    err = stdio.StringIO()
    with (
        mock.patch("jaxservo.runtime.configure_jax", lambda *a, **k: None),
        contextlib.redirect_stdout(stdio.StringIO()),
        contextlib.redirect_stderr(err),
    ):
        rc = main(["study", "--config", str(path), "--check"])
    return rc, err.getvalue()


@settings(max_examples=40, deadline=None, database=None)
@given(case=st.sampled_from(BAD), seed=st.integers(0, 2**32 - 1), name=st.sampled_from(["a", "s-1"]))
def test_bad_design_fields_name_the_field(tmp_path_factory, case, seed, name):
    """Each bad design field, whatever the study's other (valid) fields, is one
    ConfigError naming it, and one line (exit 2) from ``jaxservo study --check``."""
    text, field = case
    path = tmp_path_factory.mktemp("bad") / "bad.yaml"
    path.write_text(f"{text}\nname: {name}\nseed: {seed}\n")
    with pytest.raises(cfgmod.ConfigError) as e:
        cfgmod.load(StudyConfig, path)
    assert e.value.field == field, (text, str(e.value))
    rc, err = _check_cli(path)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and f"'{field}'" in lines[0], err


def test_shipped_sobol_config_is_a_design_of_the_factors():
    cfg = cfgmod.load(StudyConfig, ROOT / "configs" / "sensitivity_sobol.yaml")
    d = cfg.design
    assert cfg.backend == "camera" and d.method == "sobol" and len(d.factors.bounds()) >= 4
    assert cfg.n_episodes == d.samples * (len(d.factors.bounds()) + 2) == len(cfg.conditions)
    assert {"noise_px", "focal_error", "hand_eye_mm", "hand_eye_deg", "lens_k1_error", "gain"} <= set(
        d.factors.bounds()
    )
    X, draws = design_rows(d)
    rows = cfg.conditions
    lo, hi = np.array(list(d.factors.bounds().values())).T
    assert np.all((X >= lo) & (X <= hi))
    assert [r["noise_px"] for r in rows] == list(X[:, 0]) and cfg.base_scenario().lens is not None
    g = list(d.factors.bounds()).index("gain")
    assert all(r["gain_l0"] == r["gain_linf"] == r["gain"] == x for r, x in zip(rows, X[:, g], strict=True))
    np.testing.assert_array_equal(cfg.pose_index(np.arange(cfg.n_episodes)), draws)


# --------------------------------------------------------------------------- studies

#: A small Sobol' study on the camera: 4 factors, 8 base samples = 48 episodes
#: of 3 s, in 6 chunks of 8.
CAMERA_YAML = """
name: gsa-camera
backend: camera
scenario: {duration: 3.0}
poses: {offset_xy_m: 0.03, offset_z_m: [-0.1, -0.02], tilt_deg: 8.0, roll_deg: [-30.0, 30.0]}
rounding: [false]
chunk_size: 8
seed: 3
design:
  method: sobol
  samples: 8
  factors: {noise_px: [0.0, 1.0], focal_error: [-0.1, 0.1], gain: [1.0, 3.0], latency_prob: [0.0, 1.0]}
  seed: 5
  bootstrap: 50
"""
#: A tiny arm run: 2 factors, 2 base samples = 8 episodes of 0.2 s (nothing
#: converges so early: a constant output, NaN indices with a note).
ARM_YAML = """
name: gsa-arm
backend: arm
scenario: {duration: 0.2}
poses: {offset_xy_m: 0.03, offset_z_m: [-0.1, -0.02], tilt_deg: 8.0, roll_deg: [-30.0, 30.0]}
rounding: [false]
chunk_size: 8
seed: 3
design:
  method: sobol
  samples: 2
  factors: {noise_px: [0.0, 1.0], gain: [1.0, 3.0]}
  bootstrap: 20
  outputs: [converged, peak_speed_m_s, peak_torque_Nm]
"""


def _worker(root: Path, name: str, text: str, stop_after: int) -> _jobs.Job:
    """tests/_study_worker.py on ``text`` in its own process (tests/_jobs.py's
    Job, sharing the session's persistent compilation cache)."""
    root.mkdir(parents=True, exist_ok=True)
    (root / f"{name}.yaml").write_text(text)
    spec = _jobs.Spec(
        name,
        ("test_gsa.py",),
        lambda job: [("tests._study_worker", root / f"{name}.yaml", job.out, stop_after)],
    )
    job = _jobs.Job(spec, root)
    job._start(jax.config.jax_compilation_cache_dir)
    return job.wait_started()


@pytest.fixture(scope="module")
def workers(tmp_path_factory):
    """The camera study killed part way (it idles after two chunks) and the arm
    run, each in its own process, started together (their compiles use both
    cores)."""
    root = tmp_path_factory.mktemp("gsa-jobs")
    jobs = {"camera": _worker(root, "camera", CAMERA_YAML, 2), "arm": _worker(root, "arm", ARM_YAML, 0)}
    yield root, jobs
    for job in jobs.values():
        job.kill()


def test_sobol_study_resumes_after_a_kill_to_the_same_indices(workers, tmp_path):
    """``jaxservo study`` finishes the study that a SIGKILL stopped after two of its
    six chunks (running only the other four), and its table and indices equal
    those of an uninterrupted run; the files say what the indices are."""
    root, jobs = workers
    job = jobs["camera"]
    cfg = cfgmod.load(StudyConfig, root / "camera.yaml")
    assert cfg.n_episodes == 48 and n_chunks(cfg) == 6
    deadline = time.time() + 1800
    while len(list(job.out.glob("chunks/*.parquet"))) < 2:
        assert job.proc.poll() is None and time.time() < deadline, job.tail()
        time.sleep(0.05)
    os.kill(job.proc.pid, signal.SIGKILL)
    job.proc.wait()
    assert sorted(p.name for p in (job.out / "chunks").iterdir()) == [
        chunk_path(job.out, k).name for k in range(2)
    ]
    stamps = {k: chunk_path(job.out, k).stat().st_mtime_ns for k in range(2)}
    out = stdio.StringIO()
    with mock.patch("jaxservo.runtime.configure_jax", lambda *a, **k: None), contextlib.redirect_stdout(out):
        rc = main(["study", str(root / "camera.yaml"), "--out", str(job.out), "--no-progress"])
    assert rc == 0, out.getvalue()
    assert "a sobol design of 4 factors, 8 samples" in out.getvalue() and "indices:" in out.getvalue()
    assert {k: chunk_path(job.out, k).stat().st_mtime_ns for k in range(2)} == stamps  # not run again
    run_study(cfg, tmp_path / "ref", progress=False)
    got, ref = (pd.read_parquet(p / "episodes.parquet") for p in (job.out, tmp_path / "ref"))
    pd.testing.assert_frame_equal(got, ref, check_exact=True)
    indices = json.loads((job.out / "indices.json").read_text())
    assert indices == json.loads((tmp_path / "ref" / "indices.json").read_text())
    # The table: one row per design row, its sampled values, the shared draws.
    X, draws = design_rows(cfg.design)
    assert len(got) == 48 and list(got["episode"]) == list(range(48))
    np.testing.assert_array_equal(got["pose"], draws)
    np.testing.assert_array_equal(got[["noise_px", "focal_error", "gain", "latency_prob"]].to_numpy(), X)
    assert (got["gain_l0"] == got["gain"]).all() and set(got["latency_frames"]) == {0, 1}
    first = got.groupby("pose")[["offset_x_m", "initial_rotation_deg"]].nunique()
    assert (first == 1).all().all()  # rows of one draw start from one pose
    cols = json.loads((job.out / "columns.json").read_text())
    assert {"gain", "latency_prob", "pose"} <= set(cols)
    # The indices of each output, with intervals, in JSON, CSV and a figure.
    assert indices["method"] == "sobol" and set(indices["outputs"]) == set(cfg.design.outputs)
    for r in indices["outputs"].values():
        assert r["names"] == ["noise_px", "focal_error", "gain", "latency_prob"] and r["n"] == 48
        if r["note"] is None:
            assert all(np.isfinite(r[k]).all() for k in ("S1", "S1_conf", "ST", "ST_conf"))
    csv = pd.read_csv(job.out / "indices.csv")
    assert len(csv) == 4 * len(cfg.design.outputs) and {"output", "factor", "S1", "ST_conf"} <= set(csv)
    assert (job.out / "sensitivity_indices.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((job.out / "summary.json").read_text())
    assert summary["design"] == "sobol" and summary["episodes"] == 48 and summary["failed"] == []
    # report.html: the config, the design, each output's indices as in indices.csv, the figure.
    text = _check_design_report(job.out, indices)
    assert f"name: {cfg.name}" in text and "N = 8 base samples" in text


#: A small Morris study on the camera: 5 factors, 8 trajectories = 48 episodes of
#: 3 s in 6 chunks of 8: the shapes, scenario, poses and seed of CAMERA_YAML (the
#: same episode program: its compile is cached), another design.
MORRIS_YAML = """
name: gsa-camera-morris
backend: camera
scenario: {duration: 3.0}
poses: {offset_xy_m: 0.03, offset_z_m: [-0.1, -0.02], tilt_deg: 8.0, roll_deg: [-30.0, 30.0]}
rounding: [false]
chunk_size: 8
seed: 3
design:
  method: morris
  samples: 8
  levels: 4
  factors:
    noise_px: [0.0, 1.0]
    focal_error: [-0.1, 0.1]
    hand_eye_mm: [0.0, 10.0]
    gain: [1.0, 3.0]
    latency_prob: [0.0, 1.0]
  seed: 2
  bootstrap: 50
"""
MORRIS_KEYS = ("mu", "mu_star", "mu_star_conf", "sigma", "sigma_conf")
#: Agreement of the indices with the elementary effects recomputed from the
#: table (the same numbers, summed in another order).
RECOMPUTE_RTOL = 1e-9


def _table_effects(X: np.ndarray, y: np.ndarray, bounds: dict) -> np.ndarray:
    """Elementary effects (D, r) from a Morris table, by hand: each step of a
    trajectory moves one factor; its effect is the output's change over the
    factor's change, in units of the factor's range (not through the grid's delta)."""
    D = X.shape[1]
    lo, hi = np.array(list(bounds.values())).T
    U = ((X - lo) / (hi - lo)).reshape(-1, D + 1, D)
    dy = np.diff(y.reshape(-1, D + 1), axis=1)
    ee = np.full((D, U.shape[0]), np.nan)
    for t in range(U.shape[0]):
        for k in range(D):
            du = U[t, k + 1] - U[t, k]
            i = int(np.argmax(np.abs(du)))
            ee[i, t] = dy[t, k] / du[i]
    return ee


def test_morris_study_on_the_camera(tmp_path):
    """``js.run_study`` of a Morris design writes the table (one row per design
    row, its sampled values, a trajectory's rows on one draw), indices.json /
    .csv / .txt and the figure; each output's mu, mu*, sigma and their
    half-widths are finite (or, for a constant output, NaN with a note), are
    those of the elementary effects recomputed from the table (RECOMPUTE_RTOL),
    and the gain moves the peak speed (mu* above its interval's half-width)."""
    import jaxservo as js

    path = tmp_path / "morris.yaml"
    path.write_text(MORRIS_YAML)
    cfg = cfgmod.load(StudyConfig, path)
    d = cfg.design
    bounds = d.factors.bounds()
    names = ["noise_px", "focal_error", "hand_eye_mm", "gain", "latency_prob"]
    assert list(bounds) == names and cfg.n_episodes == 48 and n_chunks(cfg) == 6
    out = tmp_path / "out"
    summary = js.run_study(cfg, out, progress=False)
    assert summary["design"] == "morris" and summary["episodes"] == 48 and summary["failed"] == []
    assert summary["figures"] == ["sensitivity_indices.png"]
    for name in ("config.yaml", "episodes.parquet", "columns.json", "summary.json", "indices.txt"):
        assert (out / name).is_file(), name
    assert len(list((out / "chunks").glob("*.parquet"))) == 6
    assert (out / "sensitivity_indices.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The table: the design's rows in order, a trajectory's rows from one draw.
    df = pd.read_parquet(out / "episodes.parquet")
    X, draws = design_rows(d)
    assert len(df) == 48 and list(df["episode"]) == list(range(48))
    np.testing.assert_array_equal(df["pose"], np.repeat(np.arange(8), 6))
    np.testing.assert_array_equal(df["pose"], draws)
    np.testing.assert_array_equal(df[names].to_numpy(), X)
    assert (df.groupby("pose")[["offset_x_m", "initial_rotation_deg"]].nunique() == 1).all().all()
    # The indices, for every output.
    indices = json.loads((out / "indices.json").read_text())
    assert indices["method"] == "morris" and indices["samples"] == 8 and indices["episodes"] == 48
    assert indices["factors"] == {k: list(v) for k, v in bounds.items()}
    outputs = indices["outputs"]
    assert list(outputs) == list(d.outputs)
    for output, r in outputs.items():
        assert r["names"] == names and r["n"] == 48, output
        if r["note"] is not None:  # a constant output: NaN (null) indices that say why
            assert "constant" in r["note"] and all(r[k] == [None] * 5 for k in MORRIS_KEYS), (output, r)
            continue
        v = {k: np.array(r[k], np.float64) for k in MORRIS_KEYS}
        assert all(np.isfinite(x).all() for x in v.values()), (output, r)
        assert np.all(v["mu_star"] >= np.abs(v["mu"]) - 1e-12 * np.abs(v["mu"]).max()), (output, r)
        assert all((v[k] >= 0).all() for k in ("mu_star", "sigma", "mu_star_conf", "sigma_conf"))
        y = df[output].to_numpy(np.float64)
        if output == "settling_time_s":  # never settled: censored at the horizon
            y = np.where(np.isinf(y), cfg.scenario.duration, y)
        ee = _table_effects(X, y, bounds)
        assert np.isfinite(ee).all()
        np.testing.assert_allclose(v["mu"], ee.mean(axis=1), rtol=RECOMPUTE_RTOL, atol=1e-12)
        np.testing.assert_allclose(v["mu_star"], np.abs(ee).mean(axis=1), rtol=RECOMPUTE_RTOL, atol=1e-12)
        np.testing.assert_allclose(v["sigma"], ee.std(axis=1, ddof=1), rtol=RECOMPUTE_RTOL, atol=1e-12)
    speed = outputs["peak_speed_m_s"]
    assert speed["note"] is None
    g = names.index("gain")
    assert speed["mu_star"][g] > speed["mu_star_conf"][g] > 0, speed
    csv = pd.read_csv(out / "indices.csv")
    assert len(csv) == 5 * len(d.outputs) and {"output", "factor", *MORRIS_KEYS} <= set(csv)
    assert "mu_star" in (out / "indices.txt").read_text()
    text = _check_design_report(out, indices)  # report.html: design, indices as in indices.csv, figure
    assert f"name: {cfg.name}" in text and "r = 8 trajectories on 4 levels" in text


def test_tiny_arm_sobol_run(workers):
    """The arm backend runs a design too: its torque columns are filled and a
    constant output (nothing converges in 0.2 s) has NaN indices and says why."""
    root, jobs = workers
    job = jobs["arm"].wait()
    df = pd.read_parquet(job.out / "episodes.parquet")
    assert len(df) == 8 and df["start_ok"].all() and (df["peak_torque_Nm"] > 0).all()
    indices = json.loads((job.out / "indices.json").read_text())["outputs"]
    assert "constant" in indices["converged"]["note"] and indices["converged"]["S1"] == [None, None]
    for name in ("peak_speed_m_s", "peak_torque_Nm"):
        assert indices[name]["note"] is None and len(indices[name]["ST"]) == 2
    assert (job.out / "sensitivity_indices.png").stat().st_size > 10_000
