"""The README's speed tables, rendered from the benchmarks' JSON results.

  python experiments/speed_table.py [FILE.json ...] [--readme README.md]

Reads the benchmark results given (default: docs/bench/bench_depth.json,
bench_face.json, bench_servo.json, bench_rollout.json, bench_compile.json,
latency.json, the committed results, in that order;
a missing file is skipped with a note on stderr) and prints one Markdown block:
per benchmark a table (what, batch, jaxservo's rate, each peer's rate and
jaxservo's ratio to it, with "ahead" where the ratio is > 1 and "not yet"
otherwise, compile seconds cold / warm), then its accuracy where recorded and
the machine it ran on (CPU model, cores, load, versions, XLA_FLAGS). With
``--readme README.md`` the block also replaces the text between the lines
``<!-- speed-table:start -->`` and ``<!-- speed-table:end -->`` of that file;
every byte outside them is kept.

Every number shown is read from the JSON (nothing is typed in or recomputed):
rates as ``12,345`` (``f"{x:,.0f}"``; below 100: 3 significant digits),
ratios as ``10.1x`` (``.1f``; below 1: 2 significant digits; 100 and over:
``.0f``), seconds as ``.2f``, errors as ``.2e``. Unknown keys are ignored; a
file that is not JSON, or lacks a required field or has one of the wrong type,
exits with status 2 and one line on stderr naming the file and the field.

Which schema a file is read with: its ``"benchmark"`` key if it names one
below, else its file name (``bench_depth.json`` ...), else the generic one.
``?`` marks an optional field; ``compile`` is ``{"cold_s": number, "warm_s":
number}`` (the first call of a fresh ``jax.jit`` minus a steady call, and the
same for a second fresh ``jax.jit`` in the same process); ``environment`` is
``experiments/_bench_env.environment()``'s block: ``versions`` {name: str |
null}, ``cpu_model``, ``cpu_count``, ``cpus_available``, ``load_avg``
{``start``, ``end``: [1, 5, 15 min]}, ``xla_flags``, ``platform``,
``date_utc`` (each optional).

bench_depth (experiments/bench_depth.py)::

    what?: str, environment?, xla_flags?: str, cpu_count?: int,
    peers: {opencv: PEER, poselib?: PEER | null},
      PEER = {name?: str, bare_solves_per_s: number, with_depths_solves_per_s: number}
    peers_absent?: {poselib?: str}
    jaxservo: [{batch: int, dtype: str, solves_per_s: number,
                ratio_vs_opencv_bare: number, ratio_vs_opencv_with_depths: number,
                ratio_vs_poselib_bare: number (required when peers.poselib is an object),
                ratio_vs_poselib_with_depths: number (same),
                compile?, compile_s?: number}]
    accuracy?: {name: {median?: number | null, worst?: number | null,
                       failures?: int, problems?: int}}

bench_servo (experiments/bench_servo.py)::

    steps: int, numpy_steps_per_s: number, environment?, compile?,
    jaxservo: [{batch: int, steps_per_s: number, ratio_vs_numpy: number,
                method?: str, compile?, compile_s?: number, run_s?: number}]

bench_visp (experiments/bench_visp.py)::

    steps: int, environment?,
    visp: {SOURCE: {iterations_per_s: number}},
    jaxservo: [{source: SOURCE, depth_sources?: [str] | null, batch: int, chunks: int,
                steps_per_s: number, ratio_vs_visp: number, compile_s: number}]
    agreement?: {SOURCE: {episodes: int, max_position_m: number, max_twist: number}}

bench_rollout (experiments/bench_rollout.py)::

    args?: {dtype?: str, frames?: int}, environment?, compile?,
    c_python_loop: {env_steps_per_s: number},
    rows: [{batch: int, mjx: {env_steps_per_s: number, compile_s?: number, compile?},
            c_bare_env_steps_per_s: number, ratio_vs_c_bare: number,
            ratio_vs_c_python_loop: number, compile?,
            mjx_chunks?: {chunks: int, env_steps_per_s: number, compile_s: number,
                          ratio_vs_c_bare: number, ratio_vs_c_python_loop: number}}]

bench_compile (experiments/bench_compile.py)::

    what?: str, environment?,
    cases: [{case: str, what?: str, cold: TIMES, warm: TIMES}]
      TIMES = {total_s: number, trace_s: number, lower_s: number, xla_s: number,
               compiles?: int, cache_hits?: int, wall_s?: number}

bench_latency (latency.json, experiments/bench_latency.py)::

    what?: str, environment?, repeat?: int,
    git?: {commit: str, dirty?: bool},
    cases: [{case: str, what?: str, expect_exit?: int, source_changed?: bool,
             git?: {commit: str, dirty?: bool}, cold: RUN, warm: RUN}]
      RUN = {wall_s: number, trace_s: number, lower_s: number, xla_s: number,
             exit?: int, compiles?: int, cache_hits?: int, runs?: int,
             wall_s_min?: number, jax_imported?: bool}

A latency row shows each wall time (the median where ``runs`` > 1, with its
``wall_s_min``), and the exit status after it where it is not ``expect_exit``
(default 0).

generic (bench_face.json, written by experiments/bench_face.py, and any other file)::

    what: str, unit: str, environment?, compile?,
    peers: {key: {name: str, rate: number}},
    jaxservo: [{batch: int, rate: number, ratios: {key: number} (one per peer),
                method?: str, dtype?: str, compile?}]
    accuracy_what?: str,
    accuracy?: {name: {median?: number | null, p99?: number | null,
                       worst?: number | null, valid?: int, problems?: int}}

A generic row is labelled by its ``method`` and ``dtype`` (those present), else
by ``what``.

A row's own ``compile`` (or, in bench_rollout, ``mjx.compile``) is shown in its
row; otherwise its ``compile_s`` as the cold time; a top-level ``compile`` is
shown under the table.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_FILES = (
    "docs/bench/bench_depth.json",
    "docs/bench/bench_face.json",
    "docs/bench/bench_servo.json",
    "docs/bench/bench_visp.json",
    "docs/bench/bench_rollout.json",
    "docs/bench/bench_compile.json",
    "docs/bench/latency.json",
)
START = "<!-- speed-table:start -->"
END = "<!-- speed-table:end -->"
PROG = "speed_table"


class InputError(Exception):
    """A file that cannot be rendered; ``str()`` is the one-line message."""


# --------------------------------------------------------------------------- access


class _Missing:
    pass


MISSING = _Missing()


def _path_name(path: tuple) -> str:
    out = ""
    for p in path:
        if isinstance(p, int):
            out += f"[{p}]"
        elif p.isidentifier():
            out += f".{p}" if out else p
        else:  # a key from the document: quoted, control characters escaped
            out += f"[{json.dumps(p)}]"
    return out or "(top level)"


def _kind_name(x) -> str:
    if x is None:
        return "null"
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list"}.get(
        type(x), "an object"
    )


class Doc:
    """One JSON document and its file name, with typed, path-naming access."""

    def __init__(self, file: str, data):
        self.file = file
        self.data = data

    def fail(self, path: tuple, msg: str):
        raise InputError(f"{self.file}: field '{_path_name(path)}': {msg}")

    def raw(self, path: tuple):
        x = self.data
        for i, p in enumerate(path):
            if isinstance(p, int):
                if not isinstance(x, list):
                    self.fail(path[:i], f"expected a list, got {_kind_name(x)}")
                if p >= len(x):
                    return MISSING
                x = x[p]
            else:
                if not isinstance(x, dict):
                    self.fail(path[:i], f"expected an object, got {_kind_name(x)}")
                if p not in x:
                    return MISSING
                x = x[p]
        return x

    def _get(self, path: tuple, check, what: str, required: bool):
        x = self.raw(path)
        if x is MISSING or (x is None and not required):
            if required:
                for n in range(1, len(path)):  # a missing container is named, not its field
                    if self.raw(path[:n]) is MISSING:
                        self.fail(path[:n], "missing")
                self.fail(path, f"missing (expected {what})")
            return None
        if not check(x):
            self.fail(path, f"expected {what}, got {_kind_name(x)}")
        return x

    def number(self, *path, required=True) -> float | None:
        ok = lambda x: isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)  # noqa: E731
        return self._get(path, ok, "a finite number", required)

    def integer(self, *path, required=True) -> int | None:
        ok = lambda x: isinstance(x, int) and not isinstance(x, bool)  # noqa: E731
        return self._get(path, ok, "an integer", required)

    def string(self, *path, required=True) -> str | None:
        return self._get(path, lambda x: isinstance(x, str), "a string", required)

    def obj(self, *path, required=True) -> dict | None:
        return self._get(path, lambda x: isinstance(x, dict), "an object", required)

    def rows(self, *path) -> list[tuple]:
        """The paths of the elements of the required, non-empty list at ``path``."""
        x = self._get(path, lambda x: isinstance(x, list), "a list", True)
        if not x:
            self.fail(path, "expected at least one row, got an empty list")
        return [(*path, i) for i in range(len(x))]

    def compile_pair(self, *path) -> tuple[float, float] | None:
        if self.obj(*path, required=False) is None:
            return None
        return self.number(*path, "cold_s"), self.number(*path, "warm_s")


# --------------------------------------------------------------------------- model


@dataclass
class Cell:
    rate: float | None  # the peer's rate (None: not shown)
    ratio: float | None  # jaxservo's rate over the peer's (None: peer absent)


@dataclass
class Row:
    what: str
    batch: int
    rate: float
    cells: dict[str, Cell]
    cold: float | None = None
    warm: float | None = None


@dataclass
class Table:
    title: str
    file: str
    unit: str
    peers: list[str]
    rows: list[Row]
    notes: list[str] = field(default_factory=list)
    machine: str = ""


@dataclass
class CompileTable:
    """Compile times (bench_compile): per case, cold and warm :data:`TIMES` dicts."""

    title: str
    file: str
    rows: list[tuple[str, dict, dict]]
    notes: list[str] = field(default_factory=list)
    machine: str = ""


@dataclass
class LatencyTable:
    """Command latencies (bench_latency): per case, its name, what, expected exit
    and cold and warm :data:`RUN` dicts."""

    title: str
    file: str
    rows: list[tuple[str, str, int, dict, dict]]
    notes: list[str] = field(default_factory=list)
    machine: str = ""


# --------------------------------------------------------------------------- format


def _esc(s) -> str:
    return str(s).replace("\r", " ").replace("\n", " ").replace("|", "\\|")


def fmt_rate(x: float) -> str:
    return f"{x:,.0f}" if abs(x) >= 100 else f"{x:.3g}"


def fmt_ratio(x: float) -> str:
    if abs(x) >= 100:
        return f"{x:.0f}x"
    if abs(x) >= 1:
        return f"{x:.1f}x"
    return f"{x:.2g}x"


def fmt_s(x: float) -> str:
    return f"{x:.2f}"


def fmt_err(x: float) -> str:
    return f"{x:.2e}"


def verdict(ratio: float) -> str:
    return "ahead" if ratio > 1 else "not yet"


def _cell(c: Cell | None) -> str:
    if c is None:
        return "-"
    if c.ratio is None:
        return "absent"
    rate = f"{fmt_rate(c.rate)}/s: " if c.rate is not None else ""
    return f"{rate}{fmt_ratio(c.ratio)}, {verdict(c.ratio)}"


def _compile(row: Row) -> str:
    cold = "-" if row.cold is None else fmt_s(row.cold)
    warm = "-" if row.warm is None else fmt_s(row.warm)
    return f"{cold} / {warm}"


def _with_footer(lines: list[str], t) -> str:
    """A table's lines, then its notes and machine line (every renderer's end)."""
    lines.append("")
    for n in t.notes:
        lines.append(_esc(n) + "  ")
    if t.machine:
        lines.append(_esc(t.machine))
    return "\n".join(lines).rstrip() + "\n"


def render_table(t: Table) -> str:
    head = ["what", "batch", f"jaxservo {t.unit}", *[f"vs {p}" for p in t.peers], "compile cold / warm (s)"]
    lines = [f"#### {_esc(t.title)} (`{_esc(t.file)}`)", ""]
    lines.append("| " + " | ".join(_esc(h) for h in head) + " |")
    lines.append("|" + "|".join(["---", "--:", "--:", *["--:"] * len(t.peers), "--:"]) + "|")
    for r in t.rows:
        cells = [_esc(r.what), str(r.batch), fmt_rate(r.rate), *[_cell(r.cells.get(p)) for p in t.peers]]
        lines.append("| " + " | ".join(cells + [_compile(r)]) + " |")
    return _with_footer(lines, t)


def _times(t: dict) -> str:
    parts = f"{fmt_s(t['total_s'])} (trace {fmt_s(t['trace_s'])}, lower {fmt_s(t['lower_s'])}, XLA {fmt_s(t['xla_s'])})"
    counts = [
        f"{t[k]} {label}"
        for k, label in (("compiles", "compiles"), ("cache_hits", "cache hits"))
        if t.get(k) is not None
    ]
    return parts + (f"; {', '.join(counts)}" if counts else "")


def render_compile_table(t: CompileTable) -> str:
    lines = [f"#### {_esc(t.title)} (`{_esc(t.file)}`)", ""]
    lines.append("| what | cold (empty cache), s | warm (cache hit), s | process wall cold / warm (s) |")
    lines.append("|---|--:|--:|--:|")
    for what, cold, warm in t.rows:
        wall = " / ".join("-" if x.get("wall_s") is None else fmt_s(x["wall_s"]) for x in (cold, warm))
        lines.append(f"| {_esc(what)} | {_esc(_times(cold))} | {_esc(_times(warm))} | {wall} |")
    return _with_footer(lines, t)


def _wall(run: dict, expect: int) -> str:
    cell = fmt_s(run["wall_s"])
    if run.get("runs") is not None and run["runs"] > 1 and run.get("wall_s_min") is not None:
        cell += f" (min {fmt_s(run['wall_s_min'])})"
    if run.get("exit") is not None and run["exit"] != expect:
        cell += f", exit {run['exit']}"
    return cell


def _pair(cold: dict, warm: dict, key: str) -> str:
    return " / ".join("-" if x.get(key) is None else str(x[key]) for x in (cold, warm))


def _phases(run: dict) -> str:
    return " / ".join(fmt_s(run[k]) for k in ("trace_s", "lower_s", "xla_s"))


def render_latency_table(t: LatencyTable) -> str:
    lines = [f"#### {_esc(t.title)} (`{_esc(t.file)}`)", ""]
    lines.append(
        "| case | what | cold wall, s | warm wall, s | programs cold / warm "
        "| trace / lower / XLA cold, s | trace / lower / XLA warm, s | cache hits cold / warm | JAX imported |"
    )
    lines.append("|---|---|--:|--:|--:|--:|--:|--:|---|")
    for case, what, expect, cold, warm in t.rows:
        jax_ = cold.get("jax_imported")
        cells = [
            _esc(case),
            _esc(what),
            _wall(cold, expect),
            _wall(warm, expect),
            _pair(cold, warm, "compiles"),
            _phases(cold),
            _phases(warm),
            _pair(cold, warm, "cache_hits"),
            "-" if jax_ is None else ("yes" if jax_ else "no"),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return _with_footer(lines, t)


def machine_line(doc: Doc) -> str:
    """The machine a file was measured on. The environment block is diagnostic:
    its fields are shown where they have the documented type, skipped otherwise."""

    def soft(*path, kind):
        x = doc.raw(path) if isinstance(doc.raw(path[:-1]), dict) else MISSING
        ok = x is not MISSING and isinstance(x, kind) and not (isinstance(x, bool) and kind is not bool)
        return x if ok else None

    def num(x):
        return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)

    if not isinstance(doc.raw(("environment",)), dict):
        parts = []
        cores = soft("cpu_count", kind=int)
        if cores is not None:
            parts.append(f"{cores} cores")
        flags = soft("xla_flags", kind=str)
        if flags is not None:
            parts.append(f"XLA_FLAGS=`{flags}`")
        return "Machine: " + ("; ".join(parts) if parts else "not recorded") + " (no environment block)."
    e = ("environment",)
    first = soft(*e, "cpu_model", kind=str) or "CPU model not recorded"
    avx512 = soft(*e, "cpu_avx512", kind=bool)
    simd = soft(*e, "cpu_simd", kind=list)
    if avx512 is None and simd is not None:
        avx512 = "avx512f" in simd
    gen = soft(*e, "cpu_family_model", kind=str)
    inside = [x for x in (gen, None if avx512 is None else ("AVX-512" if avx512 else "no AVX-512")) if x]
    if inside:
        first += f" ({', '.join(inside)})"
    cores, avail = soft(*e, "cpu_count", kind=int), soft(*e, "cpus_available", kind=int)
    if cores is not None:
        first += f", {cores} cores"
        if avail is not None and avail != cores:
            first += f" ({avail} available)"
    parts = [first]
    loads = []
    for when in ("start", "end"):
        load = soft(*e, "load_avg", when, kind=list)
        if load and num(load[0]):
            loads.append(f"{fmt_s(load[0])} at the {when}")
    if loads:
        parts.append("load average " + ", ".join(loads))
    vers = soft(*e, "versions", kind=dict) or {}
    shown = [
        f"{k} {v}" if isinstance(v, str) else f"{k} absent"
        for k, v in vers.items()
        if v is None or isinstance(v, str)
    ]
    if shown:
        parts.append(", ".join(shown))
    plat = soft(*e, "platform", kind=str)
    if plat is not None:
        parts.append(plat)
    env = doc.raw(e)
    if "xla_flags" in env and (env["xla_flags"] is None or isinstance(env["xla_flags"], str)):
        parts.append("XLA_FLAGS unset" if env["xla_flags"] is None else f"XLA_FLAGS=`{env['xla_flags']}`")
    date = soft(*e, "date_utc", kind=str)
    if date is not None:
        parts.append(f"measured {date}")
    return "Machine: " + "; ".join(parts) + "."


def _top_compile_note(doc: Doc) -> list[str]:
    pair = doc.compile_pair("compile")
    return [] if pair is None else [f"Compile: cold {fmt_s(pair[0])} s, warm {fmt_s(pair[1])} s."]


def _row_compile(doc: Doc, path: tuple, *alt: tuple) -> tuple[float | None, float | None]:
    for p in (path, *alt):
        pair = doc.compile_pair(*p, "compile")
        if pair is not None:
            return pair
    for p in (path, *alt):
        cold = doc.number(*p, "compile_s", required=False)
        if cold is not None:
            return cold, None
    return None, None


# --------------------------------------------------------------------------- schemas


def read_depth(doc: Doc) -> Table:
    doc.obj("peers")
    doc.obj("peers", "opencv")
    labels, peers, notes = [], [], []
    for key, default in (("opencv", "cv2.solveP3P"), ("poselib", "poselib.p3p")):
        node = doc.raw(("peers", key))
        if node is MISSING:  # not measured (a file from before PoseLib was a peer)
            continue
        if node is None:  # recorded as absent
            reason = doc.string("peers_absent", key, required=False)
            notes.append(f"{default}: absent" + (f" ({reason})." if reason else "."))
            labels += [default, f"{default} + depths"]
            peers.append((key, default, None, None))
            continue
        doc.obj("peers", key)
        name = doc.string("peers", key, "name", required=False) or default
        bare = doc.number("peers", key, "bare_solves_per_s")
        full = doc.number("peers", key, "with_depths_solves_per_s")
        labels += [name, f"{name} + depths"]
        peers.append((key, name, bare, full))
    rows = []
    for p in doc.rows("jaxservo"):
        cells = {}
        for key, name, bare, full in peers:
            if bare is None:
                cells[name] = cells[f"{name} + depths"] = Cell(None, None)
            else:
                cells[name] = Cell(bare, doc.number(*p, f"ratio_vs_{key}_bare"))
                cells[f"{name} + depths"] = Cell(full, doc.number(*p, f"ratio_vs_{key}_with_depths"))
        cold, warm = _row_compile(doc, p)
        what, batch, rate = doc.string(*p, "dtype"), doc.integer(*p, "batch"), doc.number(*p, "solves_per_s")
        rows.append(Row(what, batch, rate, cells, cold, warm))
    notes += _accuracy_note(doc, "relative depth error of the candidate nearest the truth")
    notes.append(
        "Peers are called once per problem from Python; + depths: with the conversion of their poses to depths."
    )
    title = doc.string("what", required=False) or "Triplet depth solves"
    return Table(title, doc.file, "solves/s", labels, rows, notes + _top_compile_note(doc), machine_line(doc))


def read_servo(doc: Doc) -> Table:
    steps = doc.integer("steps")
    peer_rate = doc.number("numpy_steps_per_s")
    label = "NumPy + OpenCV loop"
    rows = []
    for p in doc.rows("jaxservo"):
        cold, warm = _row_compile(doc, p)
        method = doc.string(*p, "method", required=False)
        rows.append(
            Row(
                f"free camera, {steps} steps" + (f", {_esc(method)}" if isinstance(method, str) else ""),
                doc.integer(*p, "batch"),
                doc.number(*p, "steps_per_s"),
                {label: Cell(peer_rate, doc.number(*p, "ratio_vs_numpy"))},
                cold,
                warm,
            )
        )
    title = "IBVS loop of the free-flying camera, depth solver in the loop"
    return Table(title, doc.file, "camera-steps/s", [label], rows, _top_compile_note(doc), machine_line(doc))


def read_visp(doc: Doc) -> Table:
    steps = doc.integer("steps")
    rows, peers = [], []
    for p in doc.rows("jaxservo"):
        source = doc.string(*p, "source")
        label = f"ViSP 3.5 loop, {source} depths"
        if label not in peers:
            peers.append(label)
        declared = doc.raw((*p, "depth_sources"))
        if not (declared is MISSING or declared is None or isinstance(declared, list)):
            doc.fail((*p, "depth_sources"), f"expected a list or null, got {_kind_name(declared)}")
        solver = "solver if used" if isinstance(declared, list) and declared else "solver every frame"
        chunks = doc.integer(*p, "chunks")
        rows.append(
            Row(
                f"free camera, {steps} steps, {_esc(source)} depths, {solver}, {chunks} chunk(s) at once",
                doc.integer(*p, "batch"),
                doc.number(*p, "steps_per_s"),
                {
                    label: Cell(
                        doc.number("visp", source, "iterations_per_s"), doc.number(*p, "ratio_vs_visp")
                    )
                },
                doc.number(*p, "compile_s"),
                None,
            )
        )
    notes = []
    agreement = doc.obj("agreement", required=False) or {}
    for source in agreement:
        notes.append(
            f"{source} depths, first {doc.integer('agreement', source, 'episodes')} episodes against ViSP's:"
            f" max |t_w_c| deviation {fmt_err(doc.number('agreement', source, 'max_position_m'))} m,"
            f" max |v_c(0)| deviation {fmt_err(doc.number('agreement', source, 'max_twist'))}"
            + (" (different estimators: not expected to agree)" if source != "true" else "")
        )
    title = "The free camera against ViSP's C++ loop (vpServo + vpSimulatorCamera, one thread)"
    return Table(title, doc.file, "camera-steps/s", peers, rows, notes, machine_line(doc))


def read_rollout(doc: Doc) -> Table:
    dtype = doc.string("args", "dtype", required=False) if doc.obj("args", required=False) else None
    frames = doc.integer("args", "frames", required=False) if doc.obj("args", required=False) else None
    loop = doc.number("c_python_loop", "env_steps_per_s")
    bare_label, loop_label = "MuJoCo C bare step", "MuJoCo C + Python-loop controller"
    rows = []
    for p in doc.rows("rows"):
        mjx = (*p, "mjx")
        doc.obj(*mjx)
        what = (
            "MJX arm" + (f", {frames} frames" if frames is not None else "") + (f", {dtype}" if dtype else "")
        )
        cold, warm = _row_compile(doc, p, mjx)
        rows.append(
            Row(
                what,
                doc.integer(*p, "batch"),
                doc.number(*mjx, "env_steps_per_s"),
                {
                    bare_label: Cell(
                        doc.number(*p, "c_bare_env_steps_per_s"), doc.number(*p, "ratio_vs_c_bare")
                    ),
                    loop_label: Cell(loop, doc.number(*p, "ratio_vs_c_python_loop")),
                },
                cold,
                warm,
            )
        )
        ch = (*p, "mjx_chunks")
        if doc.obj(*ch, required=False) is not None:
            rows.append(
                Row(
                    f"{what}, {doc.integer(*ch, 'chunks')} chunks at once",
                    doc.integer(*p, "batch"),
                    doc.number(*ch, "env_steps_per_s"),
                    {
                        bare_label: Cell(
                            doc.number(*p, "c_bare_env_steps_per_s"), doc.number(*ch, "ratio_vs_c_bare")
                        ),
                        loop_label: Cell(loop, doc.number(*ch, "ratio_vs_c_python_loop")),
                    },
                    doc.number(*ch, "compile_s"),
                    None,
                )
            )
    title = "Arm closed loop (an env-step is one physics step, vision included)"
    return Table(
        title,
        doc.file,
        "env-steps/s",
        [bare_label, loop_label],
        rows,
        _top_compile_note(doc),
        machine_line(doc),
    )


def read_generic(doc: Doc) -> Table:
    what, unit = doc.string("what"), doc.string("unit")
    peers = doc.obj("peers")
    if not peers:
        doc.fail(("peers",), "expected at least one peer, got an empty object")
    info = {k: (doc.string("peers", k, "name"), doc.number("peers", k, "rate")) for k in peers}
    rows = []
    for p in doc.rows("jaxservo"):
        doc.obj(*p, "ratios")
        cells = {info[k][0]: Cell(info[k][1], doc.number(*p, "ratios", k)) for k in peers}
        cold, warm = _row_compile(doc, p)
        label = " ".join(
            x
            for x in (doc.string(*p, "method", required=False), doc.string(*p, "dtype", required=False))
            if x
        )
        rows.append(Row(label or what, doc.integer(*p, "batch"), doc.number(*p, "rate"), cells, cold, warm))
    labels = [info[k][0] for k in peers]
    notes = _accuracy_note(doc) + _top_compile_note(doc)
    return Table(what, doc.file, unit, labels, rows, notes, machine_line(doc))


def _accuracy_note(doc: Doc, default_what: str = "relative depth error") -> list[str]:
    """The note on the optional ``accuracy`` object: per entry, whichever of median,
    p99, worst, valid and failures it has (of ``problems``)."""
    acc = doc.obj("accuracy", required=False) or {}
    parts = []
    for k in acc:
        a = ("accuracy", k)
        doc.obj(*a)
        bits = []
        for q in ("median", "p99", "worst"):
            v = doc.number(*a, q, required=False)
            if v is not None:
                bits.append(f"{q} {fmt_err(v)}")
        for count in ("valid", "failures"):
            c = doc.integer(*a, count, required=False)
            if c is not None:
                n = doc.integer(*a, "problems", required=False)
                bits.append(f"{c} {count}" + (f" of {n}" if n is not None else ""))
        parts.append(f"{k}: " + ", ".join(bits))
    if not parts:
        return []
    what = doc.string("accuracy_what", required=False) or default_what
    return [f"Accuracy ({what}): " + "; ".join(parts) + "."]


def read_compile(doc: Doc) -> CompileTable:
    rows = []
    for p in doc.rows("cases"):
        what = doc.string(*p, "what", required=False) or doc.string(*p, "case")
        times = []
        for k in ("cold", "warm"):
            doc.obj(*p, k)
            t = {q: doc.number(*p, k, q) for q in ("total_s", "trace_s", "lower_s", "xla_s")}
            for q in ("compiles", "cache_hits"):
                t[q] = doc.integer(*p, k, q, required=False)
            t["wall_s"] = doc.number(*p, k, "wall_s", required=False)
            times.append(t)
        rows.append((what, *times))
    notes = [
        "Cold: a new process on an empty persistent compilation cache; warm: a new process on the cache "
        "the cold one filled. Seconds summed over every program compiled; the wall time includes imports "
        "and running the case."
    ]
    title = doc.string("what", required=False) or "Compile times"
    return CompileTable(title, doc.file, rows, notes, machine_line(doc))


def read_latency(doc: Doc) -> LatencyTable:
    rows, changed = [], []
    top = doc.string("git", "commit") if isinstance(doc.raw(("git",)), dict) else None
    later: dict[str, list[str]] = {}  # cases measured at another commit than the file's
    for p in doc.rows("cases"):
        case = doc.string(*p, "case")
        what = doc.string(*p, "what", required=False) or ""
        expect = doc.integer(*p, "expect_exit", required=False)
        runs = []
        for k in ("cold", "warm"):
            doc.obj(*p, k)
            r = {q: doc.number(*p, k, q) for q in ("wall_s", "trace_s", "lower_s", "xla_s")}
            for q in ("exit", "compiles", "cache_hits", "runs"):
                r[q] = doc.integer(*p, k, q, required=False)
            r["wall_s_min"] = doc.number(*p, k, "wall_s_min", required=False)
            r["jax_imported"] = doc._get(
                (*p, k, "jax_imported"), lambda x: isinstance(x, bool), "a boolean", False
            )
            runs.append(r)
        rows.append((case, what, 0 if expect is None else expect, *runs))
        if doc._get((*p, "source_changed"), lambda x: isinstance(x, bool), "a boolean", False):
            changed.append(case)
        if isinstance(doc.raw((*p, "git")), dict):
            commit = doc.string(*p, "git", "commit")
            if commit != top:
                later.setdefault(commit[:7], []).append(case)
    notes = [
        "Cold: a new process on an empty persistent compilation cache; warm: a new process on the cache "
        "the cold one filled. Wall: from the process's spawn to its exit (the interpreter, the imports and "
        "the command); programs: those compiled, or loaded from the persistent cache on a hit; trace / "
        "lower / XLA: seconds summed over them (a hit's load counts as XLA)."
    ]
    if any((r["runs"] or 1) > 1 for row in rows for r in row[3:]):
        notes.append(
            "A wall time with a (min) is the median of the case's runs (each cold one on its own empty cache),"
            " with the fastest."
        )
    if changed:
        notes.append(f"jaxservo's sources changed during {', '.join(changed)}: cold and warm not comparable.")
    at = f" (the rest at {top[:7]})" if top else ""
    for commit, names in later.items():
        notes.append(f"Measured separately at commit {commit}{at}: {', '.join(names)}.")
    title = doc.string("what", required=False) or "Command latency"
    return LatencyTable(title, doc.file, rows, notes, machine_line(doc))


READERS = {
    "bench_latency": read_latency,
    "latency": read_latency,
    "bench_compile": read_compile,
    "bench_depth": read_depth,
    "bench_servo": read_servo,
    "bench_rollout": read_rollout,
    "bench_visp": read_visp,
}


def load(path: str) -> Table | CompileTable | LatencyTable:
    """The table of one benchmark JSON file (:class:`InputError` if it cannot be read)."""
    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror or e})") from e
    try:
        data = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise InputError(f"{path}: not valid JSON (not UTF-8 text at byte {e.start})") from e
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON ({e.msg} at line {e.lineno} column {e.colno})") from e
    except RecursionError as e:
        raise InputError(f"{path}: not valid JSON (nested too deeply)") from e
    doc = Doc(path, data)
    if not isinstance(data, dict):
        doc.fail((), f"expected a JSON object, got {_kind_name(data)}")
    name = data.get("benchmark")
    if not (isinstance(name, str) and name in READERS):
        name = Path(path).stem
    return READERS.get(name, read_generic)(doc)


def render(tables: list[Table]) -> str:
    head = (
        "<!-- Generated by experiments/speed_table.py from the benchmarks' JSON; do not edit by hand. -->\n"
        "Ratios are jaxservo's rate over the peer's, measured on the same machine in the same run: "
        '"ahead" where jaxservo is faster, "not yet" where it is not.\n'
    )
    renderers = {CompileTable: render_compile_table, LatencyTable: render_latency_table}
    return head + "".join("\n" + renderers.get(type(t), render_table)(t) for t in tables)


def replace_block(text: str, block: str, file: str = "README") -> str:
    """``text`` with the lines between the markers replaced by ``block``."""
    if text.count(START) != 1 or text.count(END) != 1:
        raise InputError(f"{file}: expected one '{START}' line and one '{END}' line")
    i, j = text.index(START), text.index(END)
    if j < i:
        raise InputError(f"{file}: '{END}' comes before '{START}'")
    return text[: i + len(START)] + "\n" + block.rstrip("\n") + "\n" + text[j:]


def update_readme(path: str, block: str) -> bool:
    """Replace the block in ``path`` (atomically); True if the file changed."""
    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror or e})") from e
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise InputError(f"{path}: not UTF-8 text") from e
    new = replace_block(text, block, path).encode("utf-8")
    if new == raw:
        return False
    target = Path(path)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=target.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(new)
        os.chmod(tmp, target.stat().st_mode & 0o7777)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog=PROG, description="Render the benchmarks' JSON as Markdown tables.")
    ap.add_argument("files", nargs="*", help=f"benchmark JSON files (default: {' '.join(DEFAULT_FILES)})")
    ap.add_argument("--readme", help="replace the speed-table block of this Markdown file")
    args = ap.parse_args(argv)
    try:
        tables = []
        for f in args.files or DEFAULT_FILES:
            if not Path(f).exists():
                print(f"{PROG}: note: {f}: not found, skipped", file=sys.stderr)
                continue
            tables.append(load(f))
        if not tables:
            raise InputError(f"{', '.join(args.files or DEFAULT_FILES)}: no benchmark results found")
        block = render(tables)
        sys.stdout.write(block)
        if args.readme:
            changed = update_readme(args.readme, block)
            print(f"{PROG}: {args.readme}: {'updated' if changed else 'unchanged'}", file=sys.stderr)
    except InputError as e:
        msg = str(e).replace("\r", "\\r").replace("\n", "\\n")  # one line, whatever the names
        print(f"{PROG}: error: {msg}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
