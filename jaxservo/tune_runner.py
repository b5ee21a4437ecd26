"""Running a :class:`jaxservo.tune.TuneConfig`: the optax loop, the grid search,
the held-out evaluation and the files (``jaxservo tune``).

Layout of a tuning folder::

    config.yaml        the resolved configuration (a resumed run must match it)
    state.npz          theta and the optimizer state after the last finished step
    history.csv        per step: loss, its terms, gradient norm, episodes masked, gains
    grid.csv           the grid search: theta, gains and loss of every grid point
    tuned.yaml         the scenario with the tuned gains (``jaxservo run --config``)
    evaluation.csv / evaluation.txt   initial, tuned and grid-best gains on held-out scenarios
    summary.json       the comparison, rollout counts, timings and peak memory
    loss_curve.png     training loss per step, with the initial and grid-best losses

Every step and every grid batch is written as it finishes (atomically): a stopped
run started again goes on from the last finished step and grid batch.
"""

from __future__ import annotations

import functools
import json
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
from jaxservo.io import atomic_open, atomic_write_text, write_json, write_yaml
from jaxservo.scenario import build_scenario
from jaxservo.tune import (
    LossTerms,
    TuneConfig,
    batch_terms,
    grid_points,
    initial_params,
    loss_and_grad,
    natural,
    param_names,
    scenarios,
    tuned_scenario,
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


@functools.lru_cache(maxsize=8)
def compiled(cfg: TuneConfig) -> Compiled:
    """The jitted gradient and forward-batch functions of ``cfg``, shared by every
    call with an equal config (so a test, a notebook and the runner compile once)."""
    grad = jax.jit(lambda sc, th, batch: loss_and_grad(cfg, sc, th, batch))
    terms = jax.jit(lambda sc, th, batch: batch_terms(cfg, sc, th, batch))
    grid = jax.jit(jax.vmap(lambda sc, th, batch: batch_terms(cfg, sc, th, batch), in_axes=(None, 0, None)))
    return Compiled(grad, terms, grid)


def setup(cfg: TuneConfig):
    """The scenario and the training and held-out batches of ``cfg``."""
    try:
        sc = build_scenario(cfg.scenario)
    except cfgmod.ConfigError as e:
        raise e.under("scenario.") from None
    train = jax.jit(scenarios, static_argnums=(0, 2, 3))(cfg, sc, 0, cfg.train_episodes)
    heldout = jax.jit(scenarios, static_argnums=(0, 2, 3))(cfg, sc, 1, cfg.heldout_episodes)
    return sc, train, heldout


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


def _forward(cfg: TuneConfig, sc, theta, batch):
    """The per-episode terms (numpy) of one theta on ``batch`` (the compiled
    forward batch) and the episodes used: a start and a finite loss."""
    fn = compiled(cfg).terms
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


def host_array(x) -> jax.Array:
    """``x`` as a fresh array from host memory, the way a notebook passes ``theta``
    (``jnp.asarray`` of NumPy values): an optimizer's output carries a device
    sharding into the lowered program, whose persistent-cache key then differs
    from the notebook's, and the same gradient would be compiled twice."""
    a = np.asarray(x)
    return jnp.asarray(a, a.dtype)


def train(cfg: TuneConfig, sc, batch, out: Path, progress: bool = True, on_step=None) -> dict:
    """The optax loop from ``initial_params`` (or from ``state.npz``): one masked
    gradient of the training batch per step, each step saved as it ends (then
    ``on_step(k)`` is called). Returns the history rows and the last theta."""

    grad_fn = compiled(cfg).grad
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

    with bar:
        for k in range(start, steps):
            t0 = time.perf_counter()
            ev = jax.block_until_ready(grad_fn(sc, host_array(theta), batch))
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
                **_theta_cols(cfg, theta),
            }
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
    return {"rows": rows, "theta_last": np.asarray(theta)}


def grid_search(cfg: TuneConfig, sc, batch, out: Path, progress: bool = True) -> list[dict]:
    """The training loss at every grid point (forward only), ``grid.batch`` points
    per compiled call, each batch appended to ``grid.csv`` as it finishes."""
    if cfg.grid.points == 0:
        return []
    grid_fn = compiled(cfg).grid
    dtype = sc.arm.q_min.dtype
    thetas = grid_points(cfg)
    rows = _read_csv(out / "grid.csv")
    B = cfg.grid.batch
    ok = np.asarray(batch.ok)
    if len(rows) < len(thetas) and progress:
        io.announce(f"compiling the grid search's forward batch ({B} points per call)")
    with io.progress_bar(len(thetas), "grid search", unit="pt", initial=len(rows), enabled=progress) as bar:
        for g in range(len(rows), len(thetas), B):
            th = thetas[g : g + B]
            pad = np.concatenate([th, np.repeat(th[-1:], B - len(th), axis=0)])  # one compiled shape
            t0 = time.perf_counter()
            terms = jax.tree.map(np.asarray, grid_fn(sc, jnp.asarray(pad, dtype), batch))
            dt = (time.perf_counter() - t0) / len(th)
            for i in range(len(th)):
                t = jax.tree.map(lambda x, i=i: x[i], terms)
                used = ok & np.isfinite(t.loss)
                rows.append(
                    {
                        "point": g + i,
                        "loss": _mean(t.loss, used),
                        **_term_row(t, used),
                        "unfinite": int(np.sum(ok & ~np.isfinite(t.loss))),
                        "converged": _mean(t.settled, used),
                        "seconds": dt,
                        **_theta_cols(cfg, th[i]),
                    }
                )
            _write_csv(out / "grid.csv", rows)
            bar.update(len(th))
    return rows


def evaluate(cfg: TuneConfig, sc, batch, thetas: dict, progress: bool = False) -> list[dict]:
    """Each named theta on ``batch`` (forward): mean loss and terms, convergence
    rate, median settling time and final error over the episodes with a start."""
    rows = []
    bar = io.progress_bar(len(thetas), "held-out evaluation", unit="gains", enabled=progress)
    for name, th in thetas.items():
        t, used = _forward(cfg, sc, th, batch)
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
                **{k: v for k, v in natural(cfg, th).items() if k == "gain" or cfg.tune_pi != "none"},
            }
        )
        bar.update(1)
    bar.close()
    return rows


def format_evaluation(rows: list[dict]) -> str:
    head = f"{'gains':8s} {'loss':>9s} {'feature':>8s} {'velocity':>8s} {'image':>8s} {'torque':>8s}"
    head += f" {'converged':>9s} {'t_settle':>8s} {'final px':>8s}  vision gain (l0, linf, l0')"
    lines = [head]
    for r in rows:
        g = r["gain"]
        lines.append(
            f"{r['gains']:8s} {r['loss']:9.4f} {r['feature']:8.4f} {r['velocity']:8.4f} {r['image']:8.4f}"
            f" {r['torque']:8.4f} {r['converged'] * 100:8.1f}% {r['median_settling_time_s']:8.2f}"
            f" {r['median_final_error_px']:8.3f}  ({g['l0']:.4g}, {g['linf']:.4g}, {g['l0_slope']:.4g})"
        )
    return "\n".join(lines)


def run_tune(cfg: TuneConfig, out: str | Path, progress: bool = True, on_step=None) -> dict:
    """Tune, grid-search, evaluate on held-out scenarios and write everything into
    ``out`` (see the module docstring). Returns the summary (also ``summary.json``).
    ``on_step(k)`` is called after step ``k`` is saved (tests interrupt there)."""
    from jaxservo import plots

    out = Path(out)
    _check_folder(cfg, out, claim=False)
    t0 = time.perf_counter()
    sc, batch, heldout = setup(cfg)
    _check_folder(cfg, out, claim=True)
    t1 = time.perf_counter()
    tr = train(cfg, sc, batch, out, progress, on_step)
    t2 = time.perf_counter()
    rows = tr["rows"]
    # The last update's theta has not been evaluated yet: evaluate it (forward).
    last, last_used = _forward(cfg, sc, tr["theta_last"], batch)
    ok = np.asarray(batch.ok)
    losses = [r["loss"] for r in rows] + [_mean(last.loss, last_used)]
    thetas = [np.asarray([r[n] for n in param_names(cfg)]) for r in rows] + [tr["theta_last"]]
    best = int(np.nanargmin(losses))
    theta_tuned = thetas[best]
    t3 = time.perf_counter()
    grid = grid_search(cfg, sc, batch, out, progress)
    t4 = time.perf_counter()
    compare = {"initial": initial_params(cfg), "tuned": theta_tuned}
    grid_best = None
    if grid:
        gi = int(np.nanargmin([r["loss"] for r in grid]))
        grid_best = grid[gi]
        compare["grid_best"] = np.asarray([grid_best[n] for n in param_names(cfg)])
    ev = evaluate(cfg, sc, heldout, compare, progress)
    t5 = time.perf_counter()
    text = format_evaluation(ev)
    atomic_write_text(out / "evaluation.txt", text + "\n")
    _write_csv(
        out / "evaluation.csv",
        [{k: (json.dumps(v) if isinstance(v, dict | list) else v) for k, v in r.items()} for r in ev],
    )
    write_yaml(out / "tuned.yaml", cfgmod.to_dict(tuned_scenario(cfg, theta_tuned)))
    n_train = int(ok.sum())
    summary = {
        "params": list(param_names(cfg)),
        "theta_initial": initial_params(cfg),
        "theta_tuned": theta_tuned,
        "gains_initial": natural(cfg, initial_params(cfg)),
        "gains_tuned": natural(cfg, theta_tuned),
        "tuned_step": best,
        "train_loss_initial": losses[0],
        "train_loss_tuned": losses[best],
        "grid_best_train_loss": None if grid_best is None else grid_best["loss"],
        "grid_best_gains": None if grid_best is None else natural(cfg, compare["grid_best"]),
        "tuned_beats_grid": None if grid_best is None else bool(losses[best] <= grid_best["loss"]),
        "rollouts": {
            "tuning_gradient_evaluations": len(rows),
            "tuning_rollouts": (len(rows) + 1) * cfg.train_episodes,
            "grid_points": len(grid),
            "grid_rollouts": len(grid) * cfg.train_episodes,
        },
        "episodes_masked_max": max((r["masked"] for r in rows), default=0),
        "train_start_failed": int((~ok).sum()),
        "train_episodes_used": n_train,
        "heldout": ev,
        "timing_s": {
            "setup": t1 - t0,
            "tuning_incl_compile": t2 - t1,
            "tuning_per_step_after_first": float(np.median([r["seconds"] for r in rows[1:]]))
            if len(rows) > 1
            else None,
            "grid_incl_compile": t4 - t3,
            "heldout_evaluation": t5 - t4,
        },
        "peak_rss_GiB": _peak_rss_gb(),
        **io.provenance(),
    }
    summary["figures"] = [
        str(p.name)
        for p in plots.tune_figures(
            losses, summary["train_loss_initial"], summary["grid_best_train_loss"], out
        )
    ]
    write_json(out / "summary.json", summary)
    io.mark_complete(out, "tune")
    summary["text"] = _format_summary(summary) + "\n\n" + text
    return summary


def _format_summary(s: dict) -> str:
    r = s["rollouts"]
    lines = [
        f"training loss: initial {s['train_loss_initial']:.5g} -> tuned {s['train_loss_tuned']:.5g}"
        f" (step {s['tuned_step']}, {r['tuning_gradient_evaluations']} gradients, {r['tuning_rollouts']} rollouts)",
    ]
    if s["grid_best_train_loss"] is not None:
        lines.append(
            f"grid search: best {s['grid_best_train_loss']:.5g} over {r['grid_points']} points"
            f" ({r['grid_rollouts']} rollouts); tuned <= grid best: {s['tuned_beats_grid']}"
        )
    lines.append(f"episodes masked (non-finite loss or gradient), worst step: {s['episodes_masked_max']}")
    return "\n".join(lines)


def load_tune(out: str | Path) -> TuneConfig:
    """The resolved :class:`TuneConfig` saved in the tuning folder ``out``
    (``out/config.yaml``)."""
    return cfgmod.load(TuneConfig, Path(out) / "config.yaml")
