"""The study figures and tables answer the question on the data they draw
(issue 19, part 3): equal success curves stay visible, the depth-error axis
starts at a stated round-off floor, censored settling times are counted apart,
tables keep significant figures, and a one-page report is written (for a
design study too: its design and indices per output).

These tests build pandas tables of the episode columns (no JAX program runs)."""

from __future__ import annotations

import base64
import html
import itertools
import json
import re
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from jaxservo import plots
from jaxservo.report import DESIGN_METHODS, REPORT, design_sections, table_html, write_report
from jaxservo.stats import condition_summary, format_condition_summary, format_sig
from jaxservo.study import CONDITION_COLUMNS, EPISODE_DOCS, METRIC_DOCS, StudyConfig

BASE = StudyConfig().conditions[0]
#: A number printed as zeros only (``0.000``): what a fixed 3 decimals makes of 1e-5.
FALSE_ZERO = re.compile(r"(?<![\d.])0\.0+(?![\d])")
HORIZON = 5.0


def _episodes(n=12, rules=(("paper", "estimated"), ("desired", "estimated"), ("paper", "true")), seed=0):
    """An episode table: every rule x rounding x noise in {0, 1, 2} px, ``n``
    poses each; success rates equal for every rule (the curves coincide), the
    noise-free real pixels give 1e-13 depth errors, and some episodes never
    settle (inf, or a time at the horizon); some of those were in the band at
    the last frame, not for the dwell (``in_band_at_end``: too late to tell)."""
    rng = np.random.default_rng(seed)
    rows = []
    conds = list(itertools.product(rules, (True, False), (0.0, 1.0, 2.0)))
    for c, ((inter, src), rnd, noise) in enumerate(conds):
        cond = {**BASE, "interaction": inter, "depth_source": src, "rounding": rnd, "noise_px": noise}
        for pose in range(n):
            conv = pose < n - 1 - int(noise) * 2  # the same for every rule: equal curves
            t = rng.uniform(0.5, 4.0) if conv else (np.inf if pose % 2 else HORIZON)
            if noise == 0 and not rnd:
                err = 1e-13 * rng.uniform(0.5, 2)  # round-off of exact, real pixels
            else:
                err = rng.uniform(1e-5, 1e-2)
            rows.append(
                {
                    "episode": c * n + pose,
                    "condition": c,
                    "pose": pose,
                    **cond,
                    "start_ok": pose != 0,
                    "converged": conv,
                    "in_band_at_end": conv or pose % 3 == 0,
                    "settling_time_s": t,
                    "final_pixel_error_px": rng.uniform(0, 2),
                    "left_image": False,
                    "joint_limit": False,
                    "singular": False,
                    "initial_depth_m": rng.uniform(0.3, 1.2),
                    "depth_error_first": err,
                    "depth_error_rms": err * 1.5,
                }
            )
    df = pd.DataFrame(rows)
    for col in {**EPISODE_DOCS, **METRIC_DOCS}:
        if col not in df:
            df[col] = np.nan
    return df


@pytest.fixture(autouse=True)
def _strict():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield


# ------------------------------------------------------------------ 1: success vs noise


def test_success_series_distinct_styles_and_offsets():
    df = _episodes()
    series = plots.success_series(df)
    assert len(series) == 6  # 3 rules x 2 rounding modes
    rules = {s["rule"]: (s["marker"], s["linestyle"]) for s in series}
    assert len(set(rules.values())) == len(rules) == 3  # one (marker, line style) per rule
    for s in series:  # the style is the rule's, whatever the rounding
        assert (s["marker"], s["linestyle"]) == rules[s["rule"]]
        assert s["fillstyle"] == ("full" if s["rounding"] else "none")
    keys = [(s["marker"], s["linestyle"], s["fillstyle"]) for s in series]
    assert len(set(keys)) == len(series)  # every series is told apart
    # the rates are equal (the data's construction), so the offsets must separate them
    for a, b in itertools.combinations(series, 2):
        np.testing.assert_array_equal(a["noise"], b["noise"])
        np.testing.assert_allclose(a["rate"], b["rate"])
        assert not np.any(np.isclose(a["x"], b["x"]))
    offsets = np.array([s["offset"] for s in series])
    assert np.all(np.abs(offsets) <= 0.05 * 2.0)  # small against the noise range
    assert abs(offsets.mean()) < 1e-12  # centred on the true level


def test_success_figure_draws_the_series():
    df = _episodes()
    series = plots.success_series(df)
    ax = plots.build_study_figures(df, HORIZON)["success_vs_noise.png"].axes[0]
    bars = ax.containers  # one ErrorbarContainer per series, labelled
    assert [c.get_label() for c in bars] == [s["label"] for s in series]
    for c, s in zip(bars, series, strict=True):
        ln = c.lines[0]  # the data line
        np.testing.assert_allclose(ln.get_xdata(), s["x"])
        assert (ln.get_marker(), ln.get_fillstyle()) == (s["marker"], s["fillstyle"])
    assert len(ax.get_legend().get_texts()) == 6


def test_rule_styles_distinct_for_many_rules():
    st = plots._rule_styles([f"r{i}" for i in range(48)])
    assert len(set(st.values())) == 48


# ------------------------------------------------------------------ 2: depth error floor


def test_depth_error_floor():
    df = _episodes()
    d = plots.depth_error_data(df)
    floor = plots.DEPTH_ERROR_FLOOR
    assert d["floor"] == floor == 1e-9
    for key in ("first", "rms"):
        for s in d[key]:
            y = s["y"][np.isfinite(s["y"])]
            assert np.all(y >= 100 * floor)  # nothing drawn below the stated floor
            exact = s["noise"] == 0 and not s["rounding"]
            assert (s["n_floor"] == s["n"]) == exact and (s["n_floor"] == 0) != exact
            if exact:
                np.testing.assert_allclose(y, 100 * floor)
    ax0, ax1 = plots.build_study_figures(df, HORIZON)["depth_error.png"].axes
    for ax in (ax0, ax1):
        assert ax.get_yscale() == "log"
        assert ax.get_ylim()[0] >= 100 * floor / 10  # not down to 1e-13 %
        assert any("round-off" in t.get_text() for t in ax.texts)
        assert any("at round-off" in t.get_text() for t in ax.get_legend().get_texts())


def test_depth_error_without_round_off_has_no_band():
    df = _episodes()
    df = df[df["noise_px"] > 0]
    d = plots.depth_error_data(df)
    assert all(s["n_floor"] == 0 for s in d["first"] + d["rms"])
    ax = plots.build_study_figures(df, HORIZON)["depth_error.png"].axes[0]
    assert not any("round-off" in t.get_text() for t in ax.texts)


# ------------------------------------------------------------------ 3: censored settling


def test_settling_censored_apart():
    df = _episodes()
    sd = plots.settling_data(df, HORIZON)
    valid = df[df["start_ok"]]
    for s in sd:
        inter, src = s["rule"].split("/")
        h = valid[(valid["interaction"] == inter) & (valid["depth_source"] == src)]
        never = (~h["converged"]) | ~np.isfinite(h["settling_time_s"]) | (h["settling_time_s"] >= HORIZON)
        late = h["in_band_at_end"] & ~h["converged"]
        assert s["n"] == len(h)
        assert s["censored"] == int(never.sum()) > 0
        assert s["late"] == int(late.sum()) > 0 and not (late & ~never).any()  # among the censored
        assert s["times"].size + s["censored"] + s["unknown"] == s["n"]
        assert np.all(np.isfinite(s["times"])) and np.all(s["times"] < HORIZON)  # none in a settled bin
        assert s["fraction"][-1] == pytest.approx(s["times"].size / s["n"])
        assert s["fraction"][-1] < 1
        assert np.all(np.diff(s["fraction"]) > 0) and np.all(np.diff(s["t"]) >= 0)
    fig = plots.build_study_figures(df, HORIZON)["settling_times.png"]
    km, hist = fig.axes
    total_n, total_k = sum(s["n"] for s in sd), sum(s["censored"] for s in sd)
    total_late = int((valid["in_band_at_end"] & ~valid["converged"]).sum())
    assert sum(s["late"] for s in sd) == total_late > 0
    texts = [t.get_text() for t in hist.texts]
    assert f"not settled: {total_k} of {total_n}" in texts
    assert f"{total_late} entered the band too late to tell" in texts
    labels = [t.get_text() for t in km.get_legend().get_texts()]
    assert labels == [
        f"{s['rule']}: not settled {s['censored']} of {s['n']} ({s['late']} entered the band too late to tell)"
        for s in sd
    ]
    # the histogram counts only the settled episodes
    counts = sum(p.get_path().vertices.shape[0] > 0 for p in hist.patches)
    assert counts == len(sd)
    assert hist.get_xlim()[1] <= HORIZON * 1.06


@pytest.mark.parametrize("column", ["dropped", "missing values", "never late"])
def test_settling_late_count_without_the_column(column):
    """A table from before ``in_band_at_end`` (or with missing values) counts no
    late episode, and the figure says nothing about them."""
    df = _episodes()
    if column == "dropped":
        df = df.drop(columns="in_band_at_end")
    elif column == "missing values":
        df["in_band_at_end"] = np.nan
    else:
        df["in_band_at_end"] = df["converged"]
    sd = plots.settling_data(df, HORIZON)
    assert [s["late"] for s in sd] == [0] * len(sd)
    km, hist = plots.build_study_figures(df, HORIZON)["settling_times.png"].axes
    assert not any("too late" in t.get_text() for t in [*hist.texts, *km.get_legend().get_texts()])


def test_settling_without_horizon_counts_inf_only():
    df = _episodes()
    sd = plots.settling_data(df)
    valid = df[df["start_ok"]]
    assert sum(s["censored"] for s in sd) == int((~valid["converged"]).sum())


def test_settling_nothing_settled_says_so():
    df = _episodes()
    df["converged"] = False
    df["settling_time_s"] = np.inf
    fig = plots.build_study_figures(df, HORIZON)["settling_times.png"]
    texts = [t.get_text() for ax in fig.axes for t in ax.texts]
    n = int(df["start_ok"].sum())
    late = int(df["in_band_at_end"][df["start_ok"]].sum())
    assert "no converged episode" in texts and f"not settled: {n} of {n}" in texts
    assert 0 < late < n and f"{late} entered the band too late to tell" in texts
    assert all(ax.get_legend() is None for ax in fig.axes)


# ------------------------------------------------------------------ 4: significant figures


@pytest.mark.parametrize(
    "x, text",
    [
        (1.234e-5, "1.23e-05"),
        (1e-13, "1e-13"),
        (0.0, "0"),
        (0.5, "0.5"),
        (0.95, "0.95"),
        (1.0, "1"),
        (0.012345, "0.0123"),
        (12.345, "12.3"),
        (1234.5, "1230"),
        (3, "3"),
        (np.int64(120), "120"),
        (120.0, "120"),
        (np.float32(0.25), "0.25"),
        (float("nan"), "nan"),
        (float("inf"), "inf"),
        (-float("inf"), "-inf"),
        (-2.5e-7, "-2.5e-07"),
        (True, "True"),
    ],
)
def test_format_sig(x, text):
    assert format_sig(x) == text


def test_format_sig_digits():
    assert format_sig(1.23456e-5, 2) == "1.2e-05"
    assert format_sig(0.123456, 5) == "0.12346"


def test_summary_text_has_no_false_zeros():
    df = _episodes()
    s = condition_summary(df)
    assert s["depth_error_first_median"].min() < 1e-12  # the round-off condition
    text = format_condition_summary(s)
    assert not FALSE_ZERO.search(text)
    assert "e-13" in text  # a tiny non-zero median reads as tiny, not as 0
    lines = text.splitlines()
    assert len(lines) == len(s) + 1
    header = lines[0].split()
    row = dict(zip(header, lines[1].split(), strict=True))
    assert row["valid_starts"] == str(int(s["valid_starts"].iloc[0]))  # integers stay integers
    assert row["success_rate"] == format_sig(s["success_rate"].iloc[0])
    assert set(CONDITION_COLUMNS) & set(header) == {"interaction", "depth_source", "rounding", "noise_px"}


# ------------------------------------------------------------------ 5: report


PNG = (
    b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\x00\x00\x00\x01\x00\x00\x00\x01\x08\x06\x00\x00\x00\x1f\x15\xc4\x89"
    b"\x00\x00\x00\rIDATx\x9cc\xf8\xff\xff?\x00\x05\xfe\x02\xfe\xa7\x35\x81\x84\x00\x00\x00\x00IEND\xaeB`\x82"
)


def test_report_on_a_fake_study(tmp_path):
    config = "name: tiny\nn_episodes: 24\nnoise_px: [0.0, 1.0]\n"
    (tmp_path / "config.yaml").write_text(config)
    names = ["success_vs_noise.png", "extra figure.png"]
    for n in names:
        (tmp_path / n).write_bytes(PNG)
    s = condition_summary(_episodes(n=4))
    path = write_report(tmp_path, s, names, title="Study tiny")
    assert path == tmp_path / REPORT and path.is_file()
    text = path.read_text()
    assert text.startswith("<!DOCTYPE html>") and text.rstrip().endswith("</html>")
    assert "Study tiny" in text
    assert "name: tiny" in text and "n_episodes: 24" in text  # the config, as YAML text
    for v in s["success_rate"]:
        assert f"<td>{format_sig(v)}</td>" in text
    assert f"<td>{format_sig(s['depth_error_first_median'].min())}</td>" in text
    table = text[text.index("<table>") : text.index("</table>")]
    assert not FALSE_ZERO.search(table) and "<td>0</td>" in table  # a zero rate is 0; no false 0.000
    b64 = base64.b64encode(PNG).decode()
    assert text.count(f"data:image/png;base64,{b64}") == len(names)  # embedded: self-contained
    for n in names:
        assert f'href="{n}"' in text  # and linked to its file
    assert list(tmp_path.glob("*.tmp")) == []


def test_report_without_config_or_table(tmp_path):
    (tmp_path / "a.png").write_bytes(PNG)
    text = write_report(tmp_path, None, [tmp_path / "a.png"], notes=["2 < 3 & more"]).read_text()
    assert "(no config.yaml)" in text and "<table>" not in text
    assert "2 &lt; 3 &amp; more" in text and 'href="a.png"' in text
    assert tmp_path.name in text  # the default title


def test_report_in_a_relative_folder(tmp_path, monkeypatch):
    """``jaxservo study --out results/x``: the figures come as ``results/x/name.png``
    (relative to the working directory), not to be joined to the folder again."""
    monkeypatch.chdir(tmp_path)
    out = Path("results") / "x"
    out.mkdir(parents=True)
    (out / "a.png").write_bytes(PNG)
    text = write_report(out, None, [out / "a.png", "a.png"]).read_text()
    assert text.count('href="a.png"') == 2


def test_table_html_escapes_and_formats():
    t = pd.DataFrame({"name": ["<a>"], "x": [1.234e-5], "k": [7]})
    h = table_html(t)
    assert "<th>name</th>" in h and "<td>&lt;a&gt;</td>" in h
    assert "<td>1.23e-05</td>" in h and "<td>7</td>" in h


def test_study_figures_files_and_report(tmp_path):
    """The runner's finish path on a table: the figures written with the horizon,
    then a report that references each of them."""
    df = _episodes(n=6)
    (tmp_path / "config.yaml").write_text("name: fake\n")
    paths = plots.study_figures(df, tmp_path, horizon=HORIZON)
    assert [p.name for p in paths] == list(plots.STUDY_FIGURES)
    text = write_report(tmp_path, condition_summary(df), paths).read_text()
    for p in paths:
        assert f'href="{p.name}"' in text
    assert text.count("data:image/png;base64,") == len(paths)


BOOL_METRICS = ("start_ok", "converged", "in_band_at_end", "left_image", "joint_limit", "singular")


def _fake_metrics(n: int, rng) -> dict:
    """Episode metrics of ``n`` valid starts (every METRIC_DOCS column): flags
    false, counts 0, other values uniform in [0.3, 1.2]."""
    metrics = {}
    for name in METRIC_DOCS:
        if name in BOOL_METRICS:
            metrics[name] = np.zeros(n, bool)
        elif name == "depth_invalid_frames":
            metrics[name] = np.zeros(n, np.int32)
        else:
            metrics[name] = rng.uniform(0.3, 1.2, n)
    metrics["start_ok"][:] = True
    return metrics


def test_finish_writes_the_report(tmp_path):
    """The runner's finish step on a fake chunk (no episode program runs): the
    figures, the significant-figure summary and report.html referencing them."""
    from jaxservo import config as cfgmod
    from jaxservo import io
    from jaxservo import study_runner as sr

    cfg = StudyConfig()
    n = cfg.n_episodes
    rng = np.random.default_rng(1)
    conv = np.arange(n) % 4 != 0
    metrics = _fake_metrics(n, rng)
    metrics["converged"] = conv
    metrics["in_band_at_end"] = conv | (np.arange(n) % 8 == 0)
    metrics["settling_time_s"] = np.where(conv, rng.uniform(1, 5, n), np.inf)
    metrics["depth_error_first"] = np.full(n, 1.234e-13)
    io.write_yaml(tmp_path / "config.yaml", cfgmod.to_dict(cfg))
    sr._write_parquet(sr.chunk_path(tmp_path, 0), sr._table(cfg, np.arange(n), metrics))
    summary = sr.finish(cfg, tmp_path)
    assert summary["failed"] == [] and summary["figures"] == list(plots.STUDY_FIGURES)
    assert "1.23e-13" in (tmp_path / "summary.txt").read_text()
    text = (tmp_path / REPORT).read_text()
    assert f"name: {cfg.name}" in text and "<td>1.23e-13</td>" in text
    for name in plots.STUDY_FIGURES:
        assert f'href="{name}"' in text


# ------------------------------------------------------------------ 6: a design study's report


def _report_tables(text: str) -> dict[str, list[list[str]]]:
    """The cells of each table of a report, by the heading (h2 or h3) above it."""
    tables = {}
    for m in re.finditer(r"<h[23]>([^<]*)</h[23]>(.*?)(?=<h[23]>|$)", text, re.S):
        t = re.search(r"<table>(.*?)</table>", m.group(2), re.S)
        if t:
            rows = re.findall(r"<tr>(.*?)</tr>", t.group(1), re.S)
            tables[html.unescape(m.group(1))] = [
                [html.unescape(c) for c in re.findall(r"<t[hd]>(.*?)</t[hd]>", r)] for r in rows
            ]
    return tables


def _check_design_report(out: Path, indices: dict) -> str:
    """``out/report.html`` of a design study against its ``indices.csv``: the
    method, the factors and their ranges, each output's table (the CSV's columns,
    its numbers to 3 significant figures) or its note, the figure by a relative
    path that exists; returns the report's text."""
    text = (out / REPORT).read_text()
    assert text.startswith("<!DOCTYPE html>") and text.rstrip().endswith("</html>")
    assert html.escape(DESIGN_METHODS[indices["method"]]) in text
    assert str(out.resolve()) not in text and str(out) not in text  # no absolute or cwd paths
    tables = _report_tables(text)
    factors = indices["factors"]
    assert tables["Design"] == [
        ["factor", "low", "high"],
        *[[k, format_sig(float(lo)), format_sig(float(hi))] for k, (lo, hi) in factors.items()],
    ]
    csv = pd.read_csv(out / "indices.csv")
    keys = [c for c in csv.columns if c not in ("output", "factor")]
    assert list(csv["output"].unique()) == list(indices["outputs"])
    for output, rows in csv.groupby("output", sort=False):
        note = indices["outputs"][output]["note"]
        if note is not None:  # a constant output: its note, no table of NaN
            assert output not in tables and f"{output}: {html.escape(note)}" in text
            assert rows[keys].isna().all().all()
            continue
        assert tables[output] == [
            ["factor", *keys],
            *[[r["factor"], *(format_sig(r[k]) for k in keys)] for _, r in rows.iterrows()],
        ]
        assert list(rows["factor"]) == list(factors)
    for name in ("sensitivity_indices.png",):
        assert f'href="{name}"' in text and (out / name).is_file()
    b64 = base64.b64encode((out / "sensitivity_indices.png").read_bytes()).decode()
    assert f"data:image/png;base64,{b64}" in text
    return text


@pytest.mark.parametrize("method", ["sobol", "morris"])
def test_finish_writes_a_design_report(tmp_path, method):
    """The runner's finish step of a design study on a fake chunk (no episode
    program runs): report.html holds the resolved config, the design and each
    output's indices as in indices.csv (a constant output: its note), and embeds
    and links the figure by its file name."""
    from jaxservo import config as cfgmod
    from jaxservo import io
    from jaxservo import study_runner as sr
    from jaxservo.study import DesignConfig, DesignFactors, design_rows

    factors = DesignFactors(noise_px=(0.0, 1.0), gain=(1.0, 3.0))
    d = DesignConfig(method=method, samples=4, factors=factors, bootstrap=20)
    cfg = StudyConfig(name=f"fake-{method}", design=d)
    cfg.check()
    n = cfg.n_episodes
    X, _ = design_rows(d)
    rng = np.random.default_rng(2)
    metrics = _fake_metrics(n, rng)
    metrics["converged"][:] = True  # a constant output
    metrics["in_band_at_end"][:] = True
    metrics["settling_time_s"] = 1.0 + X[:, 1] + 0.1 * rng.uniform(size=n)
    metrics["final_true_pixel_error_px"] = 1e-4 * (X[:, 0] + X[:, 0] * X[:, 1])  # small: 3 sig. figures
    io.write_yaml(tmp_path / "config.yaml", cfgmod.to_dict(cfg))
    sr._write_parquet(sr.chunk_path(tmp_path, 0), sr._table(cfg, np.arange(n), metrics))
    summary = sr.finish(cfg, tmp_path)
    assert summary["failed"] == [] and summary["figures"] == ["sensitivity_indices.png"]
    indices = json.loads((tmp_path / "indices.json").read_text())
    assert indices["outputs"]["converged"]["note"] is not None
    assert all(indices["outputs"][k]["note"] is None for k in d.outputs if k != "converged")
    text = _check_design_report(tmp_path, indices)
    assert f"name: {cfg.name}" in text and f"method: {method}" in text  # the resolved config
    assert f"Design study {cfg.name}" in text
    rows = f"N (D + 2) = {n}" if method == "sobol" else f"r (D + 1) = {n}"
    assert f"{d.samples} " in text and rows in text and "D = 2 factors" in text
    assert "e-0" in text  # the small output's indices keep their figures
    assert not FALSE_ZERO.search(text[text.index("Sensitivity indices") : text.index("<h2>Figures</h2>")])


def test_design_report_of_a_fake_result(tmp_path):
    """design_sections of an indices.json content (NaN as JSON null for a
    constant output) in write_report: the design, each table, the note."""
    (tmp_path / "sensitivity_indices.png").write_bytes(PNG)
    result = {
        "method": "sobol", "samples": 8, "episodes": 32, "conf_level": 0.9, "bootstrap": 50,
        "factors": {"noise_px": [0.0, 1.0], "gain": [1.0, 3.0]},
        "outputs": {
            "peak_speed_m_s": {
                "names": ["noise_px", "gain"], "n": 32, "note": None, "mean": 0.123456, "std": 1.5e-5,
                "S1": [0.012345, 0.98765], "S1_conf": [1.2345e-5, 0.05], "ST": [0.0, 1.0], "ST_conf": [0.5, 0.25],
            },
            "converged": {
                "names": ["noise_px", "gain"], "n": 32, "note": "a constant output: no variance to share",
                "mean": 1.0, "std": 0.0, "S1": [None, None], "S1_conf": [None, None], "ST": [None, None],
                "ST_conf": [None, None],
            },
        },
    }  # fmt: skip
    text = write_report(
        tmp_path, None, ["sensitivity_indices.png"], sections=design_sections(result), config_text="name: x\n"
    ).read_text()
    tables = _report_tables(text)
    assert tables["peak_speed_m_s"] == [
        ["factor", "S1", "S1_conf", "ST", "ST_conf"],
        ["noise_px", "0.0123", "1.23e-05", "0", "0.5"],
        ["gain", "0.988", "0.05", "1", "0.25"],
    ]
    assert "converged" not in tables and "converged: a constant output: no variance to share" in text
    assert "mean 0.123, std 1.5e-05" in text and "90 % bootstrap interval (50 resamples)" in text
    assert "N = 8 base samples" in text and 'href="sensitivity_indices.png"' in text
    assert text.index("Sensitivity indices") < text.index("<h2>Figures</h2>") < text.index("name: x")
