"""Summary statistics: the Wilson score interval of a success rate and its error
bars, the per-condition summary of a study's episode table, and the distribution
of error magnitudes used by the depth tables. The plots and the runners both use
it (plotting does not depend on a runner).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from jaxservo.study import CONDITION_COLUMNS

#: The standard normal quantile of 0.975: a two-sided 95 % interval.
Z95 = 1.959963984540054


def wilson_interval(k, n, z: float = Z95) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval (95 % by default) of the binomial proportion ``k / n``,
    elementwise over broadcast arrays; returns ``(lo, hi)`` as float arrays.

    The bounds hold ``0 <= lo <= k / n <= hi <= 1`` exactly in floating point
    (``k / n`` as NumPy divides it), with ``lo = 0`` at ``k = 0`` and ``hi = 1`` at
    ``k = n``; both are NaN where ``n = 0``. ``k`` must lie in ``[0, n]``."""
    k, n = np.broadcast_arrays(np.asarray(k, np.float64), np.asarray(n, np.float64))
    if np.any((k < 0) | (k > n)):
        raise ValueError("wilson_interval: k must lie in [0, n]")
    z2 = float(z) * float(z)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = k / n
        den = n + z2
        centre = (k + 0.5 * z2) / den
        half = z * np.sqrt(k * (n - k) / n + 0.25 * z2) / den
        # the roots of (p_hat - p)^2 = z^2 p (1 - p) / n, kept on their side of p_hat
        # (rounding puts them a hair past it, or past 0 and 1, at k = 0 and k = n)
        lo = np.minimum(np.maximum(centre - half, 0.0), p)
        hi = np.maximum(np.minimum(centre + half, 1.0), p)
    lo = np.where(k == 0, 0.0, lo)
    hi = np.where(k == n, 1.0, hi)
    empty = ~(n > 0)
    return np.where(empty, np.nan, lo), np.where(empty, np.nan, hi)


def interval_yerr(centre, lo, hi) -> np.ndarray:
    """Error-bar lengths ``(2, N)`` of points ``centre`` with intervals ``[lo, hi]``
    (matplotlib's ``yerr``): ``centre - lo`` and ``hi - centre``, never negative
    (NaN stays NaN: matplotlib draws no bar)."""
    centre, lo, hi = (np.asarray(x, np.float64).ravel() for x in (centre, lo, hi))
    return np.vstack([np.maximum(centre - lo, 0.0), np.maximum(hi - centre, 0.0)])


def error_summary(x) -> dict:
    """The distribution of the magnitudes ``|x|`` (any shape, flattened): ``n``,
    ``median``, ``rms``, ``p90``, ``p99`` and ``max``; only ``{"n": 0}`` when ``x``
    is empty."""
    x = np.abs(np.asarray(x, np.float64).ravel())
    if x.size == 0:
        return {"n": 0}
    return {
        "n": int(x.size),
        "median": float(np.median(x)),
        "rms": float(np.sqrt(np.mean(x * x))),
        "p90": float(np.quantile(x, 0.9)),
        "p99": float(np.quantile(x, 0.99)),
        "max": float(np.max(x)),
    }


def condition_summary(df):
    """One row per condition (pandas): episodes, valid starts, success rate with its
    95 % Wilson interval, median and 90th-percentile settling time of the converged
    episodes (settled for the dwell, ``scenario.settle_dwell_s``), the valid
    starts in the band at the last frame but not for the dwell
    (``in_band_only_at_end``: too late to tell), and medians of the final pixel
    error and depth errors."""
    import pandas as pd

    rows = []
    for c, g in df.groupby("condition", sort=True):
        ok = g[g["start_ok"]]
        conv = ok[ok["converged"]]
        n, k = len(ok), int(ok["converged"].sum())
        # In the band at the last frame, but not for the dwell (tables from
        # before the column: none known).
        late = (
            ok["in_band_at_end"].to_numpy(bool) & ~ok["converged"].to_numpy(bool)
            if "in_band_at_end" in ok
            else []
        )
        lo, hi = wilson_interval(k, n)
        t = conv["settling_time_s"].to_numpy()
        row = {name: g[name].iloc[0] for name in CONDITION_COLUMNS}
        row.update(
            condition=int(c),
            episodes=len(g),
            valid_starts=n,
            converged=k,
            in_band_only_at_end=int(np.sum(late)),
            success_rate=k / n if n else np.nan,
            success_lo=float(lo),
            success_hi=float(hi),
            settling_median_s=float(np.median(t)) if t.size else np.nan,
            settling_p90_s=float(np.percentile(t, 90)) if t.size else np.nan,
            final_error_median_px=float(ok["final_pixel_error_px"].median()) if n else np.nan,
            left_image_rate=float(ok["left_image"].mean()) if n else np.nan,
            joint_limit_rate=float(ok["joint_limit"].mean()) if n else np.nan,
            singular_rate=float(ok["singular"].mean()) if n else np.nan,
            depth_error_first_median=float(ok["depth_error_first"].median()) if n else np.nan,
            depth_error_rms_median=float(ok["depth_error_rms"].median()) if n else np.nan,
        )
        rows.append(row)
    cols = ["condition", *CONDITION_COLUMNS] + [
        k for k in rows[0] if k not in CONDITION_COLUMNS and k != "condition"
    ]
    return pd.DataFrame(rows)[cols]


def format_sig(x, digits: int = 3) -> str:
    """``x`` with ``digits`` significant figures, for tables whose values span
    decades (a fixed ``{:.3f}`` prints a relative error of 1e-5 as 0.000).

    Integers (and integral floats below 1e15) print in full, booleans as
    ``True``/``False``; ``1.234e-5`` prints as ``1.23e-05``, ``0.5`` as ``0.5``,
    ``1234.5`` as ``1230``; 0 as ``0``; NaN and infinities as ``nan``, ``inf``,
    ``-inf``. Exponents are used below 1e-4 and from 1e6 on."""
    if isinstance(x, (bool, np.bool_)):
        return str(bool(x))
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    x = float(x)
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    if x == 0:
        return "0"
    if x.is_integer() and abs(x) < 1e15:
        return str(int(x))
    e = math.floor(math.log10(abs(x)))
    if digits <= e < 6:  # e.g. 1234.5 -> 1230, not 1.23e+03
        return f"{round(x, digits - 1 - e):.0f}"
    return f"{x:.{digits}g}"


def summary_columns(s) -> list[str]:
    """The columns of the text summary of :func:`condition_summary`'s table ``s``:
    the condition, the factors that vary, the success rate and its interval, the
    valid starts in the band only at the end (not for the dwell), the settling
    times and the median errors."""
    varying = [c for c in CONDITION_COLUMNS if s[c].nunique() > 1]
    cols = [
        "condition",
        *varying,
        "valid_starts",
        "success_rate",
        "success_lo",
        "success_hi",
        "in_band_only_at_end",
    ]
    return cols + ["settling_median_s", "settling_p90_s", "final_error_median_px", "depth_error_first_median"]


def format_condition_summary(s, digits: int = 3) -> str:
    """The summary as a fixed-width text table (varying factors only), floats
    with ``digits`` significant figures (:func:`format_sig`)."""
    cols = summary_columns(s)
    fmt = {c: functools.partial(format_sig, digits=digits) for c in cols if s[c].dtype.kind == "f"}
    return s[cols].to_string(index=False, formatters=fmt)
