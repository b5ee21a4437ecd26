"""Global sensitivity analysis through SALib: the designs (Saltelli's sampling
for Sobol' indices, Morris's one-at-a-time trajectories) and their indices.

Pure functions of arrays (no plotting, no files): :func:`sample` gives the
design matrix of continuous factors with bounds, :func:`blocks` the rows that
must share their unlisted random inputs, and :func:`analyze` the indices of one
output evaluated on the design's rows, in order. A study
(:class:`jaxservo.study.DesignConfig`) and the tests' Ishigami check call the
same three functions.

Sobol' indices (``method="sobol"``) are first-order ``S1`` and total ``ST``
(Saltelli et al. 2010 estimators, ``calc_second_order=False``: ``N (D + 2)``
rows for ``N`` base samples of ``D`` factors), each with the half-width
``*_conf`` of its bootstrap confidence interval at ``conf_level`` (SALib: the
normal quantile times the standard deviation of the index over ``bootstrap``
resamples of the base samples). Morris (``method="morris"``, ``r (D + 1)``
rows for ``r`` trajectories) gives ``mu``, ``mu_star`` (mean absolute
elementary effect, in output units per factor range) and ``sigma`` (their
standard deviation), with ``mu_star_conf`` (SALib's bootstrap) and
``sigma_conf`` (the same bootstrap of the elementary effects, here).
"""

from __future__ import annotations

import warnings

import numpy as np

#: The design methods.
METHODS = ("sobol", "morris")


def problem(bounds: dict[str, tuple[float, float]]) -> dict:
    """SALib's problem dict of the factors ``bounds`` (name -> (low, high)), in order."""
    return {
        "num_vars": len(bounds),
        "names": list(bounds),
        "bounds": [[float(lo), float(hi)] for lo, hi in bounds.values()],
    }


def n_rows(method: str, samples: int, n_factors: int) -> int:
    """Rows of a design: ``samples (D + 2)`` (Sobol') or ``samples (D + 1)`` (Morris)."""
    return samples * (n_factors + (2 if method == "sobol" else 1))


def sample(
    method: str, bounds: dict[str, tuple[float, float]], samples: int, *, levels: int = 4, seed: int = 0
) -> np.ndarray:
    """The design matrix ``(n_rows, D)`` in the factors' units: Saltelli's
    sampling of a scrambled Sobol' sequence (``samples`` base samples, a power
    of 2) or ``samples`` Morris trajectories on a grid of ``levels`` levels.
    Deterministic in ``seed``."""
    from SALib.sample import morris, sobol

    p = problem(bounds)
    if method == "sobol":
        return sobol.sample(p, samples, calc_second_order=False, seed=seed)
    if method == "morris":
        return morris.sample(p, samples, num_levels=levels, seed=seed)
    raise ValueError(f"unknown design method {method!r} (one of {', '.join(METHODS)})")


def blocks(method: str, samples: int, n_factors: int) -> np.ndarray:
    """For each design row, the index of the random draw (initial pose, noise)
    it uses: rows whose outputs the estimator differences share one. Sobol':
    rows ``A_j`` and ``AB_ij`` of base sample ``j`` share draw ``2 j`` and
    ``B_j`` has its own, ``2 j + 1`` (so ``B_j`` and ``AB_ij`` share only factor
    ``i``, as the estimators assume of an unlisted random input); Morris: the
    rows of trajectory ``t`` share draw ``t`` (its elementary effects are
    those of the factors alone)."""
    D = n_factors
    if method == "sobol":
        k = np.arange(D + 2)
        return (2 * np.arange(samples)[:, None] + (k == D + 1)[None, :]).ravel()
    return np.repeat(np.arange(samples), D + 1)


def _constant(y: np.ndarray) -> bool:
    return not np.ptp(y) > np.finfo(np.float64).eps * max(1.0, float(np.max(np.abs(y))))


def _elementary_effects(X: np.ndarray, Y: np.ndarray, bounds, levels: int) -> np.ndarray:
    """Morris elementary effects ``(D, r)`` in output units per factor range
    (SALib's convention: a step of ``delta = levels / (2 (levels - 1))``)."""
    D = X.shape[1]
    lo, hi = (np.asarray(v, np.float64) for v in zip(*bounds.values(), strict=True))
    U = ((X - lo) / (hi - lo)).reshape(-1, D + 1, D)
    y = Y.reshape(-1, D + 1)
    dx = np.diff(U, axis=1)  # (r, D, D): one factor moves per step
    dy = np.diff(y, axis=1)  # (r, D)
    which = np.argmax(np.abs(dx), axis=2)  # (r, D) the factor of each step
    sign = np.sign(np.take_along_axis(dx, which[..., None], axis=2)[..., 0])
    delta = levels / (2.0 * (levels - 1))
    ee = np.empty((D, y.shape[0]))
    for t in range(y.shape[0]):
        ee[which[t], t] = sign[t] * dy[t] / delta
    return ee


def analyze(
    method: str,
    bounds: dict[str, tuple[float, float]],
    X: np.ndarray,
    Y: np.ndarray,
    *,
    levels: int = 4,
    bootstrap: int = 200,
    conf_level: float = 0.95,
    seed: int = 0,
) -> dict:
    """The indices of output ``Y`` (one value per row of the design ``X`` of
    :func:`sample`, in order), by index name, each a list over the factors:
    ``S1, S1_conf, ST, ST_conf`` (Sobol') or ``mu, mu_star, mu_star_conf,
    sigma, sigma_conf`` (Morris); ``*_conf`` is the half-width of the bootstrap
    interval at ``conf_level``. Also ``names``, ``n`` (rows), ``mean`` and
    ``std`` of ``Y``, and ``note``: None, or why the indices are NaN (a constant
    or non-finite output). Deterministic in ``seed``."""
    from SALib.analyze import morris, sobol
    from scipy.stats import norm  # SALib's own dependency

    X = np.asarray(X, np.float64)
    Y = np.asarray(Y, np.float64)
    names = list(bounds)
    D = len(names)
    keys = ("S1", "S1_conf", "ST", "ST_conf") if method == "sobol" else (
        "mu", "mu_star", "mu_star_conf", "sigma", "sigma_conf"
    )  # fmt: skip
    out = {"names": names, "n": int(Y.size), "note": None}
    bad = int(np.sum(~np.isfinite(Y)))
    out["mean"] = float(np.mean(Y)) if Y.size and not bad else float("nan")
    out["std"] = float(np.std(Y)) if Y.size and not bad else float("nan")
    if bad or _constant(Y):
        out["note"] = f"{bad} non-finite output values" if bad else "a constant output: no variance to share"
        return {**out, **{k: [float("nan")] * D for k in keys}}
    p = problem(bounds)
    rng = np.random.default_rng(seed)  # a Generator: SALib's sobol ignores an integer seed of 0
    with warnings.catch_warnings():
        # A bootstrap resample of a nearly constant output (a success flag that
        # is almost always true) is constant: SALib warns and counts it as 0.
        warnings.filterwarnings("ignore", message="Constant values encountered", category=UserWarning)
        if method == "sobol":
            s = sobol.analyze(
                p, Y, calc_second_order=False, num_resamples=bootstrap, conf_level=conf_level, seed=rng
            )
            return {**out, **{k: [float(v) for v in s[k]] for k in keys}}
        s = morris.analyze(
            p, X, Y, num_resamples=bootstrap, conf_level=conf_level, num_levels=levels, seed=rng
        )
    ee = _elementary_effects(X, Y, bounds, levels)
    idx = rng.integers(ee.shape[1], size=(bootstrap, ee.shape[1]))
    z = norm.ppf(0.5 + conf_level / 2)
    sigma_conf = z * np.std(np.std(ee[:, idx], axis=2, ddof=1), axis=1, ddof=1)
    res = {k: [float(v) for v in s[k]] for k in ("mu", "mu_star", "mu_star_conf", "sigma")}
    return {**out, **res, "sigma_conf": [float(v) for v in sigma_conf]}


def indices_rows(results: dict[str, dict]) -> list[dict]:
    """The indices of several outputs (output name -> :func:`analyze` result) as
    flat rows ``{output, factor, <index>: value, ...}``, one per output and factor."""
    rows = []
    for output, r in results.items():
        keys = [k for k in r if isinstance(r[k], list) and k != "names"]
        for i, name in enumerate(r["names"]):
            rows.append({"output": output, "factor": name, **{k: r[k][i] for k in keys}})
    return rows


def format_indices(results: dict[str, dict]) -> str:
    """A fixed-width text table of :func:`indices_rows` (``index +- half-width``)."""
    lines = []
    for output, r in results.items():
        pairs = [("S1", "S1_conf"), ("ST", "ST_conf")] if "S1" in r else [
            ("mu_star", "mu_star_conf"), ("sigma", "sigma_conf")
        ]  # fmt: skip
        head = f"{output} (n={r['n']}, mean {r['mean']:.4g}, std {r['std']:.4g})"
        lines.append(head + (f": {r['note']}" if r["note"] else ""))
        lines.append("  " + f"{'factor':<16}" + "".join(f"{a:>22}" for a, _ in pairs))
        for i, name in enumerate(r["names"]):
            cells = "".join(f"{r[a][i]:>12.4f} +- {r[b][i]:<6.4f}" for a, b in pairs)
            lines.append("  " + f"{name:<16}" + cells)
    return "\n".join(lines)
