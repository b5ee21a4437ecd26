"""A one-page HTML report of a study folder: ``report.html``, self-contained
(the configuration as YAML text, the per-condition table and every figure
embedded as a base64 PNG, each with a link to its file next to the report).
A design study's report (:func:`design_sections`) shows its design and the
sensitivity indices of each output instead of the per-condition table.

File I/O only: it takes the summary table (pandas) or the indices, and the
figure files the runner wrote; the numbers come from :mod:`jaxservo.stats` and
:mod:`jaxservo.gsa`.
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

from jaxservo.io import atomic_write_text
from jaxservo.stats import format_sig, summary_columns

#: The report's file name in the study folder.
REPORT = "report.html"

_STYLE = """
body { font-family: sans-serif; max-width: 1100px; margin: 1.5em auto; color: #222; }
table { border-collapse: collapse; font-size: 0.85em; }
th, td { border: 1px solid #bbb; padding: 2px 6px; text-align: right; }
th { background: #eee; }
pre { background: #f6f6f6; padding: 0.6em; font-size: 0.85em; overflow-x: auto; }
figure { margin: 1em 0; }
img { max-width: 100%; }
"""


def table_html(s, columns: list[str] | None = None, digits: int = 3) -> str:
    """The summary table ``s`` (pandas) as an HTML table, numbers with
    ``digits`` significant figures (:func:`jaxservo.stats.format_sig`);
    ``columns`` defaults to those of the text summary
    (:func:`jaxservo.stats.summary_columns`) when ``s`` has them, else all."""
    if columns is None:
        try:
            columns = summary_columns(s)
        except KeyError:
            columns = list(s.columns)
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in columns)
    rows = []
    for rec in s[columns].itertuples(index=False):
        cells = "".join(
            f"<td>{html.escape(v if isinstance(v, str) else format_sig(v, digits))}</td>" for v in rec
        )
        rows.append(f"<tr>{cells}</tr>")
    return f"<table>\n<tr>{head}</tr>\n" + "\n".join(rows) + "\n</table>"


def write_report(
    out: str | Path,
    table,
    figures: list[str | Path] = (),
    *,
    title: str | None = None,
    config_text: str | None = None,
    notes: list[str] = (),
    sections: list[tuple[str, str]] = (),
) -> Path:
    """Write ``out/report.html``: ``title`` (default: the folder's name), the
    configuration (``config_text``, default ``out/config.yaml``'s text), the
    table ``table`` (pandas, see :func:`table_html`; None: left out), the
    ``sections`` (``(heading, HTML body)`` pairs, e.g. :func:`design_sections`),
    every figure of ``figures`` (paths of PNG files; a bare file name is in
    ``out``) embedded in base64 with a link to the file, and ``notes`` (lines
    of text). Returns the path (written atomically)."""
    out = Path(out)
    if config_text is None:
        cfg = out / "config.yaml"
        config_text = cfg.read_text() if cfg.is_file() else "(no config.yaml)"
    title = title or out.resolve().name
    parts = [
        "<!DOCTYPE html>",
        '<html><head><meta charset="utf-8">',
        f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
    ]
    parts += [f"<p>{html.escape(n)}</p>" for n in notes]
    if table is not None:
        parts += ["<h2>Per-condition summary</h2>", table_html(table)]
    for heading, body in sections:
        parts += [f"<h2>{html.escape(heading)}</h2>", body]
    if figures:
        parts.append("<h2>Figures</h2>")
    for f in figures:
        # a bare file name is in ``out``; any other path is as given (absolute, or from the cwd)
        p = out / f if Path(f).parent == Path(".") else Path(f)
        rel = p.name if p.parent.resolve() == out.resolve() else str(p)
        data = base64.b64encode(p.read_bytes()).decode("ascii")
        parts.append(
            f'<figure><img alt="{html.escape(rel)}" src="data:image/png;base64,{data}">'
            f'<figcaption><a href="{html.escape(rel)}">{html.escape(rel)}</a></figcaption></figure>'
        )
    parts += ["<h2>Configuration</h2>", f"<pre>{html.escape(config_text)}</pre>", "</body></html>"]
    return atomic_write_text(out / REPORT, "\n".join(parts) + "\n")


#: How a design report names each method.
DESIGN_METHODS = {
    "sobol": "Sobol' indices (Saltelli sampling; first-order S1, total ST)",
    "morris": "Morris elementary effects (mu, mu* = mu_star, sigma)",
}


def design_sections(design: dict, digits: int = 3) -> list[tuple[str, str]]:
    """The sections of a design study's report (for :func:`write_report`) from
    its ``indices.json`` content ``design``: the design (method, base samples
    or trajectories, rows, factors with their ranges, the intervals'
    confidence level and resamples) and, per output, its indices table (the
    columns of ``indices.csv``: one row per factor, ``digits`` significant
    figures, :func:`jaxservo.stats.format_sig`) or the note saying why they
    are NaN (a constant output). NaN indices may be None (JSON's null)."""
    import numpy as np
    import pandas as pd

    method = design["method"]
    factors = design["factors"]
    d = len(factors)
    if method == "sobol":
        size = f"N = {design['samples']} base samples, N (D + 2) = {design['episodes']} episodes"
    else:
        levels = f" on {design['levels']} levels" if "levels" in design else ""
        size = f"r = {design['samples']} trajectories{levels}, r (D + 1) = {design['episodes']} episodes"
    conf = float(design["conf_level"])
    items = [
        ("method", DESIGN_METHODS.get(method, method)),
        ("size", f"{size} (D = {d} factors)"),
        ("intervals", f"*_conf: half-width of the {format_sig(100 * conf)} % bootstrap interval"
         f" ({design['bootstrap']} resamples)" + ("; mu has none" if method == "morris" else "")),
    ]  # fmt: skip
    body = "<ul>" + "".join(f"<li>{k}: {html.escape(v)}</li>" for k, v in items) + "</ul>"
    ranges = pd.DataFrame({"factor": list(factors), "low": [float(lo) for lo, _ in factors.values()],
                           "high": [float(hi) for _, hi in factors.values()]})  # fmt: skip
    out = [("Design", body + "\n" + table_html(ranges, digits=digits))]
    parts = []
    for output, r in design["outputs"].items():
        keys = [k for k in r if isinstance(r[k], list) and k != "names"]
        head = f"n = {r['n']}, mean {format_sig(_num(r['mean']), digits)}, std {format_sig(_num(r['std']), digits)}"
        parts += [f"<h3>{html.escape(output)}</h3>", f"<p>{html.escape(head)}</p>"]
        if r.get("note"):
            parts.append(f'<p class="note">{html.escape(output)}: {html.escape(r["note"])} (indices NaN)</p>')
            continue
        t = pd.DataFrame({"factor": r["names"], **{k: np.asarray(r[k], np.float64) for k in keys}})
        parts.append(table_html(t, digits=digits))
    out.append(("Sensitivity indices", "\n".join(parts)))
    return out


def _num(x) -> float:
    return float("nan") if x is None else float(x)
