"""Running a :class:`jaxservo.tune.TuneConfig`: the optax loop, the grid search,
the held-out evaluation and the files (``jaxservo tune``).

Layout of a tuning folder::

    config.yaml        the resolved configuration (a resumed run must match it)
    loss.txt           the loss minimised: built-in, or the user's loss_fn by name
                       (a resumed run must pass the same one)
    state.npz          theta and the optimizer state after the last finished step
    history.csv        per step: loss, its terms, gradient norm, episodes masked, seconds,
                       whether the step compiled, theta and the gains in natural units,
                       the held-out loss where evaluated
    grid.csv           the grid search: theta, gains and loss of every grid point
    random_search.csv  the random search's points, as grid.csv
    cma.csv            CMA-ES's candidates, generation by generation
    cma_state.npz      the CMA-ES search after its last finished generation (its candidates
                       and losses, replayed on resume; no pickle)
    tuned.yaml         the scenario with the tuned gains (``jaxservo run --config``)
    evaluation.csv / evaluation.txt   every method's best gains on held-out scenarios,
                       then each method's train loss, held-out loss and cost
    summary.json       the comparison, costs (episodes, wall time without compiles,
                       compile time, forward-episode equivalents), peak memory
    loss_curve.png, loss_terms.png, gains.png   the loss (training, held-out), each
                       weighted loss term and each tuned quantity per step
    spend.png          each method's best training loss against its spend in
                       forward-episode equivalents (plots.tune_spend)

Cost accounting: the run measures the time of a forward call of ``grid.batch``
points on the training batch (the program the grid, the random search and CMA-ES
run; the median of three calls after its compile), of the forward training batch
alone, and of one gradient step (the median of the steps that did not compile);
``forward_episode_s`` is the first over ``grid.batch * train_episodes``,
``gradient_episode_s`` the last over ``train_episodes``. A call that compiled
(its jit cache grew) is timed again without the compile for the forward batches,
and its excess over the median step for the gradient; that excess is the
method's ``compile_s``, its other time ``wall_s``. Each method's cost in
forward-episode equivalents is ``wall_s / forward_episode_s``. The random search
and CMA-ES get the gradient method's equivalents as a budget of forward
episodes (whole points or generations, at least one), on the same training
episodes. Timings share the machine with whatever else runs there.

Every step, every grid and random-search batch and every CMA-ES generation is
written as it finishes (atomically): a stopped run started again goes on from
the last finished step, batch and generation. The budget is recomputed from the
new run's timings (a search already past it keeps what it ran up to it).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import resource
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxservo import config as cfgmod
from jaxservo import io
from jaxservo._chunks import map_chunks
from jaxservo._export import KeptJit, kept_program
from jaxservo.io import atomic_open, atomic_write_text, write_json, write_yaml
from jaxservo.scenario import build_scenario
from jaxservo.tune import (
    Evaluation,
    LossFn,
    LossTerms,
    Scenarios,
    TuneConfig,
    batch_terms,
    grid_points,
    initial_params,
    loss_and_grad,
    masked_mean,
    natural,
    param_names,
    quantities,
    scenarios,
    tuned_scenario,
    values,
)


class TuneError(RuntimeError):
    """A tuning folder that cannot be used (another config)."""


def make_optimizer(cfg: TuneConfig):
    """The optax transformation of ``cfg.optimizer`` (clip, then the optimizer)."""
    import optax

    o = cfg.optimizer
    lr = o.learning_rate
    if o.schedule == "cosine":
        lr = optax.cosine_decay_schedule(o.learning_rate, o.steps, alpha=o.final_fraction)
    opt = getattr(optax, o.name)(lr)
    return optax.chain(optax.clip_by_global_norm(o.clip_norm), opt) if o.clip_norm else opt


class Compiled(NamedTuple):
    """The jitted functions of one tuning config, each ``f(sc, theta, batch)``."""

    grad: Callable  # jaxservo.tune.loss_and_grad
    terms: Callable  # jaxservo.tune.batch_terms (forward only)
    grid: Callable  # batch_terms vmapped over a batch of theta (the grid search)


class Chunked:
    """``fn(sc, theta, batch)`` on the batch in chunks, one per core, at once
    (:func:`jaxservo._chunks.map_chunks`): ``fn`` (a :class:`KeptJit`) is
    compiled once, for the chunk's shape. ``per_episode(result)`` picks the
    result's per-episode parts (batch axis leading); ``finish(joined, batch)``
    makes the function's result from them, joined over the whole batch.
    ``_cache_size()``: ``fn``'s."""

    def __init__(self, fn: KeptJit, per_episode: Callable, finish: Callable):
        self.fn, self.per_episode, self.finish = fn, per_episode, finish

    def __call__(self, sc, theta, batch: Scenarios):
        def compile(chunk):
            run = self.fn.prepare(sc, theta, chunk)
            return lambda c: self.per_episode(run(sc, theta, c))

        return self.finish(map_chunks(compile, batch), batch)

    def _cache_size(self) -> int:
        return self.fn._cache_size()


@functools.cache
def _masked_mean():
    return jax.jit(masked_mean)


def _evaluation(joined, batch: Scenarios) -> Evaluation:
    """The :class:`jaxservo.tune.Evaluation` of a batch from its episodes' terms
    and gradients (:func:`jaxservo.tune.masked_mean`, as ``loss_and_grad``)."""
    terms, grads = joined
    loss, grad, used = _masked_mean()(terms.loss, grads, np.asarray(batch.ok))
    return Evaluation(loss=loss, grad=grad, used=used, terms=terms, grads=grads)


@functools.lru_cache(maxsize=8)
def compiled(cfg: TuneConfig, loss_fn: LossFn | None = None) -> Compiled:
    """The jitted gradient and forward-batch functions of ``cfg`` (and of the
    user-supplied ``loss_fn``, :data:`jaxservo.tune.LossFn`), shared by every
    call with an equal config and the same function (so a test, a notebook and
    the runner compile once). The gradient and the forward batch run their
    batch in chunks, one per core (:class:`Chunked`); the gradient's program is
    kept traced unless there is a ``loss_fn`` (code the key cannot name)."""
    grad = lambda sc, th, batch: loss_and_grad(cfg, sc, th, batch, loss_fn)  # noqa: E731
    grad = KeptJit("tune-grad", grad, (_static_key(cfg),), keep=loss_fn is None)
    grad = Chunked(grad, lambda ev: (ev.terms, ev.grads), _evaluation)
    terms = lambda sc, th, batch: batch_terms(cfg, sc, th, batch, loss_fn)  # noqa: E731
    terms = Chunked(KeptJit("tune-terms", terms, (), keep=False), lambda t: t, lambda t, batch: t)
    grid = jax.jit(
        jax.vmap(lambda sc, th, batch: batch_terms(cfg, sc, th, batch, loss_fn), in_axes=(None, 0, None))
    )
    return Compiled(grad, terms, grid)


def setup(cfg: TuneConfig):
    """The scenario and the training and held-out batches of ``cfg``."""
    try:
        sc = build_scenario(cfg.scenario)
    except cfgmod.ConfigError as e:
        raise e.under("scenario.") from None
    return sc, _scenarios(cfg, sc, 0, cfg.train_episodes), _scenarios(cfg, sc, 1, cfg.heldout_episodes)


def _static_key(cfg: TuneConfig) -> str:
    """The config as the kept programs' static key (every field: any may shape them)."""
    return json.dumps(cfgmod.to_dict(cfg), sort_keys=True)


def _scenarios(cfg: TuneConfig, sc, split: int, n: int) -> Scenarios:
    """:func:`jaxservo.tune.scenarios` compiled through a kept traced program
    (:func:`jaxservo._export.kept_program`; the keys cross it as key data)."""

    def fun(s):
        b = scenarios(cfg, s, split, n)
        return b._replace(keys=jax.random.key_data(b.keys))

    run = kept_program("tune-scenarios", fun, (sc,), (_static_key(cfg), split, n))
    b = run() if run is not None else jax.jit(fun)(sc)
    return b._replace(keys=jax.random.wrap_key_data(b.keys))


def _check_folder(cfg: TuneConfig, out: Path, *, claim: bool) -> None:
    """:func:`jaxservo.io.resume_folder` for ``cfg``, raising :class:`TuneError`."""
    try:
        io.resume_folder(out, "tune", cfgmod.to_dict(cfg), claim=claim, what="a tuning run of another config")
    except io.FolderError as e:
        raise TuneError(str(e).removeprefix("--out ")) from None


def _peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB (Linux)


def _term_row(terms: LossTerms, used: np.ndarray) -> dict:
    u = used.astype(bool)
    return {k: _mean(getattr(terms, k), u) for k in ("feature", "velocity", "image", "torque")}


def _forward(fns: Compiled, sc, theta, batch):
    """The per-episode terms (numpy) of one theta on ``batch`` (the compiled
    forward batch) and the episodes used: a start and a finite loss."""
    fn = fns.terms
    t = jax.tree.map(np.asarray, fn(sc, jnp.asarray(theta, sc.arm.q_min.dtype), batch))
    return t, np.asarray(batch.ok) & np.isfinite(t.loss)


def _mean(x, used) -> float:
    """Mean of ``x`` over the episodes ``used`` (NaN if none)."""
    return float(np.mean(np.asarray(x)[used])) if used.any() else float("nan")


def _write_csv(path: Path, rows: list[dict]) -> None:
    import pandas as pd

    with atomic_open(path, "w") as f:
        pd.DataFrame(rows).to_csv(f, index=False)


def _read_csv(path: Path) -> list[dict]:
    import pandas as pd

    return pd.read_csv(path).to_dict("records") if path.exists() else []


def _theta_cols(cfg: TuneConfig, theta) -> dict:
    return dict(zip(param_names(cfg), map(float, np.asarray(theta)), strict=True))


def _natural_cols(cfg: TuneConfig, theta) -> dict:
    """The gains of ``theta`` in natural units (history.csv): ``l0``, ``linf``,
    ``l0_slope``, when the PI loop is tuned ``kp_j``, ``ki_j``, and each
    ``also_tune`` value (``continuity_rate``, ``v_max``, ...), then each tuned
    quantity (:func:`jaxservo.tune.quantities`: ``lambda``, ``kp_scale``, ...)."""
    n = natural(cfg, theta)
    cols = dict(n["gain"])
    if cfg.tune_pi != "none":
        cols |= {f"kp_{j + 1}": v for j, v in enumerate(n["kp"])}
        cols |= {f"ki_{j + 1}": v for j, v in enumerate(n["ki"])}
    cols |= {k: n[k] for k in cfg.also_tune}
    return cols | {k: float(v) for k, v in values(cfg, jnp.asarray(np.asarray(theta, np.float64))).items()}


def host_array(x) -> jax.Array:
    """``x`` as a fresh array from host memory, the way a notebook passes ``theta``
    (``jnp.asarray`` of NumPy values): an optimizer's output carries a device
    sharding into the lowered program, whose persistent-cache key then differs
    from the notebook's, and the same gradient would be compiled twice."""
    a = np.asarray(x)
    return jnp.asarray(a, a.dtype)


def _timed(fn, *args):
    """``fn(*args)`` (blocked on) and its seconds without a compile: a call that
    compiled (the jit's cache grew) runs again and is timed again. Returns
    ``(result, seconds, compile_s)`` with ``compile_s`` the first call's excess."""
    n0 = fn._cache_size()
    t0 = time.perf_counter()
    r = jax.block_until_ready(fn(*args))
    t = time.perf_counter() - t0
    if fn._cache_size() == n0:
        return r, t, 0.0
    t0 = time.perf_counter()
    r = jax.block_until_ready(fn(*args))
    t2 = time.perf_counter() - t0
    return r, t2, max(t - t2, 0.0)


def measure_forward(cfg: TuneConfig, sc, batch, repeats: int = 3, fns: Compiled | None = None) -> dict:
    """The measured costs of forward rollouts of the training batch at the
    initial gains, each the median of ``repeats`` calls after its compile:

    - ``batch_s``: the forward batch of ``train_episodes`` (the gradient step's
      shape: ``gradient_over_forward`` compares like with like);
    - ``points_s``: ``grid.batch`` points of it in one call (the program the grid,
      the random search and CMA-ES run), ``episode_s = points_s / (grid.batch *
      train_episodes)``: the forward episode every method's cost is counted in.
    """
    fns = fns or compiled(cfg)
    E, B = cfg.train_episodes, cfg.grid.batch
    th = np.asarray(initial_params(cfg))
    dtype = sc.arm.q_min.dtype
    out = {}
    for key, fn, arg in (
        ("batch", fns.terms, host_array(jnp.asarray(th, dtype))),
        ("points", fns.grid, host_array(jnp.asarray(np.repeat(th[None], B, 0), dtype))),
    ):
        _, t, c = _timed(fn, sc, arg, batch)
        ts = [t] + [_timed(fn, sc, arg, batch)[1] for _ in range(repeats - 1)]
        out[key] = {"s": float(np.median(ts)), "compile_s": c, "samples_s": ts}
    return {
        "batch_s": out["batch"]["s"],
        "points_s": out["points"]["s"],
        "episode_s": out["points"]["s"] / (B * E),
        "compile_s": out["batch"]["compile_s"] + out["points"]["compile_s"],
        "wall_s": sum(sum(v["samples_s"]) for v in out.values()),
        "samples_s": {k: v["samples_s"] for k, v in out.items()},
    }


_NO_HELDOUT = {"heldout_loss": float("nan"), "heldout_seconds": 0.0, "heldout_compile_s": 0.0}


def _heldout_cols(fns: Compiled, sc, theta, heldout) -> dict:
    """The held-out loss of ``theta`` (forward) and its time without a compile."""
    th = host_array(jnp.asarray(np.asarray(theta), sc.arm.q_min.dtype))
    t, dt, comp = _timed(fns.terms, sc, th, heldout)
    t = jax.tree.map(np.asarray, t)
    used = np.asarray(heldout.ok) & np.isfinite(t.loss)
    return {"heldout_loss": _mean(t.loss, used), "heldout_seconds": dt, "heldout_compile_s": comp}


def _stale_evaluations(rows: list[dict]) -> int:
    """Held-out evaluations in ``rows`` since the last that improved on all before it."""
    best, stale = math.inf, 0
    for r in rows:
        h = r.get("heldout_loss", math.nan)
        if not np.isfinite(h):
            continue
        if h < best:
            best, stale = h, 0
        else:
            stale += 1
    return stale


def train(
    cfg: TuneConfig,
    sc,
    batch,
    out: Path,
    progress: bool = True,
    on_step=None,
    heldout=None,
    fns: Compiled | None = None,
) -> dict:
    """The optax loop from ``initial_params`` (or from ``state.npz``): one masked
    gradient of the training batch per step, each step saved as it ends (then
    ``on_step(k)`` is called). With ``heldout_every > 0`` and the ``heldout``
    batch, every such step also records the held-out loss (``heldout_loss``,
    its forward time ``heldout_seconds``); with ``early_stop > 0`` the loop ends
    after that many held-out evaluations in a row without a new lowest one (a
    resumed run that had stopped stays stopped). Returns the history rows, the
    last theta and ``stopped_early``."""

    fns = fns or compiled(cfg)
    grad_fn = fns.grad
    dtype = sc.arm.q_min.dtype
    opt = make_optimizer(cfg)
    theta = jnp.asarray(initial_params(cfg), dtype)
    state = opt.init(theta)
    rows = _read_csv(out / "history.csv")
    start = 0
    if (out / "state.npz").exists() and rows:
        saved = np.load(out / "state.npz")
        start = int(saved["step"])
        theta = jnp.asarray(saved["theta"], dtype)
        leaves, treedef = jax.tree.flatten(state)
        leaves = [jnp.asarray(saved[f"s{i}"], x.dtype) for i, x in enumerate(leaves)]
        state = jax.tree.unflatten(treedef, leaves)
        rows = rows[:start]
    steps = cfg.optimizer.steps
    bar = io.progress_bar(
        steps, f"tune {cfg.name} [{cfg.backend}]", unit="step", initial=start, enabled=progress
    )
    if start < steps and progress:
        io.announce(f"compiling the {cfg.gradient}-mode gradient of the rollout; the first step waits for it")
    import optax

    stop = cfg.early_stop
    stopped = stop > 0 and _stale_evaluations(rows) >= stop
    with bar:
        for k in range(start, steps if not stopped else start):
            n_cached = grad_fn._cache_size()
            t0 = time.perf_counter()
            ev = jax.block_until_ready(grad_fn(sc, host_array(theta), batch))
            compiled_now = grad_fn._cache_size() > n_cached
            used = np.asarray(ev.used)
            row = {
                "step": k,
                "loss": float(ev.loss),
                **_term_row(ev.terms, used),
                "grad_norm": float(jnp.sqrt(jnp.sum(ev.grad**2))),
                "masked": int(np.sum(np.asarray(batch.ok) & ~used)),
                "start_failed": int(np.sum(~np.asarray(batch.ok))),
                "converged": _mean(ev.terms.settled, used),
                "seconds": time.perf_counter() - t0,
                "compiled": bool(compiled_now),
                **_theta_cols(cfg, theta),
                **_natural_cols(cfg, theta),
            }
            every = cfg.heldout_every
            if every > 0 and heldout is not None:
                row |= _heldout_cols(fns, sc, theta, heldout) if k % every == 0 else _NO_HELDOUT
            rows.append(row)
            updates, state = opt.update(ev.grad, state, theta)
            theta = optax.apply_updates(theta, updates)
            _write_csv(out / "history.csv", rows)
            leaves = jax.tree.leaves(state)
            arrays = {f"s{i}": np.asarray(x) for i, x in enumerate(leaves)}
            with atomic_open(out / "state.npz", "wb") as f:
                np.savez(f, step=k + 1, theta=np.asarray(theta), **arrays)
            bar.set_postfix_str(f"loss={row['loss']:.4g}, masked={row['masked']}")
            bar.update(1)
            if on_step is not None:
                on_step(k)
            if stop > 0 and _stale_evaluations(rows) >= stop:
                stopped = True
                break
    return {"rows": rows, "theta_last": np.asarray(theta), "stopped_early": stopped}


def forward_points(
    cfg: TuneConfig, sc, batch, thetas: np.ndarray, B: int, first: int = 0, fns: Compiled | None = None
) -> list[dict]:
    """The training loss of each point of ``thetas`` (n <= B, P), forward only, as
    one compiled call of ``B`` points (padded with the last). Rows as grid.csv:
    ``seconds`` is the call's time without a compile over the ``n`` points (the
    padding is paid for), ``compile_s`` that of a call that compiled (on its
    first row)."""
    th = np.asarray(thetas, np.float64)
    pad = np.concatenate([th, np.repeat(th[-1:], B - len(th), axis=0)])  # one compiled shape
    fns = fns or compiled(cfg)
    res, dt, comp = _timed(fns.grid, sc, host_array(jnp.asarray(pad, sc.arm.q_min.dtype)), batch)
    terms = jax.tree.map(np.asarray, res)
    ok = np.asarray(batch.ok)
    rows = []
    for i in range(len(th)):
        t = jax.tree.map(lambda x, i=i: x[i], terms)
        used = ok & np.isfinite(t.loss)
        rows.append(
            {
                "point": first + i,
                "loss": _mean(t.loss, used),
                **_term_row(t, used),
                "unfinite": int(np.sum(ok & ~np.isfinite(t.loss))),
                "converged": _mean(t.settled, used),
                "seconds": dt / len(th),
                "compile_s": comp if i == 0 else 0.0,
                **_theta_cols(cfg, th[i]),
                **_natural_cols(cfg, th[i]),
            }
        )
    return rows


def _point_search(cfg, sc, batch, out: Path, thetas, B: int, name: str, label: str, progress: bool, fns):
    """``thetas`` by :func:`forward_points`, ``B`` per call, each batch appended to
    ``out/name`` as it finishes (a resumed run goes on after the rows there)."""
    rows = _read_csv(out / name)[: len(thetas)]
    if len(rows) < len(thetas) and progress:
        io.announce(f"{label}: {len(thetas)} points, {B} per compiled forward call")
    with io.progress_bar(len(thetas), label, unit="pt", initial=len(rows), enabled=progress) as bar:
        for g in range(len(rows), len(thetas), B):
            new = forward_points(cfg, sc, batch, thetas[g : g + B], B, first=g, fns=fns)
            rows += new
            _write_csv(out / name, rows)
            bar.update(len(new))
    return rows


def grid_search(
    cfg: TuneConfig, sc, batch, out: Path, progress: bool = True, fns: Compiled | None = None
) -> list[dict]:
    """The training loss at every grid point (forward only), ``grid.batch`` points
    per compiled call, each batch appended to ``grid.csv`` as it finishes."""
    if cfg.grid.points == 0:
        return []
    return _point_search(
        cfg, sc, batch, out, grid_points(cfg), cfg.grid.batch, "grid.csv", "grid search", progress, fns
    )


def random_search(
    cfg: TuneConfig, sc, batch, out: Path, n: int, progress: bool = True, fns: Compiled | None = None
) -> list[dict]:
    """``n`` uniform points of the search box (:func:`jaxservo.tune_baselines.random_points`)
    on the training batch, ``grid.batch`` per call, into ``random_search.csv``."""
    from jaxservo.tune_baselines import random_points

    thetas = random_points(cfg, n)
    return _point_search(
        cfg, sc, batch, out, thetas, cfg.grid.batch, "random_search.csv", "random search", progress, fns
    )


def cma_search(
    cfg: TuneConfig,
    sc,
    batch,
    out: Path,
    budget_episodes: float,
    progress: bool = True,
    fns: Compiled | None = None,
) -> dict:
    """CMA-ES (:func:`jaxservo.tune_baselines.run_cma`) on the training batch, one
    compiled forward call per generation; each generation's candidates are
    appended to ``cma.csv`` and the search saved to ``cma_state.npz`` as it ends,
    so a stopped run goes on from the last finished generation."""
    from jaxservo.tune_baselines import cma_generations_done, cma_popsize, run_cma

    lam = cma_popsize(cfg)
    state_path = out / "cma_state.npz"
    state = state_path.read_bytes() if state_path.exists() else None
    try:
        done = cma_generations_done(state) if state is not None else 0
    except (OSError, ValueError, KeyError) as e:  # not an NPZ of run_cma's arrays
        raise TuneError(
            f"{state_path}: not a saved CMA-ES search ({e}); remove it to restart CMA-ES"
        ) from None
    rows: list[dict] = _read_csv(out / "cma.csv")[: done * lam]
    if progress:
        io.announce(f"CMA-ES: population {lam}, one compiled forward call per generation")

    def evaluate(X):
        new = forward_points(cfg, sc, batch, X, lam, first=len(rows), fns=fns)
        rows.extend(new)
        return np.asarray([r["loss"] for r in new])

    def saved(state_bytes: bytes, g: int) -> None:
        for r in rows[-lam:]:
            r["generation"] = g
        _write_csv(out / "cma.csv", rows)  # the rows first: a state never runs ahead of them
        with atomic_open(state_path, "wb") as f:
            f.write(state_bytes)

    try:
        res = run_cma(cfg, evaluate, budget_episodes, cfg.train_episodes, state=state, on_generation=saved)
    except ValueError as e:  # the saved generations do not replay
        raise TuneError(f"{state_path}: {e}; remove it to restart CMA-ES") from None
    rows = rows[: len(res["generation"])]
    for r, g in zip(rows, res["generation"], strict=True):
        r["generation"] = int(g)
    _write_csv(out / "cma.csv", rows)
    return {**res, "rows": rows}


def evaluate(
    cfg: TuneConfig, sc, batch, thetas: dict, progress: bool = False, fns: Compiled | None = None
) -> list[dict]:
    """Each named theta on ``batch`` (forward): mean loss and terms, convergence
    rate, median settling time and final error over the episodes with a start."""
    fns = fns or compiled(cfg)
    rows = []
    bar = io.progress_bar(len(thetas), "held-out evaluation", unit="gains", enabled=progress)
    for name, th in thetas.items():
        t, used = _forward(fns, sc, th, batch)
        ts = t.settling_time[used]
        rows.append(
            {
                "gains": name,
                "loss": _mean(t.loss, used),
                **_term_row(t, used),
                "episodes": int(used.sum()),
                "converged": _mean(t.settled, used),
                "median_settling_time_s": float(np.median(ts)) if np.isfinite(ts).any() else float("inf"),
                "median_final_error_px": float(np.median(t.final_error_px[used])),
                **{
                    k: v
                    for k, v in natural(cfg, th).items()
                    if k not in ("kp", "ki") or cfg.tune_pi != "none"
                },
            }
        )
        bar.update(1)
    bar.close()
    return rows


def format_evaluation(rows: list[dict]) -> str:
    head = f"{'gains':13s} {'loss':>9s} {'feature':>8s} {'velocity':>8s} {'image':>8s} {'torque':>8s}"
    head += f" {'converged':>9s} {'t_settle':>8s} {'final px':>8s}  vision gain (l0, linf, l0')"
    lines = [head]
    for r in rows:
        g = r["gain"]
        lines.append(
            f"{r['gains']:13s} {r['loss']:9.4f} {r['feature']:8.4f} {r['velocity']:8.4f} {r['image']:8.4f}"
            f" {r['torque']:8.4f} {r['converged'] * 100:8.1f}% {r['median_settling_time_s']:8.2f}"
            f" {r['median_final_error_px']:8.3f}  ({g['l0']:.4g}, {g['linf']:.4g}, {g['l0_slope']:.4g})"
        )
    return "\n".join(lines)


def format_methods(methods: list[dict]) -> str:
    """Each method's train loss, held-out loss and cost, side by side."""
    head = (
        f"{'method':13s} {'train loss':>10s} {'held-out':>9s} {'fwd eps':>8s} {'grad eps':>8s}"
        f" {'fwd-equiv':>9s} {'wall [s]':>9s} {'compile [s]':>11s}"
    )
    lines = [head]
    for m in methods:
        lines.append(
            f"{m['method']:13s} {m['train_loss']:10.5g} {m['heldout_loss']:9.5g}"
            f" {m['forward_episodes']:8d} {m['gradient_episodes']:8d} {m['forward_equivalents']:9.1f}"
            f" {m['wall_s']:9.2f} {m['compile_s']:11.2f}"
        )
    return "\n".join(lines)


def _point_cost(rows: list[dict], episodes: int, fwd_episode_s: float, **extra) -> dict:
    """The cost of a forward point search from its rows (:func:`forward_points`)."""
    wall = float(sum(r["seconds"] for r in rows))
    return {
        **extra,
        "points": len(rows),
        "forward_episodes": len(rows) * episodes,
        "gradient_episodes": 0,
        "wall_s": wall,
        "compile_s": float(sum(r.get("compile_s", 0.0) for r in rows)),
        "forward_equivalents": wall / fwd_episode_s,
    }


def _best(rows: list[dict], names) -> tuple[dict, np.ndarray] | None:
    losses = [r["loss"] for r in rows]
    if not rows or not np.isfinite(losses).any():
        return None
    r = rows[int(np.nanargmin(losses))]
    return r, np.asarray([r[n] for n in names], np.float64)


def loss_name(loss_fn: LossFn | None) -> str:
    """How ``summary.json`` and ``loss.txt`` name the loss a run minimised."""
    if loss_fn is None:
        return "built-in: TuneConfig.loss weights (jaxservo.tune.episode_loss)"
    name = getattr(loss_fn, "__qualname__", None) or type(loss_fn).__qualname__
    return f"custom: {getattr(loss_fn, '__module__', None) or '?'}.{name}"


def _check_loss(out: Path, loss_fn: LossFn | None, *, claim: bool) -> None:
    """A folder holds the runs of one loss: ``loss.txt`` names it (written on claim)."""
    path, name = out / "loss.txt", loss_name(loss_fn)
    if path.exists() and path.read_text().strip() != name:
        raise TuneError(
            f"{out}: holds a tuning run of another loss ({path}: {path.read_text().strip()!r}, this run:"
            f" {name!r}); choose another folder"
        )
    if claim:
        atomic_write_text(path, name + "\n")


def run_tune(
    cfg: TuneConfig, out: str | Path, progress: bool = True, on_step=None, loss_fn: LossFn | None = None
) -> dict:
    """Tune, grid-search, run the random search and CMA-ES at the gradient
    method's measured compute, evaluate every method's best gains on held-out
    scenarios and write everything into ``out`` (see the module docstring).
    Returns the summary (also ``summary.json``). ``on_step(k)`` is called after
    step ``k`` is saved (tests interrupt there).

    ``loss_fn``: a user-supplied episode loss (:data:`jaxservo.tune.LossFn`, a
    function of :class:`jaxservo.tune.EpisodeResult`) in place of the built-in
    one, for the gradient, every baseline and the held-out evaluation alike; a
    resumed run must pass the same one (``loss.txt`` names it)."""
    from jaxservo import plots

    out = Path(out)
    names = param_names(cfg)
    E = cfg.train_episodes
    _check_folder(cfg, out, claim=False)
    _check_loss(out, loss_fn, claim=False)
    fns = compiled(cfg, loss_fn)
    t0 = time.perf_counter()
    sc, batch, heldout = setup(cfg)
    _check_folder(cfg, out, claim=True)
    _check_loss(out, loss_fn, claim=True)
    t1 = time.perf_counter()
    fwd = measure_forward(cfg, sc, batch, fns=fns)
    t_meas = time.perf_counter()
    tr = train(cfg, sc, batch, out, progress, on_step, heldout=heldout, fns=fns)
    t2 = time.perf_counter()
    rows = tr["rows"]
    # The last update's theta has not been evaluated yet: evaluate it (forward).
    last_terms, last_s, last_c = _timed(
        fns.terms, sc, host_array(jnp.asarray(tr["theta_last"], sc.arm.q_min.dtype)), batch
    )
    last = jax.tree.map(np.asarray, last_terms)
    last_used = np.asarray(batch.ok) & np.isfinite(last.loss)
    ok = np.asarray(batch.ok)
    losses = [r["loss"] for r in rows] + [_mean(last.loss, last_used)]
    thetas = [np.asarray([r[n] for n in names]) for r in rows] + [tr["theta_last"]]
    on_heldout = cfg.heldout_every > 0
    held_last = _heldout_cols(fns, sc, tr["theta_last"], heldout) if on_heldout else _NO_HELDOUT
    if on_heldout:
        held_losses = [r["heldout_loss"] for r in rows] + [held_last["heldout_loss"]]
        best = int(np.nanargmin(held_losses)) if np.isfinite(held_losses).any() else int(np.nanargmin(losses))
    else:
        best = int(np.nanargmin(losses))
    theta_tuned = thetas[best]
    held_rows = [r for r in rows if on_heldout and np.isfinite(r.get("heldout_loss", np.nan))]
    held_n = len(held_rows) + int(on_heldout)
    held_wall = float(sum(r["heldout_seconds"] for r in held_rows)) + held_last["heldout_seconds"]
    held_comp = float(sum(r["heldout_compile_s"] for r in held_rows)) + held_last["heldout_compile_s"]

    # The gradient's cost: the median step that did not compile (one more timed
    # call when every step compiled, e.g. a single step).
    warm = [r["seconds"] for r in rows if not bool(r.get("compiled", False))]
    if not warm:
        th = host_array(jnp.asarray(initial_params(cfg), sc.arm.q_min.dtype))
        warm = [_timed(fns.grad, sc, th, batch)[1]]
    grad_batch_s = float(np.median(warm))
    grad_compile = float(sum(max(r["seconds"] - grad_batch_s, 0.0) for r in rows if r.get("compiled")))
    grad_wall = float(sum(r["seconds"] for r in rows)) - grad_compile + last_s + held_wall
    fe = fwd["episode_s"]
    budget = grad_wall / fe
    cost = {
        "forward_episode_s": fe,
        "forward_points_per_call": cfg.grid.batch,
        "forward_points_s": fwd["points_s"],
        "forward_batch_s": fwd["batch_s"],
        "forward_samples_s": fwd["samples_s"],
        "gradient_episode_s": grad_batch_s / E,
        "gradient_batch_s": grad_batch_s,
        "gradient_steps_timed": len(warm),
        "gradient_over_forward": grad_batch_s / fwd["batch_s"],
        "gradient_over_forward_episode": grad_batch_s / E / fe,
        "measurement": {"wall_s": fwd["wall_s"], "compile_s": fwd["compile_s"]},
        "budget_forward_equivalents": budget,
        "methods": {
            "gradient": {
                "steps": len(rows),
                "forward_episodes": E + held_n * cfg.heldout_episodes,
                "gradient_episodes": len(rows) * E,
                "heldout_evaluations": held_n,
                "wall_s": grad_wall,
                "compile_s": grad_compile + last_c + held_comp,
                "forward_equivalents": budget,
            }
        },
    }

    t3 = time.perf_counter()
    grid = grid_search(cfg, sc, batch, out, progress, fns)
    compare = {"initial": initial_params(cfg), "tuned": theta_tuned}
    train_loss = {"initial": losses[0], "tuned": losses[best]}
    method_of = {"tuned": "gradient", "grid_best": "grid", "random_best": "random_search", "cma_best": "cma"}
    found = {}
    if grid:
        cost["methods"]["grid"] = _point_cost(grid, E, fe)
        found["grid_best"] = _best(grid, names)
    t4 = time.perf_counter()
    from jaxservo.tune_baselines import budget_points

    if cfg.baselines.random_search:
        n = budget_points(budget, E)
        rs = random_search(cfg, sc, batch, out, n, progress, fns)
        cost["methods"]["random_search"] = _point_cost(rs, E, fe)
        found["random_best"] = _best(rs, names)
    cma_warnings: list[str] = []
    if cfg.baselines.cma:
        res = cma_search(cfg, sc, batch, out, budget, progress, fns)
        cost["methods"]["cma"] = _point_cost(
            res["rows"], E, fe, popsize=res["popsize"], generations=res["generations"]
        )
        found["cma_best"] = _best(res["rows"], names)
        cma_warnings = res["warnings"]
    t5 = time.perf_counter()
    for k, v in found.items():
        if v is not None:
            compare[k] = v[1]
            train_loss[k] = v[0]["loss"]
    ev = evaluate(cfg, sc, heldout, compare, progress, fns)
    t6 = time.perf_counter()
    held = {r["gains"]: r["loss"] for r in ev}
    methods = [
        {
            "method": "initial",
            "train_loss": train_loss["initial"],
            "heldout_loss": held["initial"],
            "forward_episodes": 0,
            "gradient_episodes": 0,
            "forward_equivalents": 0.0,
            "wall_s": 0.0,
            "compile_s": 0.0,
        }
    ]
    for k in compare:
        if k == "initial":
            continue
        c = cost["methods"][method_of[k]]
        methods.append(
            {
                "method": method_of[k],
                "train_loss": train_loss[k],
                "heldout_loss": held[k],
                **{
                    f: c[f]
                    for f in (
                        "forward_episodes",
                        "gradient_episodes",
                        "forward_equivalents",
                        "wall_s",
                        "compile_s",
                    )
                },
            }
        )
    text = format_evaluation(ev)
    table = format_methods(methods)
    note = (
        f"cost: a forward episode {fe * 1e3:.4g} ms ({cfg.grid.batch} points x {E} episodes per call),"
        f" a gradient episode {grad_batch_s / E * 1e3:.4g} ms ({cost['gradient_over_forward_episode']:.3g} x;"
        f" {cost['gradient_over_forward']:.3g} x the forward batch of {E} episodes alone).\n"
        "fwd-equiv = wall / forward-episode time, compiles apart (the cost measurement compiled"
        f" {fwd['compile_s']:.1f} s of the forward programs); random search and CMA-ES were given the"
        f" gradient's {budget:.1f} forward-episode equivalents as forward episodes."
    )
    atomic_write_text(out / "evaluation.txt", text + "\n\n" + table + "\n" + note + "\n")
    _write_csv(
        out / "evaluation.csv",
        [{k: (json.dumps(v) if isinstance(v, dict | list) else v) for k, v in r.items()} for r in ev],
    )
    write_yaml(out / "tuned.yaml", cfgmod.to_dict(tuned_scenario(cfg, theta_tuned)))
    n_train = int(ok.sum())
    grid_best = found.get("grid_best")
    summary = {
        "loss": loss_name(loss_fn),
        "params": list(names),
        "bounds": [cfgmod.to_dict(b) for b in cfg.bounds],
        "theta_initial": initial_params(cfg),
        "theta_tuned": theta_tuned,
        "gains_initial": natural(cfg, initial_params(cfg)),
        "gains_tuned": natural(cfg, theta_tuned),
        "tuned_step": best,
        "steps_run": len(rows),
        "stopped_early": bool(tr["stopped_early"]),
        "tuned_selected_on": (
            f"held-out loss (every {cfg.heldout_every} steps and the last theta): the tuned gains'"
            " held-out loss is not an unbiased estimate"
            if on_heldout
            else "training loss"
        ),
        "train_loss_initial": losses[0],
        "train_loss_tuned": losses[best],
        "grid_best_train_loss": None if grid_best is None else grid_best[0]["loss"],
        "grid_best_gains": None if grid_best is None else natural(cfg, grid_best[1]),
        "tuned_beats_grid": None if grid_best is None else bool(losses[best] <= grid_best[0]["loss"]),
        "baseline_best": {
            method_of[k]: {
                "train_loss": train_loss[k],
                "theta": compare[k],
                "gains": natural(cfg, compare[k]),
            }
            for k in compare
            if k not in ("initial", "tuned")
        },
        "methods": methods,
        "cost": cost,
        "cma_warnings": cma_warnings,
        "rollouts": {
            "tuning_gradient_evaluations": len(rows),
            "tuning_rollouts": (len(rows) + 1) * E,
            "grid_points": len(grid),
            "grid_rollouts": len(grid) * E,
        },
        "episodes_masked_max": max((r["masked"] for r in rows), default=0),
        "train_start_failed": int((~ok).sum()),
        "train_episodes_used": n_train,
        "heldout": ev,
        "timing_s": {
            "setup": t1 - t0,
            "cost_measurement_incl_compile": t_meas - t1,
            "tuning_incl_compile": t2 - t_meas,
            "tuning_per_step_after_first": float(np.median([r["seconds"] for r in rows[1:]]))
            if len(rows) > 1
            else None,
            "grid_incl_compile": t4 - t3,
            "baselines_incl_compile": t5 - t4,
            "heldout_evaluation": t6 - t5,
        },
        "peak_rss_GiB": _peak_rss_gb(),
        **io.provenance(),
    }
    last_row = {
        "loss": losses[-1],
        **_term_row(last, last_used),
        **_natural_cols(cfg, tr["theta_last"]),
        "heldout_loss": held_last["heldout_loss"],
    }
    series = plots.tune_series(rows, last_row, dataclasses.asdict(cfg.loss), dict(quantities(cfg)))
    figures = plots.tune_figures(series, summary["train_loss_initial"], summary["grid_best_train_loss"], out)
    title = f"{cfg.name}: {len(param_names(cfg))} parameters at equal compute"
    figures.append(plots.tune_spend_figure(*plots.tune_spend(out, summary), title, out / "spend.png"))
    summary["figures"] = [str(p.name) for p in figures]
    write_json(out / "summary.json", summary)
    io.mark_complete(out, "tune")
    summary["text"] = _format_summary(summary) + "\n\n" + text + "\n\n" + table + "\n" + note
    return summary


def _format_summary(s: dict) -> str:
    r = s["rollouts"]
    c = s["cost"]
    g = c["methods"]["gradient"]
    lines = [
        f"training loss: initial {s['train_loss_initial']:.5g} -> tuned {s['train_loss_tuned']:.5g}"
        f" (step {s['tuned_step']}, {r['tuning_gradient_evaluations']} gradients of {g['gradient_episodes']}"
        f" episodes, {g['forward_equivalents']:.1f} forward-episode equivalents:"
        f" a gradient episode costs {c['gradient_over_forward_episode']:.3g} forward ones)",
    ]
    if s["grid_best_train_loss"] is not None:
        gm = c["methods"]["grid"]
        lines.append(
            f"grid search: best {s['grid_best_train_loss']:.5g} over {r['grid_points']} points"
            f" ({gm['forward_equivalents']:.1f} forward-episode equivalents); tuned <= grid best:"
            f" {s['tuned_beats_grid']}"
        )
    for m in ("random_search", "cma"):
        if m in s["baseline_best"]:
            cm = c["methods"][m]
            lines.append(
                f"{m}: best {s['baseline_best'][m]['train_loss']:.5g} over {cm['points']} points"
                f" ({cm['forward_equivalents']:.1f} forward-episode equivalents, budget"
                f" {c['budget_forward_equivalents']:.1f})"
            )
    lines.append(f"tuned gains selected on the {s['tuned_selected_on']}")
    if s["stopped_early"]:
        lines.append(f"stopped early after {s['steps_run']} steps: the held-out loss stopped improving")
    lines.append(f"episodes masked (non-finite loss or gradient), worst step: {s['episodes_masked_max']}")
    return "\n".join(lines)


def load_tune(out: str | Path) -> TuneConfig:
    """The resolved :class:`TuneConfig` saved in the tuning folder ``out``
    (``out/config.yaml``)."""
    return cfgmod.load(TuneConfig, Path(out) / "config.yaml")
