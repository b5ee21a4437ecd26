"""Gain tuning through the rollout: parameters, configs, the masked gradient
against finite differences and forward mode, the command end to end (tuned loss
against the grid search, random search and CMA-ES with the cost accounting,
resume), float32, and the arm's gradient (background job)."""

from __future__ import annotations

import dataclasses
import json

import jax.numpy as jnp
import numpy as np
import pytest
import yaml
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from jaxservo import config
from jaxservo.cli import main as cli_main
from jaxservo.config import ConfigError
from jaxservo.tune import (
    EpisodeResult,
    TuneConfig,
    gains,
    grid_points,
    initial_params,
    masked_mean,
    param_names,
    quantities,
    search_box,
    tuned_scenario,
    values,
)
from jaxservo.tune_baselines import budget_points, cma_generations_done, random_points, run_cma
from jaxservo.tune_runner import Compiled, TuneError, compiled, run_tune, setup, train
from tests import _jobs
from tests._tune_configs import CAMERA, LOOP, with_fixed_poses

#: The second tier (pyproject.toml): see the README's test commands.
pytestmark = pytest.mark.tier2

#: Relative agreement the issue asks of the gradient and central differences (float64).
FD_RTOL = 1e-3
#: Reverse and forward mode compute the same derivative: agreement to rounding.
MODE_RTOL = 1e-8
#: The straight-through gradient with integer pixels against the exact pixels' one.
STE_RTOL = 0.1
#: float32 against float64 on the same 3 s camera episodes: losses and gradients.
F32_LOSS_RTOL = 1e-3
F32_RTOL = 2e-2


@pytest.fixture(scope="module")
def cam():
    cfg = config.from_dict(TuneConfig, CAMERA)
    sc, batch, heldout = setup(cfg)
    return cfg, sc, batch


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def test_config_errors_name_the_field():
    def err(d):
        with pytest.raises(ConfigError) as e:
            config.from_dict(TuneConfig, d)
        return e.value.field

    assert err({"gain_form": "adaptive"}) == "scenario.gain.l0"  # the default gain is constant
    assert err({"scenario": {"gain": {"l0": 1.0, "linf": 0.5}}}) == "scenario.gain.l0"  # not constant
    assert err({"backend": "camera", "tune_pi": "scale"}) == "tune_pi"
    assert err({"optimizer": {"name": "adamax2"}}) == "optimizer.name"
    assert err({"optimizer": {"learning_rate": 0.0}}) == "optimizer.learning_rate"
    assert err({"grid": {"points": 1}}) == "grid.points"
    assert err({"tune_pi": "per_joint"}) == "grid.points"  # 5^13 grid points
    assert err({"scenario": {"joint_limits": True}}) == "scenario.joint_limits"
    assert err({"loss": {"image_margin_px": 0.0}}) == "loss.image_margin_px"
    assert err({"train_episodes": 0}) == "train_episodes"
    assert err({"gradient": "backward"}) == "gradient"
    assert err({"baselines": {"cma_sigma0": 0.0}}) == "baselines.cma_sigma0"
    assert err({"baselines": {"cma_popsize": 1}}) == "baselines.cma_popsize"
    assert err({"baselines": {"seed": -1}}) == "baselines.seed"
    assert err({"scenario": {"dtype": "float32"}}) == "scenario.depth_method"  # see test_float32_...
    config.from_dict(TuneConfig, {"scenario": {"dtype": "float32", "depth_method": "refine"}})


def test_parameters_round_trip():
    """theta of the scenario's gains gives back those gains; every parameter is a
    log, so any theta gives positive gains with l0 > linf."""
    adaptive = config.from_dict(TuneConfig, CAMERA)
    g = gains(adaptive, jnp.asarray(initial_params(adaptive)))
    assert np.allclose([g.vision.l0, g.vision.linf, g.vision.l0_slope], [1.0, 0.4, 2.0], rtol=1e-14)
    assert tuned_scenario(adaptive, initial_params(adaptive)) == adaptive.scenario
    per_joint = config.from_dict(TuneConfig, {"tune_pi": "per_joint", "grid": {"points": 0}})
    assert len(param_names(per_joint)) == 13
    g = gains(per_joint, jnp.asarray(initial_params(per_joint)))
    np.testing.assert_allclose(g.pi.kp, per_joint.scenario.kp, rtol=1e-14)
    np.testing.assert_allclose(g.pi.ki, per_joint.scenario.ki, rtol=1e-14)
    g = gains(adaptive, jnp.asarray([-30.0, -30.0, 5.0]))
    assert float(g.vision.l0) > float(g.vision.linf) > 0
    scale = config.from_dict(TuneConfig, {"tune_pi": "scale"})
    g = gains(scale, jnp.asarray([0.0, np.log(2.0), np.log(0.5)]))
    np.testing.assert_allclose(g.pi.kp, 2.0 * np.asarray(scale.scenario.kp), rtol=1e-14)
    np.testing.assert_allclose(g.pi.ki, 0.5 * np.asarray(scale.scenario.ki), rtol=1e-14)
    pts = grid_points(adaptive)
    assert pts.shape == (27, 3)
    np.testing.assert_allclose(pts[13], initial_params(adaptive), rtol=1e-14)  # the centre
    np.testing.assert_allclose(np.exp(pts.max(0) - pts.min(0)), 4.0, rtol=1e-12)  # span 2 either way


def test_masked_mean():
    losses = jnp.asarray([1.0, jnp.nan, 3.0, 5.0])
    grads = jnp.asarray([[1.0, 2.0], [0.0, 0.0], [3.0, jnp.inf], [5.0, 6.0]])
    ok = jnp.asarray([True, True, True, False])
    loss, grad, used = masked_mean(losses, grads, ok)
    assert used.tolist() == [True, False, False, False]
    assert float(loss) == 1.0 and grad.tolist() == [1.0, 2.0]
    loss, grad, used = masked_mean(losses, grads, jnp.zeros(4, bool))
    assert np.isnan(float(loss)) and grad.tolist() == [0.0, 0.0] and not bool(used.any())


def test_baselines_search_the_box_with_exact_budgets():
    """Random search and CMA-ES (NumPy, a quadratic objective, no rollout) at 13
    parameters (per_joint, where the grid is refused): seeded, inside the grid's
    box, as many points or whole generations as the budget pays for."""
    cfg = {"tune_pi": "per_joint", "grid": {"points": 0}, "baselines": {"cma_popsize": None}}
    cfg = config.from_dict(TuneConfig, cfg)
    lo, hi = search_box(cfg)
    assert lo.shape == (13,)
    np.testing.assert_allclose(hi - lo, 2 * np.log(cfg.grid.span), rtol=1e-14)
    pts = random_points(cfg, 50)
    assert pts.shape == (50, 13) and np.all((pts >= lo) & (pts <= hi))
    np.testing.assert_array_equal(random_points(cfg, 20), pts[:20])  # a longer run extends it
    assert budget_points(99.9, 10) == 9 and budget_points(100.0, 10) == 10 and budget_points(3.0, 10) == 1
    target = lo + 0.3 * (hi - lo)
    calls = []

    def evaluate(X):
        calls.append(len(X))
        return np.sum((X - target) ** 2, axis=1)

    res = run_cma(cfg, evaluate, budget_episodes=16 * 11 * 12 + 5, episodes=16)
    assert res["popsize"] == 11 and res["generations"] == 12 and calls == [11] * 12  # 4 + floor(3 ln 13)
    assert res["thetas"].shape == (132, 13) and np.all((res["thetas"] >= lo) & (res["thetas"] <= hi))
    f0 = float(np.sum((initial_params(cfg) - target) ** 2))
    assert res["losses"].min() < f0
    states = []
    again = run_cma(
        cfg,
        lambda X: np.sum((X - target) ** 2, axis=1),
        16 * 11 * 12 + 5,
        16,
        on_generation=lambda state, g: states.append((g, state)),
    )
    np.testing.assert_array_equal(again["thetas"], res["thetas"])  # seeded
    assert [g for g, _ in states] == list(range(12))
    # Stopped after generation 4 and resumed from its saved state: the same candidates.
    calls.clear()
    resumed = run_cma(cfg, evaluate, 16 * 11 * 12 + 5, 16, state=states[4][1])
    assert calls == [11] * 7 and cma_generations_done(states[4][1]) == 5
    np.testing.assert_array_equal(resumed["thetas"], res["thetas"])
    np.testing.assert_array_equal(resumed["generation"], np.repeat(np.arange(12), 11))
    # A smaller budget on resume keeps what it ran up to that budget.
    short = run_cma(cfg, evaluate, 16 * 11 * 3, 16, state=states[4][1])
    assert short["generations"] == 3 and short["thetas"].shape == (33, 13)
    np.testing.assert_array_equal(short["thetas"], res["thetas"][:33])
    # The state is plain arrays (no pickle is ever loaded), and one that does not
    # replay (a candidate changed) is refused, not followed.
    import io
    import pickle

    z = dict(np.load(io.BytesIO(states[4][1]), allow_pickle=False))
    assert sorted(z) == ["losses", "thetas"] and z["thetas"].shape == (5, 11, 13)
    z["thetas"][2, 0, 0] += 1e-9
    buf = io.BytesIO()
    np.savez(buf, **z)
    with pytest.raises(ValueError, match="does not replay at generation 2"):
        run_cma(cfg, evaluate, 16 * 11 * 12 + 5, 16, state=buf.getvalue())
    with pytest.raises(ValueError, match="allow_pickle"):
        cma_generations_done(pickle.dumps({"thetas": 1}))


def test_gradient_matches_finite_differences_and_forward_mode(cam):
    """float64, real pixels, no noise: the reverse-mode gradient through the
    rollout (with per-step remat) agrees with central differences of the loss and,
    episode by episode, with forward mode (jax.jacfwd, a background process)."""
    cfg, sc, batch = cam
    th = jnp.asarray(initial_params(cfg))
    ev = compiled(cfg).grad(sc, th, batch)
    assert bool(ev.used.all()) and np.all(np.isfinite(np.asarray(ev.grads)))
    terms_fn = compiled(cfg).terms  # the forward batch the command evaluates with (one compile)
    f = lambda th: jnp.mean(terms_fn(sc, th, batch).loss)  # noqa: E731
    h = 1e-5
    fd = np.asarray([(f(th.at[i].add(h)) - f(th.at[i].add(-h))) / (2 * h) for i in range(th.shape[0])])
    assert abs(float(ev.loss) - float(f(th))) < 1e-12
    assert _rel(ev.grad, fd) < FD_RTOL, (ev.grad, fd)
    res = _jobs.get("tune-fwd").json()  # the same config with gradient: forward, in its own process
    assert res["x64"] and all(res["used"])
    assert _rel(res["grads"], ev.grads) < MODE_RTOL


def test_rounding_passes_a_straight_through_gradient(cam):
    """With integer pixels the loss is piecewise constant in the gains between
    pixel flips; the straight-through gradient is finite and follows the exact
    pixels' gradient (rounding moves each measurement by at most half a pixel)."""
    cfg, sc, batch = cam
    th = jnp.asarray(initial_params(cfg))
    grad_fn = compiled(cfg).grad
    rounded = batch._replace(
        episodes=batch.episodes._replace(rounding=jnp.ones_like(batch.episodes.rounding))
    )
    ev, ev_r = grad_fn(sc, th, batch), grad_fn(sc, th, rounded)
    assert bool(ev_r.used.all()) and np.all(np.isfinite(np.asarray(ev_r.grads)))
    assert float(ev_r.loss) != float(ev.loss)  # the images were rounded
    assert _rel(ev_r.grad, ev.grad) < STE_RTOL, (ev_r.grad, ev.grad)


def test_non_finite_episode_is_masked_and_reported(cam):
    """An episode whose rollout is not finite (a NaN initial pose) is left out of
    the mean and the gradient, which equal those of the other episodes."""
    cfg, sc, batch = cam
    th = jnp.asarray(initial_params(cfg))
    grad_fn = compiled(cfg).grad
    ev = grad_fn(sc, th, batch)
    bad = batch._replace(episodes=batch.episodes._replace(t_w_c=batch.episodes.t_w_c.at[1].set(jnp.nan)))
    ev_bad = grad_fn(sc, th, bad)
    assert ev_bad.used.tolist() == [True, False, True, True]
    keep = np.asarray([0, 2, 3])
    np.testing.assert_allclose(
        float(ev_bad.loss), float(np.mean(np.asarray(ev.terms.loss)[keep])), rtol=1e-14
    )
    np.testing.assert_allclose(ev_bad.grad, np.mean(np.asarray(ev.grads)[keep], axis=0), rtol=1e-12)


def test_tune_command_beats_grid_and_resumes(tmp_path, cam):
    """``jaxservo tune`` end to end on the camera backend: Adam lowers the
    training loss below the initial one and below the best point of a 3 x 3 x 3
    grid over the same parameters; the tuned gains win on the held-out
    scenarios (the tuned gains chosen on the held-out loss every 4 steps); random
    search and CMA-ES ran with the gradient's measured budget;
    the cost accounting is consistent (equivalents = wall time over the measured
    forward-episode time, exact episode counts); the files are there. A run
    interrupted after step 3 and started again gives the same history."""
    cfg, _, _ = cam
    path = tmp_path / "tune.yaml"
    path.write_text(yaml.safe_dump(config.to_dict(cfg)))
    out = tmp_path / "full"
    assert cli_main(["tune", str(path), "--out", str(out), "--no-progress"]) == 0
    # Every step of the command ran the one program a notebook gets from
    # compiled(cfg).grad with jnp.asarray(theta) (the earlier tests' calls): an
    # optimizer output passed as is would carry its sharding into a second one.
    assert compiled(cfg).grad._cache_size() == 1
    s = json.loads((out / "summary.json").read_text())
    assert s["tuned_beats_grid"] is True
    assert s["train_loss_tuned"] < s["grid_best_train_loss"] <= s["train_loss_initial"]
    r = s["rollouts"]
    assert r["grid_points"] == 27
    _check_costs(cfg, s, out)
    held = {row["gains"]: row for row in s["heldout"]}
    assert held["tuned"]["loss"] < held["initial"]["loss"]
    assert s["episodes_masked_max"] == 0
    for f in ("config.yaml", "history.csv", "grid.csv", "tuned.yaml", "evaluation.txt", "loss_curve.png"):
        assert (out / f).exists(), f
    assert (out / "loss_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    tuned = config.from_dict(type(cfg.scenario), yaml.safe_load((out / "tuned.yaml").read_text()))
    assert tuned.gain.l0 == pytest.approx(s["gains_tuned"]["gain"]["l0"])

    class Stop(Exception):
        pass

    def stop_at_3(k):
        if k == 3:
            raise Stop

    part = tmp_path / "part"
    with pytest.raises(Stop):
        run_tune(cfg, part, progress=False, on_step=stop_at_3)
    assert not (part / "summary.json").exists()
    s2 = run_tune(cfg, part, progress=False)
    import pandas as pd

    a, b = pd.read_csv(out / "history.csv"), pd.read_csv(part / "history.csv")
    timing = ["seconds", "compiled", "heldout_seconds", "heldout_compile_s"]
    pd.testing.assert_frame_equal(a.drop(columns=timing), b.drop(columns=timing), rtol=1e-13)
    assert s2["train_loss_tuned"] == pytest.approx(s["train_loss_tuned"], rel=1e-13)
    other = dataclasses.replace(cfg, seed=4)
    with pytest.raises(Exception, match="another config"):
        run_tune(other, part, progress=False)


def _check_costs(cfg, s, out):
    """The structure and consistency of summary.json's cost accounting (no timing thresholds)."""
    import pandas as pd

    E, B = cfg.train_episodes, cfg.grid.batch
    c = s["cost"]
    fe = c["forward_episode_s"]
    assert fe > 0 and fe == pytest.approx(c["forward_points_s"] / (B * E), rel=1e-12)
    assert c["gradient_episode_s"] == pytest.approx(c["gradient_batch_s"] / E, rel=1e-12)
    assert c["gradient_over_forward_episode"] == pytest.approx(c["gradient_episode_s"] / fe, rel=1e-12)
    assert c["gradient_over_forward"] == pytest.approx(
        c["gradient_batch_s"] / c["forward_batch_s"], rel=1e-12
    )
    m = c["methods"]
    assert set(m) == {"gradient", "grid", "random_search", "cma"}
    for k, v in m.items():
        assert v["wall_s"] >= 0 and v["compile_s"] >= 0, k
        assert v["forward_equivalents"] == pytest.approx(v["wall_s"] / fe, rel=1e-12), k
    g = m["gradient"]
    assert g["steps"] == cfg.optimizer.steps
    n_held = len(range(0, cfg.optimizer.steps, cfg.heldout_every)) + 1  # and the last theta
    assert g["heldout_evaluations"] == n_held
    assert g["gradient_episodes"] == cfg.optimizer.steps * E
    assert g["forward_episodes"] == E + n_held * cfg.heldout_episodes
    budget = c["budget_forward_equivalents"]
    assert budget == pytest.approx(g["forward_equivalents"], rel=1e-12)
    assert m["grid"]["forward_episodes"] == 27 * E and m["grid"]["gradient_episodes"] == 0
    n_rs = budget_points(budget, E)
    assert m["random_search"]["points"] == n_rs and m["random_search"]["forward_episodes"] == n_rs * E
    cm = m["cma"]
    assert cm["popsize"] == cfg.baselines.cma_popsize == B  # shares the grid's compiled program
    assert cm["generations"] == budget_points(budget, cm["popsize"] * E)
    assert cm["points"] == cm["generations"] * cm["popsize"] and cm["forward_episodes"] == cm["points"] * E
    lo, hi = search_box(cfg)
    for name, method in (("random_search.csv", "random_search"), ("cma.csv", "cma")):
        df = pd.read_csv(out / name)
        th = df[list(param_names(cfg))].to_numpy()
        assert len(df) == m[method]["points"] and np.all((th >= lo - 1e-12) & (th <= hi + 1e-12))
        assert s["baseline_best"][method]["train_loss"] == pytest.approx(df["loss"].min(), rel=1e-12)
        assert df["seconds"].sum() == pytest.approx(m[method]["wall_s"], rel=1e-9)
    table = {row["method"]: row for row in s["methods"]}
    assert list(table) == ["initial", "gradient", "grid", "random_search", "cma"]
    held = {row["gains"]: row["loss"] for row in s["heldout"]}
    names = {"gradient": "tuned", "grid": "grid_best", "random_search": "random_best", "cma": "cma_best"}
    for k, row in table.items():
        assert np.isfinite(row["train_loss"]) and row["heldout_loss"] == held[names.get(k, k)]
        if k != "initial":
            assert row["forward_equivalents"] == m[k]["forward_equivalents"]
    text = (out / "evaluation.txt").read_text()
    assert "fwd-equiv" in text and all(k in text for k in table)
    h = pd.read_csv(out / "history.csv")  # the gains in natural units next to theta
    np.testing.assert_allclose(h["linf"], np.exp(h["log_linf"]), rtol=1e-12)
    np.testing.assert_allclose(h["l0"], h["linf"] + np.exp(h["log_l0_minus_linf"]), rtol=1e-12)
    np.testing.assert_allclose(h["l0_slope"], np.exp(h["log_l0_slope"]), rtol=1e-12)
    held_steps = h.index[np.isfinite(h["heldout_loss"])].tolist()
    assert held_steps == list(range(0, cfg.optimizer.steps, cfg.heldout_every))
    assert s["tuned_selected_on"].startswith("held-out loss")
    if s["tuned_step"] < len(h):
        assert h["heldout_loss"][s["tuned_step"]] == pytest.approx(held["tuned"], rel=1e-12)


def test_float32_gradient_matches_float64(cam):
    """The camera tuning gradient in float32 (x64 off, its own process) is finite
    and follows the float64 one, episode by episode, from the same initial poses.
    (With the two-triplet solver, depth_method 'paper', two of these four
    float32 gradients were off by 80-100 % while the losses agreed to 1e-5: the
    P3P derivative near fronto-parallel views; TuneConfig refuses that combination.)"""
    cfg, sc, batch = cam
    res = _jobs.get("tune-f32").json()
    assert res["dtype"] == "float32" and not res["x64"]
    assert all(res["used"]) and np.all(np.isfinite(res["grads"]))
    ev = compiled(cfg).grad(sc, jnp.asarray(initial_params(cfg)), with_fixed_poses(sc, batch))
    np.testing.assert_allclose(res["losses"], ev.terms.loss, rtol=F32_LOSS_RTOL)
    for g32, g64 in zip(res["grads"], np.asarray(ev.grads), strict=True):
        assert _rel(g32, g64) < F32_RTOL, (g32, g64)


def test_arm_gradient_matches_finite_differences():
    """Through the MJX arm (0.5 s at 1 kHz, two episodes, float64): the
    reverse-mode gradient with per-frame remat with respect to the vision gain and
    the PI scale factors agrees with central differences."""
    res = _jobs.get("tune-arm").json()
    assert res["x64"] and all(res["used"])
    assert _rel(res["grad"], res["fd"]) < FD_RTOL, (res["grad"], res["fd"])
    assert all(abs(g) > 0 for g in res["grad"])  # every parameter moves the loss


# --- loop values, bounds, a user-supplied loss, early stopping ---------------------


def _quantity_ratio(cfg, theta) -> dict:
    q = dict(quantities(cfg))
    return {k: float(v) / q[k] for k, v in values(cfg, jnp.asarray(theta)).items()}


def test_bounds_hold_by_reparameterisation():
    """A bounded quantity stays inside its bounds for any theta, even far out; the
    initial theta gives back the initial values; the search box (grid, random
    search, CMA-ES) lies inside the bounds; jacfwd of the map matches central
    differences."""
    cfg = config.from_dict(TuneConfig, LOOP)
    assert param_names(cfg) == (
        "bounded_log_lambda",
        "log_continuity_rate",
        "bounded_log_v_max",
        "log_w_max_deg",
    )
    th0 = initial_params(cfg)
    for k, r in _quantity_ratio(cfg, th0).items():
        assert r == pytest.approx(1.0, rel=1e-12), k
    rng = np.random.default_rng(0)
    for th in rng.normal(0.0, 50.0, size=(64, 4)):
        v = values(cfg, jnp.asarray(th))
        assert 0.5 <= float(v["lambda"]) <= 4.0 and 0.0 < float(v["v_max"]) <= 0.08
    lo, hi = search_box(cfg)
    for corner in (lo, hi):
        v = values(cfg, jnp.asarray(corner))
        assert 0.5 < float(v["lambda"]) < 4.0 and float(v["v_max"]) < 0.08
    assert float(values(cfg, jnp.asarray(hi))["v_max"]) == pytest.approx(0.08 * np.exp(-1e-3), rel=1e-9)
    import jax

    f = lambda th: jnp.log(jnp.stack(list(values(cfg, th).values())))  # noqa: E731
    J = np.asarray(jax.jacfwd(f)(jnp.asarray(th0)))
    h = 1e-6
    fd = np.stack(
        [(f(jnp.asarray(th0).at[i].add(h)) - f(jnp.asarray(th0).at[i].add(-h))) / (2 * h) for i in range(4)],
        1,
    )
    np.testing.assert_allclose(J, fd, atol=1e-8)
    assert np.allclose(np.diag(J)[[1, 3]], 1.0) and np.all(np.diag(J) > 0)
    sc = tuned_scenario(cfg, th0)
    for f_ in ("continuity_rate", "v_max", "w_max_deg"):
        assert getattr(sc, f_) == pytest.approx(getattr(cfg.scenario, f_), rel=1e-12)


_VALID_BOUND = {"param": "lambda", "low": 0.5, "high": 4.0}


@settings(max_examples=60, deadline=None)
@given(
    kind=st.sampled_from(["param", "side", "order", "initial", "duplicate", "none", "also", "also_dup"]),
    x=st.one_of(
        st.floats(allow_nan=True, allow_infinity=True),
        st.floats(min_value=-10.0, max_value=10.0),
    ),
    name=st.text(min_size=1, max_size=12),
)
def test_bad_bounds_and_loop_values_name_their_field(kind, x, name):
    """Generated bad bounds and also_tune entries: each is a ConfigError naming
    the entry's field, never a traceback or a silent NaN downstream."""
    b = dict(_VALID_BOUND)
    d = {**LOOP, "bounds": [b]}
    if kind == "param":
        assume(name not in dict(quantities(config.from_dict(TuneConfig, LOOP))))
        b["param"], want = name, "bounds[0].param"
    elif kind == "side":  # not a positive finite number
        assume(not (np.isfinite(x) and x > 0))
        b["low"], want = x, "bounds[0].low"
    elif kind == "order":  # high at or below low
        assume(np.isfinite(x) and 0 < x <= 0.5)
        b["high"], want = x, "bounds[0].high"
    elif kind == "initial":  # the initial value 1.0 outside (low, high)
        assume(np.isfinite(x) and 1.0 <= x < 3.0)
        b["low"], want = x, "bounds[0].low"
    elif kind == "duplicate":
        d["bounds"], want = [b, dict(b)], "bounds[1].param"
    elif kind == "none":
        b["low"], b["high"], want = None, None, "bounds[0].low"
    elif kind == "also":
        assume(name not in ("continuity_rate", "v_max", "w_max_deg", "damping_max"))
        d["also_tune"], want = ["v_max", name], "also_tune[1]"
    else:
        d["also_tune"], want = ["v_max", "v_max"], "also_tune[1]"
    with pytest.raises(ConfigError) as e:
        config.from_dict(TuneConfig, d)
    assert e.value.field == want, (kind, str(e.value))


def test_loop_value_rules_name_their_field():
    base = {**LOOP, "bounds": []}
    no_mu = {**base, "scenario": {**LOOP["scenario"], "continuity_rate": None}}
    for d, want in (
        ({**base, "also_tune": ["damping_max"]}, "also_tune[0]"),  # camera: no Jacobian
        (no_mu, "also_tune[0]"),  # continuity_rate tuned from null
        ({**base, "heldout_every": 0}, "early_stop"),  # early stopping needs the held-out loss
    ):
        with pytest.raises(ConfigError) as e:
            config.from_dict(TuneConfig, d)
        assert e.value.field == want, str(e.value)
    arm = config.from_dict(TuneConfig, {"also_tune": ["damping_max", "v_max"], "grid": {"points": 0}})
    assert param_names(arm)[-2:] == ("log_damping_max", "log_v_max")
    assert dict(quantities(arm))["damping_max"] == arm.scenario.damping_max == 0.05


def _fake_fns(target_train: float, target_held: float) -> Compiled:
    """Compiled-shaped functions of a quadratic "rollout": the training loss
    sum((theta - target_train)^2), the held-out loss sum((theta - target_held)^2)."""
    import jax

    from jaxservo.tune import Evaluation, LossTerms

    def terms(th, B, target):
        loss = jnp.sum((th - target) ** 2) * jnp.ones(B)
        z = jnp.zeros(B)
        return LossTerms(loss, loss, z, z, z, z > 0, z, z)

    def grad(sc, th, batch):
        B = batch.ok.shape[0]
        t = terms(th, B, target_train)
        g = 2.0 * (th - target_train)
        return Evaluation(t.loss[0], g, batch.ok, t, jnp.broadcast_to(g, (B, th.shape[0])))

    held = jax.jit(lambda sc, th, batch: terms(th, batch.ok.shape[0], target_held))
    points = jax.jit(
        jax.vmap(lambda sc, th, batch: terms(th, batch.ok.shape[0], target_train), in_axes=(None, 0, None))
    )
    return Compiled(jax.jit(grad), held, points)


def test_early_stopping_stops_on_the_heldout_loss_and_stays_stopped(tmp_path, cam):
    """With the training optimum beyond the held-out one, the held-out loss falls
    and then rises: the loop stops after ``early_stop`` evaluations without a new
    best, and a resumed run stays stopped."""
    _, sc, batch = cam
    cfg = config.from_dict(
        TuneConfig,
        {
            **CAMERA,
            "optimizer": {"name": "sgd", "learning_rate": 0.1, "steps": 40, "schedule": "constant"},
            "heldout_every": 2,
            "early_stop": 3,
        },
    )
    th0 = initial_params(cfg)
    fns = _fake_fns(th0[0] + 3.0, th0[0] + 1.0)
    r = train(cfg, sc, batch, tmp_path, progress=False, heldout=batch, fns=fns)
    import pandas as pd

    h = pd.read_csv(tmp_path / "history.csv")
    held = h["heldout_loss"].to_numpy()
    evaluated = np.flatnonzero(np.isfinite(held))
    best = int(evaluated[np.argmin(held[evaluated])])
    assert r["stopped_early"] and len(h) < 40
    assert evaluated[-1] == len(h) - 1  # stopped right after an evaluation
    assert np.sum(evaluated > best) == 3 and np.all(held[evaluated[evaluated > best]] >= held[best])
    assert np.all(np.diff(held[evaluated[evaluated <= best]]) < 0)  # falling until the best
    again = train(cfg, sc, batch, tmp_path, progress=False, heldout=batch, fns=fns)
    assert again["stopped_early"] and len(again["rows"]) == len(h)


def _custom_loss(r: EpisodeResult):
    """A user's loss: the time integral of the mean squared pixel error of the
    exact image [px^2 s] / 1e3, plus the built-in velocity term."""
    e2 = jnp.mean(jnp.sum((r.history.uv_exact - r.uv_star[None]) ** 2, axis=-1), axis=-1)
    return jnp.sum(e2) * r.frame_dt / 1e3 + r.terms.velocity


def _other_loss(r: EpisodeResult):
    return r.terms.feature


def test_custom_loss_and_loop_values_through_run_tune(tmp_path):
    """The continuity rate and both saturation limits tuned with a bounded gain
    under a user-supplied loss: its gradient matches central differences; run_tune
    minimises it (history, baselines and held-out evaluation on the same loss),
    writes the loop values in natural units and the figures' data, and refuses
    to resume the folder with another loss, changing nothing."""
    cfg = config.from_dict(TuneConfig, LOOP)
    sc, batch, _ = setup(cfg)
    fns = compiled(cfg, _custom_loss)
    th = jnp.asarray(initial_params(cfg))
    ev = fns.grad(sc, th, batch)
    assert bool(ev.used.all())
    t = ev.terms
    builtin = t.feature + cfg.loss.velocity_weight * t.velocity + cfg.loss.image_weight * t.image
    assert not np.allclose(t.loss, builtin)  # the custom loss, not the built-in one
    f = lambda th: jnp.mean(fns.terms(sc, th, batch).loss)  # noqa: E731
    h = 1e-5
    fd = np.asarray([(f(th.at[i].add(h)) - f(th.at[i].add(-h))) / (2 * h) for i in range(th.shape[0])])
    assert np.all(np.abs(fd) > 0), fd  # every loop value acts on this loss (the twist saturates)
    assert _rel(ev.grad, fd) < FD_RTOL, (ev.grad, fd)

    out = tmp_path / "loop"
    s = run_tune(cfg, out, progress=False, loss_fn=_custom_loss)
    assert s["loss"] == "custom: tests.test_tune._custom_loss"
    import pandas as pd

    hist = pd.read_csv(out / "history.csv")
    assert hist["loss"][0] == pytest.approx(float(ev.loss), rel=1e-12)
    assert len(hist) == s["steps_run"] and s["stopped_early"] == (len(hist) < cfg.optimizer.steps)
    assert np.all((hist["lambda"] >= 0.5) & (hist["lambda"] <= 4.0) & (hist["v_max"] <= 0.08))
    np.testing.assert_allclose(hist["continuity_rate"], np.exp(hist["log_continuity_rate"]), rtol=1e-12)
    tuned = config.from_dict(type(cfg.scenario), yaml.safe_load((out / "tuned.yaml").read_text()))
    for k in ("continuity_rate", "v_max", "w_max_deg"):
        assert getattr(tuned, k) == pytest.approx(s["gains_tuned"][k], rel=1e-12)
    held = {r["gains"]: r for r in s["heldout"]}
    assert held["tuned"]["loss"] <= held["initial"]["loss"]
    rs = pd.read_csv(out / "random_search.csv")
    assert s["baseline_best"]["random_search"]["train_loss"] == pytest.approx(rs["loss"].min(), rel=1e-12)
    assert s["figures"] == ["loss_curve.png", "loss_terms.png", "gains.png", "spend.png"]
    for png in s["figures"]:
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png

    from jaxservo import plots

    rows = hist.to_dict("records")
    series = plots.tune_series(rows, rows[-1], dataclasses.asdict(cfg.loss), dict(quantities(cfg)))
    for k, ratio in series["quantities"].items():
        assert ratio[0] == pytest.approx(1.0, rel=1e-12), k
        np.testing.assert_allclose(ratio[:-1], hist[k] / dict(quantities(cfg))[k], rtol=1e-12)
    np.testing.assert_allclose(series["terms"]["velocity"][:-1], cfg.loss.velocity_weight * hist["velocity"])
    assert series["heldout"][0].tolist()[:-1] == list(range(len(hist)))
    # the spend curves (notebooks 03 and 05): the best loss so far against forward-episode equivalents
    curves, budget = plots.tune_spend(out, s)
    assert set(curves) == {"gradient", "random search", "CMA-ES"}
    assert budget == s["cost"]["budget_forward_equivalents"]
    fe = s["cost"]["forward_episode_s"]
    x, y = curves["gradient"]
    np.testing.assert_allclose(
        x, s["cost"]["gradient_batch_s"] / fe * np.arange(1, len(hist) + 1), rtol=1e-12
    )
    assert np.all(np.diff(y) <= 0) and y[-1] == pytest.approx(hist["loss"].min(), rel=1e-12)
    x, y = curves["random search"]
    assert y[-1] == pytest.approx(rs["loss"].min(), rel=1e-12)
    np.testing.assert_allclose(x[-1], rs["seconds"].sum() / fe, rtol=1e-12)

    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    with pytest.raises(TuneError, match="another loss"):
        run_tune(cfg, out, progress=False, loss_fn=_other_loss)
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


class _StopAfter:
    """A compiled function that raises ``_Stop`` at its ``n``-th call (a Ctrl-C
    between generations), with the jit's ``_cache_size``."""

    def __init__(self, fn, n):
        self.fn, self.n, self.calls = fn, n, 0

    def __call__(self, *args):
        if self.calls == self.n:
            raise _Stop
        self.calls += 1
        return self.fn(*args)

    def _cache_size(self):
        return self.fn._cache_size()


class _Stop(Exception):
    pass


def test_cma_search_resumes_from_its_last_generation(tmp_path, cam):
    """CMA-ES in the runner, stopped after its third generation and started
    again on the same folder: the same candidates and losses as an unbroken run,
    and the first three generations are not evaluated again."""
    from jaxservo.tune_runner import cma_search

    cfg, sc, batch = cam
    fns = _fake_fns(initial_params(cfg)[0] + 0.5, 0.0)
    budget = 9 * cfg.train_episodes * 6  # 6 generations of 9
    full = cma_search(cfg, sc, batch, tmp_path / "full", budget, progress=False, fns=fns)
    part = tmp_path / "part"
    part.mkdir()
    stopping = fns._replace(grid=_StopAfter(fns.grid, 3))
    with pytest.raises(_Stop):
        cma_search(cfg, sc, batch, part, budget, progress=False, fns=stopping)
    import pandas as pd

    assert len(pd.read_csv(part / "cma.csv")) == 27 and (part / "cma_state.npz").exists()
    counting = fns._replace(grid=_StopAfter(fns.grid, 10**6))
    resumed = cma_search(cfg, sc, batch, part, budget, progress=False, fns=counting)
    assert counting.grid.calls == 3  # generations 3, 4, 5 only
    keep = [*param_names(cfg), "loss", "generation", "point"]
    a = pd.DataFrame(full["rows"])[keep]
    pd.testing.assert_frame_equal(a, pd.DataFrame(resumed["rows"])[keep], rtol=1e-14)
    pd.testing.assert_frame_equal(a, pd.read_csv(part / "cma.csv")[keep], rtol=1e-14)


def test_batched_reverse_gradient_of_unbound_limits_is_finite():
    """Regression: tuned saturation limits that never bind have a zero gradient,
    not NaN, in the vmapped, rematerialised reverse pass. With ``jnp.max`` in
    ``saturate`` every episode of this batch had a NaN derivative for v_max or
    w_max, while forward mode and the reverse pass without remat gave exactly 0
    (the limits do not bind); ``saturate`` now takes the largest ratio by index."""
    d = {
        "name": "test-unbound-limits",
        "backend": "camera",
        "scenario": {
            "duration": 4.0,
            "rounding": False,
            "gain": {"l0": 1.0, "linf": 0.4, "l0_slope": 2.0},
            "interaction": "current",
            "depth_source": "true",
            "v_max": 0.05,
            "w_max_deg": 15.0,
        },
        "poses": {
            "offset_xy_m": 0.03,
            "offset_z_m": [-0.1, -0.02],
            "tilt_deg": 8.0,
            "roll_deg": [-30.0, 30.0],
        },
        "train_episodes": 8,
        "heldout_episodes": 2,
        "gain_form": "adaptive",
        "tune_pi": "none",
        "also_tune": ["v_max", "w_max_deg"],
        "grid": {"points": 0},
    }
    cfg = config.from_dict(TuneConfig, d)
    sc, batch, _ = setup(cfg)
    ev = compiled(cfg).grad(sc, jnp.asarray(initial_params(cfg)), batch)
    grads = np.asarray(ev.grads)
    assert np.all(np.isfinite(grads)) and bool(ev.used.all()), grads
    assert np.all(grads[:, 3:] == 0.0), grads  # neither limit binds in these episodes
