"""Figures as PNG files: an arm run (the equivalents of the paper's Figs. 6-9) and a
Monte Carlo study (success rate, depth error, settling times).

Kept out of the numerical core: it takes numpy arrays (an :class:`ArmRollout`
converted with ``np.asarray``) and writes files, with matplotlib's object-oriented
API (no pyplot backend is switched: a notebook keeps its own).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxservo.stats import interval_yerr, wilson_interval

VERTEX_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red")


def preload() -> None:
    """Import matplotlib's figure, Agg and 3D modules and draw one small figure
    (fonts loaded), so that the figures that follow start at once: the CLI runs
    it in a thread while the rollout computes (the GIL is free then)."""
    import io as _io

    from matplotlib.figure import Figure
    from mpl_toolkits.mplot3d import Axes3D  # noqa: F401 (the "3d" projection)

    fig = Figure(figsize=(1, 1))
    fig.subplots().set_title("x")
    fig.savefig(_io.BytesIO(), format="png", dpi=20)


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=120)  # Agg, by the file's extension; no backend is switched
    return path


def arm_figures(history, uv_star: np.ndarray, image_size: tuple[int, int], out: str | Path) -> list[Path]:
    """Write Figs. 6-9 and a pixel/depth error figure into ``out``; returns the paths.

    ``history`` is an :class:`jaxservo.sim_arm.ArmHistory` of numpy arrays.
    """
    from matplotlib.figure import Figure

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    h = history
    t = h.t
    paths = []

    fig = Figure(figsize=(6.4, 5.2))
    ax = fig.subplots()
    for i in range(4):
        ax.plot(h.uv[:, i, 0], h.uv[:, i, 1], color=VERTEX_COLORS[i], lw=1.2, label=f"vertex {i + 1}")
        ax.plot(*h.uv[0, i], "o", color=VERTEX_COLORS[i], ms=5)
        ax.plot(*uv_star[i], "x", color="k", ms=8)
    ax.set_xlim(0, image_size[0])
    ax.set_ylim(image_size[1], 0)
    ax.set_aspect("equal")
    ax.set_xlabel("u [px]")
    ax.set_ylabel("v [px]")
    ax.set_title("Fig. 6: feature trajectories in the image (o start, x desired)")
    ax.legend(loc="best", fontsize=8)
    paths.append(_save(fig, out / "fig6_image_trajectories.png"))

    fig = Figure(figsize=(6.4, 5.2))
    ax = fig.add_subplot(projection="3d")
    p = h.p_ee
    ax.plot(p[:, 0], p[:, 1], p[:, 2], lw=1.5)
    ax.scatter(*p[0], color="tab:green", label="start")
    ax.scatter(*p[-1], color="tab:red", label="end")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title("Fig. 7: end-effector trajectory (robot frame)")
    ax.legend(fontsize=8)
    paths.append(_save(fig, out / "fig7_end_effector_trajectory.png"))

    for name, sl, unit, scale, title in (
        (
            "fig8_translational_velocity.png",
            slice(0, 3),
            "mm/s",
            1e3,
            "Fig. 8: end-effector translational velocity",
        ),
        (
            "fig9_angular_velocity.png",
            slice(3, 6),
            "deg/s",
            180 / np.pi,
            "Fig. 9: end-effector angular velocity",
        ),
    ):
        fig = Figure(figsize=(6.4, 3.6))
        ax = fig.subplots()
        for j, axis in enumerate("xyz"):
            ax.plot(t, h.v_ee[:, sl][:, j] * scale, label=axis)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"[{unit}]")
        ax.set_title(title + " (robot frame)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        paths.append(_save(fig, out / name))

    fig = Figure(figsize=(6.4, 5.2))
    a1, a2 = fig.subplots(2, 1, sharex=True)
    a1.semilogy(t, np.maximum(h.pixel_error, 1e-3))
    a1.set_ylabel("largest vertex error [px]")
    a1.grid(alpha=0.3)
    rel = 100 * (h.z_est - h.z_true) / h.z_true
    for i in range(4):
        a2.plot(t, rel[:, i], color=VERTEX_COLORS[i], lw=0.8, label=f"vertex {i + 1}")
    a2.set_ylabel("depth error [%]")
    a2.set_xlabel("t [s]")
    a2.grid(alpha=0.3)
    a2.legend(fontsize=8, ncol=4)
    paths.append(_save(fig, out / "errors.png"))
    return paths


#: The files :func:`study_figures` writes, in order.
STUDY_FIGURES = ("success_vs_noise.png", "depth_error.png", "settling_times.png")

#: Relative depth errors below this are float round-off (an exact solve from
#: exact, real-valued pixels gives about 1e-13): drawn clipped to it, on a
#: marked "round-off" band, so that the log axis starts at a meaningful value.
DEPTH_ERROR_FLOOR = 1e-9

#: One marker per rule (``interaction/depth_source``), and one line style; the
#: rounding mode is the marker fill (integer pixels: filled, real: hollow) and
#: a small horizontal offset.
RULE_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*", "<", ">", "h", "p")
RULE_LINESTYLES = ("-", "--", ":", "-.")


def _pooled_success(df, by: list[str]):
    """Success rate and 95 % Wilson interval of the valid starts, pooled over the
    factors not in ``by``."""
    ok = df[df["start_ok"].astype(bool)]
    g = ok.groupby(by, sort=True)["converged"].agg(["sum", "count"]).reset_index()
    k, n = g["sum"].to_numpy(np.float64), g["count"].to_numpy(np.float64)
    lo, hi = wilson_interval(k, n)
    g["rate"] = k / n
    g["lo"], g["hi"] = lo, hi
    return g


def _note(ax, text: str) -> None:
    """``text`` in the middle of the axes (an empty panel says why it is empty)."""
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", fontsize=11, color="0.35")


def _legend_or_note(ax, empty: str, **kw) -> None:
    """A legend if the axes hold labelled artists, else the note ``empty`` (a legend
    of nothing would only warn)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kw)
    else:
        _note(ax, empty)


def _pixels(rnd) -> str:
    return "integer" if rnd else "real"


def _rule_styles(rules) -> dict:
    """``rule -> (marker, linestyle)``, distinct for up to 48 rules (markers cycle
    first, then line styles)."""
    m, ls = len(RULE_MARKERS), len(RULE_LINESTYLES)
    return {r: (RULE_MARKERS[i % m], RULE_LINESTYLES[(i // m + i) % ls]) for i, r in enumerate(sorted(rules))}


def _with_rule(df):
    return df.assign(rule=df["interaction"].astype(str) + "/" + df["depth_source"].astype(str))


def success_series(df) -> list[dict]:
    """The series of the success-against-noise figure, one per (rule, rounding),
    as drawn: ``rule``, ``rounding``, ``label``, ``noise`` (the noise levels),
    ``x`` (the plotted positions: ``noise`` plus the series' offset),
    ``offset``, ``rate``, ``lo``, ``hi`` (95 % Wilson interval), ``k``, ``n``,
    ``marker``, ``linestyle``, ``fillstyle``.

    Every series is shifted by its own small offset (about 1.5 % of the noise
    range apart, centred on the true level), so that curves with equal rates
    stay visible side by side."""
    df = _with_rule(df)
    g = _pooled_success(df, ["rule", "rounding", "noise_px"])
    if not len(g):
        return []
    styles = _rule_styles(g["rule"].unique())
    levels = np.unique(g["noise_px"].to_numpy(np.float64))
    span = float(levels.max() - levels.min()) if levels.size > 1 else max(float(levels.max()), 1.0)
    keys = list(g.groupby(["rule", "rounding"], sort=True).groups)
    step = 0.015 * span
    series = []
    for j, ((rule, rnd), h) in enumerate(g.groupby(["rule", "rounding"], sort=True)):
        offset = (j - 0.5 * (len(keys) - 1)) * step
        noise = h["noise_px"].to_numpy(np.float64)
        marker, ls = styles[rule]
        series.append(
            {
                "rule": rule,
                "rounding": bool(rnd),
                "label": f"{rule}, {_pixels(rnd)} pixels",
                "noise": noise,
                "offset": offset,
                "x": noise + offset,
                "rate": h["rate"].to_numpy(np.float64),
                "lo": h["lo"].to_numpy(np.float64),
                "hi": h["hi"].to_numpy(np.float64),
                "k": h["sum"].to_numpy(np.int64),
                "n": h["count"].to_numpy(np.int64),
                "marker": marker,
                "linestyle": ls,
                "fillstyle": "full" if rnd else "none",
            }
        )
    return series


def depth_error_data(df, floor: float = DEPTH_ERROR_FLOOR) -> dict:
    """The data of the depth-error figure, relative errors clipped below to
    ``floor`` (:data:`DEPTH_ERROR_FLOOR`; values under it, exact solves of 0
    included, are round-off).

    Returns ``floor`` and, for ``"first"`` (median first-image error per depth
    bin) and ``"rms"`` (each episode's rms error), one dict per (noise,
    rounding) group: ``noise``, ``rounding``, ``label``, ``x``, ``y`` (the
    clipped values, in %), ``n`` (episodes with a finite error), ``n_floor``
    (those below the floor). Episodes without a valid start, or with a NaN or
    infinite error or depth, are left out."""
    valid = df[df["start_ok"].astype(bool)]
    out = {"floor": floor, "first": [], "rms": []}

    def usable(c):
        return valid[np.isfinite(valid[c]) & (valid[c] >= 0) & np.isfinite(valid["initial_depth_m"])]

    ok = usable("depth_error_first")
    z = ok["initial_depth_m"].to_numpy(np.float64)
    edges = np.linspace(z.min(), z.max() + 1e-9, 9) if len(z) else np.linspace(0, 1, 9)
    for (noise, rnd), h in ok.groupby(["noise_px", "rounding"], sort=True):
        e = h["depth_error_first"].to_numpy(np.float64)
        b = np.digitize(h["initial_depth_m"].to_numpy(np.float64), edges) - 1
        med = np.array([np.median(e[b == i]) if np.any(b == i) else np.nan for i in range(len(edges) - 1)])
        out["first"].append(
            {
                "noise": float(noise),
                "rounding": bool(rnd),
                "label": f"sigma {noise:g} px, {_pixels(rnd)}",
                "x": 0.5 * (edges[1:] + edges[:-1]),
                "y": 100 * np.maximum(med, floor),
                "n": len(e),
                "n_floor": int(np.sum(e < floor)),
            }
        )
    for (noise, rnd), h in usable("depth_error_rms").groupby(["noise_px", "rounding"], sort=True):
        e = h["depth_error_rms"].to_numpy(np.float64)
        out["rms"].append(
            {
                "noise": float(noise),
                "rounding": bool(rnd),
                "label": f"sigma {noise:g} px, {_pixels(rnd)}",
                "x": h["initial_depth_m"].to_numpy(np.float64),
                "y": 100 * np.maximum(e, floor),
                "n": len(e),
                "n_floor": int(np.sum(e < floor)),
            }
        )
    return out


def settling_data(df, horizon: float | None = None) -> list[dict]:
    """The settling times per rule, censored episodes apart: one dict per rule
    with ``rule``, ``n`` (valid starts), ``times`` (sorted settling times of the
    episodes that settled), ``censored`` (valid starts that never settled: not
    converged, an infinite time, or a time at or past ``horizon`` when given),
    ``unknown`` (converged with a NaN time: in neither), ``late`` (valid starts
    in the settling band at the last frame but not for the dwell,
    ``in_band_at_end & ~converged``: they entered the band too late to tell;
    among the censored; 0 for a table without ``in_band_at_end``, a missing
    value counts as not in the band), ``t`` and ``fraction``
    (the fraction of the ``n`` episodes settled by time ``t``: a step function
    from 0 that ends at ``len(times) / n``, not at 1, when some are censored;
    with every episode followed to the horizon this is the Kaplan-Meier
    estimate)."""
    valid = _with_rule(df[df["start_ok"].astype(bool)])
    out = []
    for rule, h in valid.groupby("rule", sort=True):
        t = h["settling_time_s"].to_numpy(np.float64, na_value=np.nan)
        conv = h["converged"].to_numpy(bool)
        if "in_band_at_end" in h:
            band = np.nan_to_num(h["in_band_at_end"].to_numpy(np.float64, na_value=np.nan), nan=0.0) != 0
            late = int(np.sum(band & ~conv))
        else:
            late = 0
        settled = conv & np.isfinite(t)
        if horizon is not None:
            settled &= t < horizon
        unknown = conv & np.isnan(t)
        times = np.sort(t[settled])
        n = len(h)
        out.append(
            {
                "rule": rule,
                "n": n,
                "times": times,
                "censored": int(np.sum(~settled & ~unknown)),
                "unknown": int(np.sum(unknown)),
                "late": late,
                "t": np.concatenate([[0.0], times]),
                "fraction": np.arange(times.size + 1) / n,
            }
        )
    return out


def build_study_figures(df, horizon: float | None = None) -> dict:
    """The figures of :func:`study_figures` as :class:`matplotlib.figure.Figure`
    objects, by file name (:data:`STUDY_FIGURES`), unsaved. Panels with nothing to
    plot say so in a text (e.g. "no converged episode") instead of a legend.
    ``horizon``: the episodes' duration [s] (settling times at or past it are
    censored); the data drawn come from :func:`success_series`,
    :func:`depth_error_data` and :func:`settling_data`."""
    from matplotlib.figure import Figure

    figs = {}

    fig = Figure(figsize=(6.8, 4.4))
    ax = fig.subplots()
    series = success_series(df)
    for s in series:
        ax.errorbar(
            s["x"],
            s["rate"],
            yerr=interval_yerr(s["rate"], s["lo"], s["hi"]),
            capsize=3,
            marker=s["marker"],
            ls=s["linestyle"],
            fillstyle=s["fillstyle"],
            ms=6,
            lw=1.2,
            label=s["label"],
        )
    if series:
        ax.set_xticks(np.unique(np.concatenate([s["noise"] for s in series])))
    ax.set(xlabel="pixel noise sigma [px]", ylabel="success rate (95 % Wilson CI)", ylim=(-0.02, 1.02))
    ax.set_title("Convergence against pixel noise (series offset sideways)", fontsize=10)
    _legend_or_note(ax, "no valid start", fontsize=7)
    if series and sum(int(s["k"].sum()) for s in series) == 0:
        _note(ax, "no episode converged")
    ax.grid(alpha=0.3)
    figs[STUDY_FIGURES[0]] = fig

    fig = Figure(figsize=(10, 4.4))
    axes = fig.subplots(1, 2)
    d = depth_error_data(df)
    floor = 100 * d["floor"]
    styles = {True: "-", False: "--"}
    for ax, key, empty in (
        (axes[0], "first", "no valid, non-zero first-image depth error"),
        (axes[1], "rms", "no valid, non-zero depth error"),
    ):
        for s in d[key]:
            label = s["label"] + (f" ({s['n_floor']} of {s['n']} at round-off)" if s["n_floor"] else "")
            if key == "first":
                ax.plot(s["x"], s["y"], marker="o", ls=styles[s["rounding"]], label=label)
            else:
                ax.scatter(s["x"], s["y"], s=4, alpha=0.4, label=label)
        ys = np.concatenate([s["y"] for s in d[key]]) if d[key] else np.empty(0)
        ys = ys[np.isfinite(ys)]
        on_floor = any(s["n_floor"] for s in d[key])
        if on_floor:  # the round-off band, only where values lie on it
            ax.axhspan(floor / 3, floor, color="0.85", zorder=0)
            ax.axhline(floor, color="0.4", lw=0.8, ls=":")
            ax.text(
                0.01, floor, f" round-off: < {floor:g} % (exact pixels)", transform=ax.get_yaxis_transform(),
                va="bottom", fontsize=7, color="0.3",
            )  # fmt: skip
        if ys.size:  # limits first: equal values (all on the floor) still get a range
            lo = floor / 3 if on_floor else ys.min() / 2
            ax.set_ylim(lo, max(2 * ys.max(), 10 * lo))
            ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
        kw = {"fontsize": 7} if key == "first" else {"fontsize": 7, "markerscale": 3}
        _legend_or_note(ax, empty, **kw)
    axes[0].set(xlabel="true depth of the first image [m]", ylabel="median |z_est - z| / z [%]")
    axes[0].set_title("Single-image depth error against depth", fontsize=10)
    axes[1].set(xlabel="true depth of the first image [m]", ylabel="rms |z_est - z| / z over the episode [%]")
    axes[1].set_title("Depth error over each episode", fontsize=10)
    figs[STUDY_FIGURES[1]] = fig

    fig = Figure(figsize=(10, 4.4))
    a, b = fig.subplots(1, 2)
    sd = settling_data(df, horizon)
    settled = [s for s in sd if s["times"].size]
    tmax = max((float(s["times"][-1]) for s in settled), default=0.0)
    tmax = horizon if horizon is not None else (tmax if tmax > 0 else 1.0)
    bins = np.linspace(0, tmax, 31)
    styles_r = _rule_styles([s["rule"] for s in sd])
    for s in settled:
        marker, ls = styles_r[s["rule"]]
        label = f"{s['rule']}: not settled {s['censored']} of {s['n']}" + (
            f" ({s['late']} entered the band too late to tell)" if s["late"] else ""
        )
        a.step(
            np.append(s["t"], tmax),
            np.append(s["fraction"], s["fraction"][-1]),
            where="post",
            ls=ls,
            label=label,
        )
        b.hist(
            s["times"],
            bins=bins,
            histtype="step",
            lw=1.5,
            ls=ls,
            label=f"{s['rule']} (settled {s['times'].size})",
        )
    a.set(xlabel="time [s]", ylabel="fraction of valid starts settled", ylim=(-0.02, 1.02), xlim=(0, tmax))
    a.set_title("Settled by time t (not settled: censored)", fontsize=10)
    b.set(xlabel="settling time [s]", ylabel="settled episodes")
    b.set_title("Settling times of the settled episodes", fontsize=10)
    for ax in (a, b):
        _legend_or_note(ax, "no converged episode", fontsize=7)
        ax.grid(alpha=0.3)
    if sd:
        n, k = sum(s["n"] for s in sd), sum(s["censored"] for s in sd)
        b.text(
            0.98, 0.97, f"not settled: {k} of {n}", transform=b.transAxes, ha="right", va="top", fontsize=8
        )
        late = sum(s["late"] for s in sd)
        if late:  # in the band at the last frame, not for the dwell: among the not settled
            b.text(
                0.98, 0.91, f"{late} entered the band too late to tell", transform=b.transAxes,
                ha="right", va="top", fontsize=8,
            )  # fmt: skip
    figs[STUDY_FIGURES[2]] = fig
    return figs


def study_figures(df, out: Path, horizon: float | None = None) -> list[Path]:
    """The plots of a study from its episode table ``df`` (pandas): success rate
    against noise (one marker and line style per rule ``interaction/depth_source``,
    filled or hollow per rounding, each series offset sideways), first-image
    depth error against depth (one curve per noise level, round-off marked) and
    the settling times per rule (fraction settled by time, censored episodes
    counted apart, and among them those that entered the band too late to tell).
    Returns the files written (:data:`STUDY_FIGURES`, in
    ``out``); see :func:`build_study_figures`."""
    out = Path(out)
    return [_save(fig, out / name) for name, fig in build_study_figures(df, horizon).items()]


def sensitivity_figure(indices: dict[str, dict], path: str | Path) -> Path:
    """A bar figure of a design's sensitivity indices (output name ->
    :func:`jaxservo.gsa.analyze` result): one panel per output, bars per factor
    with their bootstrap intervals, S1 and ST (Sobol') or mu* and sigma (Morris);
    written to ``path`` (PNG). Outputs whose indices are NaN say why."""
    from matplotlib.figure import Figure

    n = len(indices)
    cols = min(n, 2)
    rows = -(-n // cols)
    fig = Figure(figsize=(6.0 * cols, 3.4 * rows))
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    for ax, (output, r) in zip(axes, indices.items(), strict=False):
        pairs = [("S1", "S1_conf"), ("ST", "ST_conf")] if "S1" in r else [
            ("mu_star", "mu_star_conf"), ("sigma", "sigma_conf")
        ]  # fmt: skip
        x = np.arange(len(r["names"]))
        ax.set_xticks(x, r["names"], rotation=20, fontsize=8)
        ax.set_title(output, fontsize=9)
        if r["note"]:  # NaN indices: nothing to draw
            _note(ax, r["note"])
            continue
        w = 0.38
        for k, (name, conf) in enumerate(pairs):
            ax.bar(x + (k - 0.5) * w, r[name], w, yerr=r[conf], capsize=3, label=name.replace("_star", "*"))
        ax.set_ylabel("index" if "S1" in r else f"[{output}] per factor range", fontsize=8)
        ax.axhline(0, color="0.3", lw=0.6)
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=7)
    for ax in axes[n:]:
        ax.set_axis_off()
    fig.suptitle("Sensitivity indices (bars: bootstrap confidence intervals)", fontsize=10)
    return _save(fig, Path(path))


#: The loss terms of the tuning figures, with the LossConfig weight of each.
TUNE_TERMS = (
    ("feature", None),
    ("velocity", "velocity_weight"),
    ("image", "image_weight"),
    ("torque", "torque_weight"),
)


def tune_series(rows: list[dict], last: dict, weights: dict, initial: dict) -> dict:
    """The data of the tuning figures from ``history.csv``'s rows and ``last``
    (the last update's theta: ``loss``, the terms and the tuned quantities), so
    tests check the data, not the pixels. Returns ``step`` (K+1,), ``loss``
    (K+1,), ``heldout`` (steps, losses) where evaluated, ``terms`` (each term
    times its weight, (K+1,): its share of the built-in loss) and ``quantities``
    (each tuned quantity over its initial value ``initial[name]``, (K+1,))."""
    all_rows = [*rows, last]
    col = lambda k: np.asarray([r.get(k, np.nan) for r in all_rows], float)
    held = [
        (i, r["heldout_loss"]) for i, r in enumerate(all_rows) if np.isfinite(r.get("heldout_loss", np.nan))
    ]
    terms = {}
    for name, w in TUNE_TERMS:
        terms[name] = col(name) * (1.0 if w is None else weights[w])
    return {
        "step": np.arange(len(all_rows)),
        "loss": col("loss"),
        "heldout": (np.asarray([h[0] for h in held], int), np.asarray([h[1] for h in held], float)),
        "terms": terms,
        "quantities": {q: col(q) / v for q, v in initial.items()},
    }


def tune_spend(out: str | Path, summary: dict) -> tuple[dict, float]:
    """Each method's best training loss so far against its spend, from a tuning
    run's folder ``out`` and its ``summary`` (:func:`jaxservo.run_tune`'s):
    ``({method: (spend, best_loss)}, budget)``, the spend in forward-episode
    equivalents, compiles apart (``summary["cost"]``): a gradient step costs the
    median warm gradient batch over one forward episode, a forward point its
    measured seconds; ``budget`` is what the gradient method spent (random
    search and CMA-ES stop at it). Methods whose CSV is absent are left out."""
    import pandas as pd

    out = Path(out)
    cost = summary["cost"]
    fe = cost["forward_episode_s"]

    def best(x):
        return np.minimum.accumulate(np.where(np.isfinite(x), x, np.inf))

    h = pd.read_csv(out / "history.csv")
    step = cost["gradient_batch_s"] / fe
    curves = {"gradient": (step * np.arange(1, len(h) + 1), best(h["loss"].to_numpy()))}
    for name, label in (("grid.csv", "grid"), ("random_search.csv", "random search"), ("cma.csv", "CMA-ES")):
        if (out / name).exists():
            d = pd.read_csv(out / name)
            curves[label] = (np.cumsum(d["seconds"].to_numpy()) / fe, best(d["loss"].to_numpy()))
    return curves, float(cost["budget_forward_equivalents"])


def tune_spend_figure(curves: dict, budget: float, title: str, path: str | Path) -> Path:
    """``spend.png`` of a tuning run: each method's best training loss so far
    against its spend in forward-episode equivalents (:func:`tune_spend`'s
    ``curves`` and ``budget``, the gradient method's spend, drawn as a line)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.5, 4.0))
    ax = fig.subplots()
    for (label, (x, y)), style in zip(curves.items(), ["o-", "s--", "^:", "v-."], strict=False):
        ax.plot(x, np.where(np.isfinite(y), y, np.nan), style, ms=3, label=label)
    ax.axvline(budget, color="0.5", lw=0.8, label="the gradient's spend")
    ax.set_xscale("log")
    ax.set_xlabel("forward-episode equivalents (compiles apart)")
    ax.set_ylabel("best training loss so far")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title)
    return _save(fig, Path(path))


def tune_figures(series: dict, initial: float, grid_best: float | None, out: str | Path) -> list[Path]:
    """Three figures of a tuning run (:func:`tune_series` data) into ``out``:

    - ``loss_curve.png``: the training loss per optimizer step (the last point is
      the final update's theta), the held-out loss where it was evaluated, the
      initial and the grid search's best loss;
    - ``loss_terms.png``: each weighted term of the built-in loss per step;
    - ``gains.png``: each tuned quantity over its initial value per step.
    """
    from matplotlib.figure import Figure

    out = Path(out)
    steps, losses = series["step"], series["loss"]
    fig = Figure(figsize=(6.4, 4.0))
    ax = fig.subplots()
    ax.plot(steps, losses, "o-", ms=3, lw=1.2, label="gradient descent (training batch)")
    hs, hl = series["heldout"]
    if len(hs):
        ax.plot(hs, hl, "s", ms=5, mfc="none", color="tab:green", label="held-out loss")
    ax.axhline(initial, color="0.5", ls=":", lw=1, label=f"initial gains ({initial:.4g})")
    if grid_best is not None:
        ax.axhline(grid_best, color="tab:red", ls="--", lw=1, label=f"grid search best ({grid_best:.4g})")
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("mean episode loss [s]")
    if np.any(np.asarray(losses, float) > 0):
        ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Gain tuning through the rollout")
    paths = [_save(fig, out / "loss_curve.png")]

    fig = Figure(figsize=(6.4, 4.0))
    ax = fig.subplots()
    markers = "os^v"
    for (name, values), m in zip(series["terms"].items(), markers, strict=True):
        shown = np.where(values > 0, values, np.nan)
        if np.isfinite(shown).any():
            ax.plot(steps, shown, m + "-", ms=3, lw=1.0, label=name)
        else:
            ax.plot([], [], m + "-", label=f"{name} (0 at every step)")
    ax.set_yscale("log")
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("weighted term of the mean episode loss [s]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Built-in loss terms (training batch)")
    paths.append(_save(fig, out / "loss_terms.png"))

    fig = Figure(figsize=(6.4, 4.4))
    ax = fig.subplots()
    q = series["quantities"]
    styles = ["-", "--", ":", "-."]
    for i, (name, ratio) in enumerate(q.items()):
        ax.plot(steps, ratio, styles[(i // 10) % 4], marker="os^vD<>ph*"[i % 10], ms=3, lw=1.0, label=name)
    ax.set_yscale("log")
    ax.axhline(1.0, color="0.5", lw=0.8)
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("tuned value / initial value")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=2 if len(q) > 6 else 1)
    ax.set_title("Tuned quantities (natural units in history.csv)")
    paths.append(_save(fig, out / "gains.png"))
    return paths


# --------------------------------------------------------------------------- camera images

#: BGR colours of vertices 1-4 in camera images (OpenCV drawing order is BGR).
_VERTEX_BGR = ((180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214))


def camera_overlay(
    image: np.ndarray, uv: np.ndarray | None, uv_star: np.ndarray, text: str = ""
) -> np.ndarray:
    """A BGR copy of the RGB ``image`` with the detected points ``uv`` (n, 2)
    (circles, labelled 1-n; ``None`` or NaN when not detected) and the desired
    ones ``uv_star`` (crosses) drawn, and ``text`` at the top left."""
    import cv2

    out = np.ascontiguousarray(image[:, :, ::-1])
    scale = max(1, round(out.shape[0] / 512))
    for i, (u, v) in enumerate(np.asarray(uv_star)):
        cv2.drawMarker(out, (round(u), round(v)), _VERTEX_BGR[i % 4], cv2.MARKER_CROSS, 14 * scale, scale)
    if uv is not None and np.all(np.isfinite(uv)):
        for i, (u, v) in enumerate(np.asarray(uv)):
            cv2.circle(out, (round(u), round(v)), 6 * scale, _VERTEX_BGR[i % 4], scale, cv2.LINE_AA)
            cv2.putText(
                out,
                str(i + 1),
                (round(u) + 8 * scale, round(v) - 8 * scale),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.5 * scale,
                _VERTEX_BGR[i % 4],
                scale,
                cv2.LINE_AA,
            )
    if text:
        cv2.putText(
            out,
            text,
            (10 * scale, 24 * scale),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.6 * scale,
            (0, 0, 200),
            scale,
            cv2.LINE_AA,
        )
    return out


def image_strip(tiles: list[np.ndarray], path: str | Path, *, columns: int = 4, width: int = 400) -> Path:
    """Tile BGR images (each scaled to ``width`` px wide) into one PNG, ``columns`` per row."""
    import cv2

    small = [
        cv2.resize(t, (width, round(t.shape[0] * width / t.shape[1])), interpolation=cv2.INTER_AREA)
        for t in tiles
    ]
    h = small[0].shape[0]
    rows = -(-len(small) // columns)
    sheet = np.full((rows * h, min(columns, len(small)) * width, 3), 255, np.uint8)
    for i, t in enumerate(small):
        r, c = divmod(i, columns)
        sheet[r * h : (r + 1) * h, c * width : (c + 1) * width] = t
    path = Path(path)
    if not cv2.imwrite(str(path), sheet):
        raise OSError(f"could not write {path}")
    return path


class VideoSink:
    """An MP4 file (``mp4v``) written frame by frame from BGR images (a context manager)."""

    def __init__(self, path: str | Path, fps: float, size: tuple[int, int]):
        import cv2

        self.path, self.size = Path(path), size
        self._w = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
        if not self._w.isOpened():
            raise OSError(f"OpenCV cannot write an MP4 video to {self.path}")

    def write(self, bgr: np.ndarray) -> None:
        import cv2

        if (bgr.shape[1], bgr.shape[0]) != self.size:
            bgr = cv2.resize(bgr, self.size, interpolation=cv2.INTER_AREA)
        self._w.write(bgr)

    def __enter__(self) -> VideoSink:
        return self

    def __exit__(self, *exc) -> None:
        self._w.release()


def vision_servo_figure(h: dict, mjx: dict, uv_star: np.ndarray, settle_px: float, out: str | Path) -> Path:
    """Pixel error against time (the image loop and the MJX runs ``mjx``, a dict
    label -> ArmHistory as NumPy arrays) and the image trajectories of the image
    loop and the first MJX run, in one PNG (``images_vs_mjx.png``)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.2))
    a, b = fig.subplots(1, 2)
    a.semilogy(h["t"], np.maximum(h["true_pixel_error"], 1e-3), label="images: true image")
    a.semilogy(
        h["t"],
        np.maximum(np.where(np.isfinite(h["pixel_error"]), h["pixel_error"], np.nan), 1e-3),
        label="images: detected",
        alpha=0.7,
    )
    for label, mh in mjx.items():
        a.semilogy(mh.t, np.maximum(mh.pixel_error, 1e-3), "--", label=f"MJX: {label}", lw=1)
    a.axhline(settle_px, color="grey", lw=0.8)
    a.set_xlabel("t [s]")
    a.set_ylabel("largest vertex error [px] (floor 1e-3)")
    a.legend(fontsize=8)
    first = next(iter(mjx.values()), None)
    for i in range(4):
        b.plot(h["uv"][:, i, 0], h["uv"][:, i, 1], color=VERTEX_COLORS[i], label=f"vertex {i + 1} (images)")
        if first is not None:
            b.plot(first.uv_exact[:, i, 0], first.uv_exact[:, i, 1], "--", color=VERTEX_COLORS[i], lw=0.8)
        b.plot(*uv_star[i], "x", color=VERTEX_COLORS[i])
    b.invert_yaxis()
    b.set_aspect("equal")
    b.set_xlabel("u [px]")
    b.set_ylabel("v [px]")
    b.set_title("image trajectories" + (f" (dashed: MJX, {next(iter(mjx))})" if mjx else ""))
    return _save(fig, Path(out) / "images_vs_mjx.png")
