"""jaxservo.stats at the edges of the statistics (issue 15, section 3): the Wilson
interval against two independent oracles, error bars that are never negative, and
the study figures and summary of studies whose conditions all succeed, all fail,
or both, for many episode counts (matplotlib warnings are errors here)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pandas as pd
import pytest
import scipy.stats
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxservo import plots, study_runner
from jaxservo.stats import (
    Z95,
    condition_summary,
    error_summary,
    format_condition_summary,
    interval_yerr,
    wilson_interval,
)
from jaxservo.study import EPISODE_DOCS, METRIC_DOCS, StudyConfig

#: Largest |difference| allowed between wilson_interval and an oracle (a few ulp of 1).
ORACLE_ATOL = 1e-12

N = np.arange(1, 1001)


def _edge_counts():
    """Every n in 1..1000 with k in {0, 1, n - 1, n}, flattened."""
    k = np.stack([np.zeros_like(N), np.ones_like(N), N - 1, N]).ravel()
    return k, np.tile(N, 4)


def _check_bounds(k, n, lo, hi):
    p = k / n
    assert np.all(lo >= 0) and np.all(hi <= 1)
    assert np.all(lo <= p) and np.all(p <= hi), "an interval does not hold its rate"
    assert np.all(lo[k == 0] == 0.0) and np.all(hi[k == n] == 1.0)
    yerr = interval_yerr(p, lo, hi)
    assert yerr.shape == (2, p.size) and np.all(yerr >= 0)


def test_wilson_interval_every_n_to_1000_at_the_edges():
    """0 <= lo <= k/n <= hi <= 1 exactly, lo = 0 at k = 0, hi = 1 at k = n and
    non-negative error bars, for every n <= 1000 and k in {0, 1, n-1, n}; the
    bounds are SciPy's Wilson interval (binomtest(...).proportion_ci)."""
    k, n = _edge_counts()
    lo, hi = wilson_interval(k, n)
    assert lo.shape == hi.shape == k.shape
    _check_bounds(k, n, lo, hi)
    ref = np.array(
        [
            tuple(scipy.stats.binomtest(int(a), int(b)).proportion_ci(0.95, method="wilson"))
            for a, b in zip(k, n, strict=True)
        ]
    )
    np.testing.assert_allclose(lo, ref[:, 0], rtol=0, atol=ORACLE_ATOL)
    np.testing.assert_allclose(hi, ref[:, 1], rtol=0, atol=ORACLE_ATOL)


def _quadratic_roots(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson bounds as the roots in p of (k/n - p)^2 = z^2 p (1 - p) / n, i.e.
    (1 + z^2/n) p^2 - (2 k/n + z^2/n) p + (k/n)^2 = 0 (numpy's companion-matrix roots)."""
    ph, c = k / n, z * z / n
    r = np.sort(np.real(np.roots([1 + c, -(2 * ph + c), ph * ph])))
    return float(r[0]), float(r[-1])


@settings(max_examples=300, deadline=None)
@given(n=st.integers(1, 10**6), data=st.data())
def test_wilson_interval_property(n, data):
    """Any 0 <= k <= n <= 10^6: the bounds hold the rate and are the two roots of
    the Wilson quadratic."""
    k = data.draw(st.one_of(st.integers(0, n), st.sampled_from([0, 1, n - 1, n])))
    lo, hi = wilson_interval(k, n)
    assert lo.shape == hi.shape == ()
    _check_bounds(np.array([k]), np.array([n]), np.atleast_1d(lo), np.atleast_1d(hi))
    rlo, rhi = _quadratic_roots(k, n)
    assert lo == pytest.approx(max(rlo, 0.0), rel=0, abs=1e-10)
    assert hi == pytest.approx(min(rhi, 1.0), rel=0, abs=1e-10)


def test_wilson_interval_shapes_and_invalid_counts():
    lo, hi = wilson_interval(np.array([[0], [3]]), np.array([3, 3, 5]))  # broadcast
    assert lo.shape == hi.shape == (2, 3)
    assert lo[0, 0] == 0.0 and hi[1, 1] == 1.0 and lo[1, 2] <= 0.6 <= hi[1, 2]
    assert all(np.isnan(wilson_interval(0, 0)))  # no valid start: no interval
    with pytest.raises(ValueError, match="k must lie in"):
        wilson_interval(4, 3)
    with pytest.raises(ValueError, match="k must lie in"):
        wilson_interval(-1, 3)
    assert study_runner.wilson_interval is wilson_interval  # still importable there


def test_interval_yerr_never_negative():
    """A bound a hair on the wrong side of its point gives a zero bar, not a negative
    one; NaN stays NaN (no bar)."""
    yerr = interval_yerr([1.0, 0.0, 0.5, np.nan], [0.9, 1e-17, 0.2, np.nan], [1 - 1e-16, 0.3, 0.7, np.nan])
    assert yerr[1, 0] == 0.0 and yerr[0, 1] == 0.0  # hi < centre, lo > centre by rounding
    np.testing.assert_allclose(yerr[:, :3], [[0.1, 0.0, 0.3], [0.0, 0.3, 0.2]], rtol=0, atol=1e-15)
    assert np.all(yerr[:, :3] >= 0) and np.isnan(yerr[:, 3]).all()


def test_error_summary():
    s = error_summary(np.array([[-3.0, 4.0]]))
    assert s["n"] == 2 and s["median"] == 3.5 and s["max"] == 4.0
    assert s["rms"] == pytest.approx(math.sqrt(12.5))
    assert s["p90"] == pytest.approx(3.9) and s["p99"] == pytest.approx(3.99)
    assert error_summary([]) == {"n": 0}


# --------------------------------------------------------------------------- study tables


def _episodes(n: int, converged: list[int], *, rules=("paper", "desired"), noise=(0.0, 1.0)) -> pd.DataFrame:
    """A synthetic episode table with the study's columns: one condition per
    (interaction form, noise level, rounding), ``n`` valid starts each (plus one invalid
    start), the first ``converged[c % len(converged)]`` of condition c converged."""
    rng = np.random.default_rng(n)
    base = StudyConfig().conditions[0]
    conds = [
        {**base, "interaction": r, "noise_px": s, "rounding": rnd}
        for rnd in (True, False)
        for s in noise
        for r in rules
    ]
    rows = []
    for c, cond in enumerate(conds):
        k = converged[c % len(converged)]
        for pose in range(n + 1):
            start_ok = pose < n
            conv = start_ok and pose < k
            rows.append(
                {
                    "episode": c * (n + 1) + pose,
                    "condition": c,
                    "pose": pose,
                    **cond,
                    "start_ok": start_ok,
                    "converged": conv,
                    "settling_time_s": rng.uniform(0.5, 4.0) if conv else np.inf,
                    "final_pixel_error_px": rng.uniform(0, 2) if conv else rng.uniform(5, 50),
                    "left_image": not conv and pose % 2 == 0,
                    "joint_limit": False,
                    "singular": False,
                    "initial_depth_m": rng.uniform(0.3, 1.2),
                    "depth_error_first": 0.0 if cond["noise_px"] == 0 else rng.uniform(1e-4, 1e-2),
                    "depth_error_rms": rng.uniform(1e-5, 1e-2),
                }
            )
    df = pd.DataFrame(rows)
    for col in {**EPISODE_DOCS, **METRIC_DOCS}:
        if col not in df:
            df[col] = np.nan
    return df


CASES = {
    "all": lambda n: [n],
    "none": lambda n: [0],
    "mixed": lambda n: [0, 1, max(n - 1, 0), n],
}


def _texts(fig) -> list[str]:
    return [t.get_text() for ax in fig.axes for t in ax.texts]


def _has_legend(fig) -> bool:
    return any(ax.get_legend() is not None for ax in fig.axes)


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("n", [1, 2, 3, 7, 63, 65, 100, 1000])
def test_study_figures_at_the_edges(tmp_path, n, case):
    """All, none or some episodes converge: the summary's intervals hold their rates,
    the three PNGs are written without a warning, and a study in which nothing
    converged says so in its figures instead of an empty legend."""
    df = _episodes(n, CASES[case](n))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # e.g. "No artists with labels found", negative yerr
        s = condition_summary(df)
        assert (s["valid_starts"] == n).all() and (s["episodes"] == n + 1).all()
        rate = s["success_rate"].to_numpy()
        assert np.all(s["success_lo"] <= rate) and np.all(rate <= s["success_hi"])
        assert np.all(s["success_lo"] >= 0) and np.all(s["success_hi"] <= 1)
        assert "success_rate" in format_condition_summary(s)
        figs = plots.build_study_figures(df)
        assert tuple(figs) == plots.STUDY_FIGURES
        nothing = not df["converged"].any()
        settle = figs["settling_times.png"]
        assert ("no converged episode" in _texts(settle)) == nothing
        assert _has_legend(settle) != nothing
        assert ("no episode converged" in _texts(figs["success_vs_noise.png"])) == nothing
        assert _has_legend(figs["success_vs_noise.png"])
        if n in (1, 63, 1000):  # writing PNGs is the slow part: a few of the counts
            paths = plots.study_figures(df, tmp_path)
            assert [p.name for p in paths] == list(plots.STUDY_FIGURES)
            for p in paths:
                assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_study_figures_single_condition_nan_times_and_no_valid_start(tmp_path):
    """One condition; converged episodes with NaN settling times (left out of the
    histogram); NaN first-image depths; and a study with no valid start at all."""
    df = _episodes(5, [3], rules=("paper",), noise=(0.5,))
    df = df[df["rounding"]].reset_index(drop=True)
    assert df["condition"].nunique() == 1
    df.loc[df["converged"], "settling_time_s"] = np.nan
    df["depth_error_first"] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = condition_summary(df)
        assert len(s) == 1 and s["converged"].item() == 3
        figs = plots.build_study_figures(df)
        assert "no converged episode" in _texts(figs["settling_times.png"])  # none has a time
        assert "no valid, non-zero first-image depth error" in _texts(figs["depth_error.png"])
        assert len(plots.study_figures(df, tmp_path)) == 3

        df["start_ok"] = False
        df["converged"] = False
        s = condition_summary(df)
        assert s["valid_starts"].item() == 0 and np.isnan(s["success_lo"].item())
        figs = plots.build_study_figures(df)
        assert "no valid start" in _texts(figs["success_vs_noise.png"])
        assert "no converged episode" in _texts(figs["settling_times.png"])
        assert len(plots.study_figures(df, tmp_path)) == 3
