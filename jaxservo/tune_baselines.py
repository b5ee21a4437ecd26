"""Derivative-free baselines of the gain tuning at equal compute: random search and
CMA-ES over the log-parameters ``theta`` of :mod:`jaxservo.tune`.

Both search the grid's box (:func:`jaxservo.tune.search_box`) with a budget in
forward episodes (the gradient method's measured spend in forward-episode
equivalents, see :mod:`jaxservo.tune_runner`), call ``evaluate(thetas)`` with a
batch of points (n, P) and get the mean training loss of each (n,) back; the
runner evaluates a batch as one compiled, vmapped forward call. The functions
here are NumPy only (no JAX), so they are cheap to test with any objective.

CMA-ES is the ``cma`` package (Hansen's reference implementation) rather than
evosax: it is the implementation the method's papers and benchmarks use, it adds
no second JAX program to compile (the optimizer's update is a few small NumPy
operations per generation, nothing next to a batch of rollouts), and its
ask/tell interface fits the batched rollout: each generation is asked for, run as
one batched forward call of the rollout, and told its losses.
"""

from __future__ import annotations

import io
import math
import warnings
from collections.abc import Callable

import numpy as np

from jaxservo.tune import TuneConfig, initial_params, search_box

#: Loss told to CMA-ES for a candidate whose mean loss is not finite (no episode
#: of it had a finite loss): worse than any finite one it has seen.
_PENALTY = 1e30


def budget_points(budget_episodes: float, episodes_per_point: int) -> int:
    """Candidates a budget of ``budget_episodes`` forward episodes pays for, each
    evaluated on ``episodes_per_point`` episodes (at least one)."""
    return max(1, int(math.floor(budget_episodes / episodes_per_point + 1e-9)))


def random_points(cfg: TuneConfig, n: int) -> np.ndarray:
    """``n`` points (n, P) uniform in the search box, from ``baselines.seed``. The
    first ``k`` points do not depend on ``n`` (a resumed run with another budget
    goes on with the same sequence)."""
    lo, hi = search_box(cfg)
    rng = np.random.default_rng(cfg.baselines.seed)
    return lo + (hi - lo) * rng.uniform(size=(n, lo.shape[0]))


def cma_popsize(cfg: TuneConfig) -> int:
    """CMA-ES's population: ``baselines.cma_popsize`` or cma's default
    ``4 + floor(3 ln P)``."""
    p = cfg.baselines.cma_popsize
    return p if p is not None else 4 + int(3 * math.log(len(initial_params(cfg))))


def _state_bytes(thetas: list[np.ndarray], losses: list[np.ndarray]) -> bytes:
    """The CMA-ES search as NPZ bytes: every generation's candidates (G, lambda, P)
    and losses (G, lambda), nothing else (no pickle: a folder handed over runs no
    code; the optimizer is rebuilt by replaying them, :func:`run_cma`)."""
    buf = io.BytesIO()
    np.savez(buf, thetas=np.asarray(thetas, np.float64), losses=np.asarray(losses, np.float64))
    return buf.getvalue()


def _load_state(state: bytes) -> tuple[np.ndarray, np.ndarray]:
    """``(thetas (G, lambda, P), losses (G, lambda))`` of :func:`_state_bytes`."""
    with np.load(io.BytesIO(state), allow_pickle=False) as z:
        return z["thetas"], z["losses"]


def cma_generations_done(state: bytes) -> int:
    """Generations told in a saved CMA-ES search (:func:`run_cma`'s ``state``)."""
    return len(_load_state(state)[1])


def run_cma(
    cfg: TuneConfig,
    evaluate: Callable[[np.ndarray], np.ndarray],
    budget_episodes: float,
    episodes: int,
    *,
    state: bytes | None = None,
    on_generation: Callable[[bytes, int], None] | None = None,
) -> dict:
    """CMA-ES from the initial ``theta`` with step ``baselines.cma_sigma0`` inside
    the search box (cma's bound transform), for as many whole generations as
    ``budget_episodes`` pays at ``popsize * episodes`` forward episodes each (at
    least one). Each generation is one ``evaluate`` call of ``popsize`` points.

    After each generation ``on_generation(state, g)`` gets the saved search
    (``state``: NPZ bytes of every candidate and loss so far) and the generation
    just told; ``run_cma(..., state=state)`` goes on from it: the optimizer is
    rebuilt from its seed and told the saved generations again (cma is
    deterministic given its seed and losses; a replayed ``ask`` that differs from
    the saved candidates is a ``ValueError``), so a stopped run resumes with the
    same sequence of candidates.

    Returns ``thetas`` (N, P) and ``losses`` (N,) of every candidate in order,
    ``generation`` (N,), ``popsize``, ``generations`` and the warnings cma gave
    (recorded, not raised)."""
    import cma

    lam = cma_popsize(cfg)
    gens = budget_points(budget_episodes, lam * episodes)
    lo, hi = search_box(cfg)
    opts = {
        "bounds": [lo.tolist(), hi.tolist()],
        "popsize": lam,
        "seed": cfg.baselines.seed % (2**32 - 1) + 1,  # cma: 0 means "from the clock"
        "verbose": -9,
        "maxfevals": math.inf,
        "tolfun": 0.0,
        "tolfunhist": 0.0,
        "tolx": 0.0,
        "tolstagnation": 10**9,
        "tolflatfitness": 10**9,
    }
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        es = cma.CMAEvolutionStrategy(initial_params(cfg), cfg.baselines.cma_sigma0, opts)
        thetas, losses, gen = [], [], []

        def tell(X: np.ndarray, f: np.ndarray, g: int) -> None:
            thetas.append(X)
            losses.append(f)
            gen.extend([g] * len(X))
            es.tell(list(X), [float(v) if np.isfinite(v) else _PENALTY for v in f])

        for g, (X_saved, f_saved) in enumerate(zip(*_load_state(state), strict=True) if state else ()):
            X = np.asarray(es.ask(), np.float64)
            if X.shape != X_saved.shape or not np.array_equal(X, X_saved):
                raise ValueError(
                    f"the saved CMA-ES search does not replay at generation {g} (another config?)"
                )
            tell(X_saved, f_saved, g)
        for g in range(len(thetas), gens):
            X = np.asarray(es.ask(), np.float64)
            tell(X, np.asarray(evaluate(X), np.float64), g)
            if on_generation is not None:
                on_generation(_state_bytes(thetas, losses), g)
    thetas, losses, gen = thetas[:gens], losses[:gens], gen[: gens * lam]
    return {
        "thetas": np.concatenate(thetas),
        "losses": np.concatenate(losses),
        "generation": np.asarray(gen),
        "popsize": lam,
        "generations": gens,
        "warnings": sorted({str(w.message) for w in caught}),
    }
