"""Running a :class:`jaxservo.study.StudyConfig`: chunks over devices and processes,
atomic Parquet files, resume, merge and the per-condition summary.

Layout of a study folder::

    config.yaml            the resolved configuration (a resumed run must match it)
    chunks/chunk-NNNNNN.parquet   one per chunk of episodes, written atomically
    episodes.parquet       every episode, one row each (after the merge)
    columns.json           what each column means
    summary.csv, summary.txt, summary.json   one row per condition
    *.png                  plots (see :func:`jaxservo.plots.study_figures`)
    report.html            one page: config, table, figures (:mod:`jaxservo.report`)

A study with a design (:class:`jaxservo.study.DesignConfig`) writes, instead of
the per-condition summary and its plots (one condition per episode),
``indices.json``, ``indices.csv`` and ``indices.txt`` (the sensitivity indices
of each output, :func:`design_indices`), ``sensitivity_indices.png``
(:func:`jaxservo.plots.sensitivity_figure`), ``summary.json`` and
``report.html`` (config, design, indices per output, figure:
:func:`jaxservo.report.design_sections`).

Chunk ``k`` holds episodes ``[k S, (k + 1) S)`` (S = ``chunk_size``). With P
processes (``jax.distributed``), process p runs the chunks with ``k % P == p``;
each process runs ``D`` chunks at a time, one per local device, so every chunk
is computed by the same single-device program of the same shape, whatever D and
P are: the table is bit for bit the same. A chunk already on disk is not run again:
a stopped study started again resumes, and gives the same table.
"""

from __future__ import annotations

import functools
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from jaxservo import config as cfgmod
from jaxservo import gsa, io
from jaxservo._export import KeptJit
from jaxservo.io import atomic_open, atomic_write_text, write_json
from jaxservo.scenario import build_scenario
from jaxservo.stats import (  # wilson_interval: re-exported for callers
    condition_summary,
    format_condition_summary,
    wilson_interval,  # noqa: F401
)
from jaxservo.study import (
    CONDITION_COLUMNS,
    DESIGN_COLUMNS,
    EPISODE_DOCS,
    METRIC_DOCS,
    StudyConfig,
    condition_arrays,
    design_rows,
    episode_metrics,
)
from jaxservo.study_folder import (  # load_study, chunk_path, n_chunks: re-exported, their old home
    StudyError,
    chunk_path,
    load_study,  # noqa: F401
    n_chunks,
)


class FinishError(StudyError):
    """The finishing step failed after the table was written (see :func:`finish`)."""


@functools.lru_cache(maxsize=8)
def _compiled(cfg: StudyConfig):
    """The jitted chunk function of ``cfg``: episode indices (S,) -> dict of (S,)
    metrics. The same program runs every chunk on every device."""

    def chunk(sc, conds, idx):
        return jax.vmap(lambda i: episode_metrics(cfg, sc, conds, i))(idx)

    # Kept traced (jaxservo._export): a resumed study traces nothing again.
    return KeptJit("study-chunk", chunk, (json.dumps(cfgmod.to_dict(cfg), sort_keys=True),))


def setup(cfg: StudyConfig):
    """The study's base scenario and condition arrays (host-side, once)."""
    try:
        sc = build_scenario(cfg.base_scenario())
    except cfgmod.ConfigError as e:
        raise e.under("scenario.") from None
    return jax.device_get((sc, condition_arrays(cfg, sc.arm.q_min.dtype)))


def run_chunks(cfg: StudyConfig, sc, conds, chunks: list[int], devices=None) -> dict:
    """Metrics (numpy, one row per episode) of up to ``len(devices)`` chunks at
    once, one chunk per device.

    The episode indices of the group are one array sharded over a mesh of the
    devices (``jax.sharding.NamedSharding``, one chunk per shard); each device
    runs the same single-device program on its shard (JAX dispatches them
    asynchronously, so they run concurrently) and the results are assembled into
    arrays of the same sharding. A chunk's numbers are thus bit for bit the same
    on any number of devices or processes. (``shard_map`` over the mesh compiles
    one multi-device program instead, whose results differed from the
    single-device ones by about 1e-12 relative.)
    """
    devices = tuple(jax.local_devices() if devices is None else devices)
    if not 1 <= len(chunks) <= len(devices):
        raise ValueError(f"{len(chunks)} chunks for {len(devices)} devices")
    devices = devices[: len(chunks)]
    S, N = cfg.chunk_size, cfg.n_episodes
    fn = _compiled(cfg)
    idx = np.concatenate([np.minimum(np.arange(k * S, (k + 1) * S), N - 1) for k in chunks]).astype(np.int32)
    sharding = NamedSharding(Mesh(np.asarray(devices), ("d",)), P("d"))
    idx_d = jax.device_put(idx, sharding)
    local = {s.device: fn(*jax.device_put((sc, conds), s.device), s.data) for s in idx_d.addressable_shards}
    names = list(next(iter(local.values())))
    out = {
        k: jax.make_array_from_single_device_arrays((len(idx),), sharding, [local[d][k] for d in devices])
        for k in names
    }
    return {"index": idx, **{k: np.asarray(v) for k, v in out.items()}}


def _table(cfg: StudyConfig, idx: np.ndarray, metrics: dict):
    import pyarrow as pa

    conds = cfg.conditions
    c = idx // cfg.per_condition
    cols = {"episode": pa.array(idx.astype(np.int64)), "condition": pa.array(c.astype(np.int32))}
    cols["pose"] = pa.array(cfg.pose_index(idx).astype(np.int32))
    for name in (*CONDITION_COLUMNS, *cfg.design_columns):
        cols[name] = pa.array([conds[i][name] for i in c])
    for name in METRIC_DOCS:
        v = metrics[name]
        if v.dtype.kind == "f":
            cols[name] = pa.array(v.astype(np.float64), mask=np.isnan(v))
        else:
            cols[name] = pa.array(v)
    return pa.table(cols)


def _write_parquet(path: Path, table) -> None:
    import pyarrow.parquet as pq

    with atomic_open(path, "wb") as f:
        pq.write_table(table, f)


def _check_folder(cfg: StudyConfig, out: Path, *, claim: bool) -> None:
    """:func:`jaxservo.io.resume_folder` for ``cfg``, raising :class:`StudyError`."""
    try:
        io.resume_folder(out, "study", cfgmod.to_dict(cfg), claim=claim, what="the results of another study")
    except io.FolderError as e:
        raise StudyError(str(e).removeprefix("--out ")) from None


def run_study(
    cfg: StudyConfig,
    out: str | Path,
    *,
    progress: bool = True,
    devices=None,
    on_chunk: Callable[[int], None] | None = None,
) -> dict | None:
    """Run the chunks of ``cfg`` that this process owns and are not on disk yet,
    then (on process 0, after every process is done) merge and summarise.

    Returns the summary (see :func:`finish`), or None on processes other than 0.
    ``on_chunk(k)`` is called after chunk ``k`` is written.
    """
    out = Path(out)
    nproc, pid = jax.process_count(), jax.process_index()
    if pid == 0:
        _check_folder(cfg, out, claim=False)
    devices = tuple(jax.local_devices() if devices is None else devices)
    mine = [k for k in range(n_chunks(cfg)) if k % nproc == pid]
    todo = [k for k in mine if not chunk_path(out, k).exists()]
    S, N = cfg.chunk_size, cfg.n_episodes
    size = lambda k: min(S, N - k * S)
    t0 = time.perf_counter()
    sc, conds = setup(cfg) if todo else (None, None)  # a finished study only re-merges
    if pid == 0:
        _check_folder(cfg, out, claim=True)
    bar = io.progress_bar(
        sum(size(k) for k in mine),
        f"{cfg.name} [{cfg.backend}]" + (f" process {pid}/{nproc}" if nproc > 1 else ""),
        unit="ep",
        initial=sum(size(k) for k in mine if k not in todo),
        enabled=progress,
    )
    if todo and progress:
        io.announce(
            f"compiling the episode program ({cfg.chunk_size} episodes per chunk); the first"
            f" {min(len(devices), len(todo))} chunk(s) wait for it"
        )
    ran = 0
    t_first = None
    with bar:
        for g in range(0, len(todo), len(devices)):
            group = todo[g : g + len(devices)]
            res = run_chunks(cfg, sc, conds, group, devices)
            for n, k in enumerate(group):
                sl = slice(n * S, n * S + size(k))
                _write_parquet(
                    chunk_path(out, k), _table(cfg, res["index"][sl], {m: res[m][sl] for m in METRIC_DOCS})
                )
                bar.update(size(k))
                ran += size(k)
                if on_chunk is not None:
                    on_chunk(k)
            t_first = t_first or time.perf_counter()
    t1 = time.perf_counter()
    if nproc > 1:
        _wait_for_all_chunks(cfg, out)
        from jax.experimental import multihost_utils

        # Every process gets here within a poll interval of the others, well inside
        # the 30 s in which the CPU collectives (gloo) must first connect.
        multihost_utils.sync_global_devices("jaxservo-study-chunks-written")
    if pid != 0:
        return None
    timing = {"setup_and_first_group_s": (t_first or t1) - t0, "total_s": t1 - t0, "episodes_run": ran}
    return finish(cfg, out, timing=timing, devices=len(devices), processes=nproc)


def _wait_for_all_chunks(cfg: StudyConfig, out: Path, poll_s: float = 0.5) -> None:
    """Wait until every process's chunks are on the (shared) disk. Processes end
    their shares minutes apart (work and compile differ); a collective barrier
    alone would time out. A process that dies is reported by jax.distributed's
    coordination service (heartbeats), which ends the others."""
    t0 = last = time.perf_counter()
    while missing := [k for k in range(n_chunks(cfg)) if not chunk_path(out, k).exists()]:
        if time.perf_counter() - last > 60:
            last = time.perf_counter()
            print(
                f"waiting for {len(missing)} chunk(s) of the other processes ({last - t0:.0f} s)",
                file=sys.stderr,
                flush=True,
            )
        time.sleep(poll_s)


def merge(cfg: StudyConfig, out: str | Path):
    """Join every chunk file into one table sorted by episode (pyarrow Table).
    Raises :class:`StudyError` naming the missing chunks."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = Path(out)
    missing = [k for k in range(n_chunks(cfg)) if not chunk_path(out, k).exists()]
    if missing:
        raise StudyError(
            f"{len(missing)} chunk(s) missing in {out}/chunks (first: {missing[0]}); run the study again to finish them"
        )
    table = pa.concat_tables([pq.read_table(chunk_path(out, k)) for k in range(n_chunks(cfg))])
    table = table.sort_by("episode")
    ep = table.column("episode").to_numpy()
    if not np.array_equal(ep, np.arange(cfg.n_episodes)):
        raise StudyError(f"chunks in {out}/chunks do not hold episodes 0..{cfg.n_episodes - 1} exactly once")
    return table


def _summary_head(cfg: StudyConfig, df, devices: int, processes: int, timing: dict | None, figures) -> dict:
    """The fields both finishing steps (grid and design) start ``summary.json``
    with: the study, its valid starts and success rate, how it ran, its figures."""
    ok = df["start_ok"].to_numpy(bool)
    return {
        "name": cfg.name,
        "backend": cfg.backend,
        "episodes": cfg.n_episodes,
        "valid_starts": int(ok.sum()),
        "success_rate": float(df["converged"].to_numpy(bool)[ok].mean()) if ok.any() else float("nan"),
        "devices_per_process": devices,
        "processes": processes,
        "timing": timing or {},
        "figures": [str(p.name) for p in figures],
    }


def _close(out: Path, summary: dict, failed: list[str], timing: dict | None, text: str) -> dict:
    """The end of both finishing steps (grid and design): the episode rate,
    ``summary.json``, a :class:`FinishError` naming what failed, else the folder
    marked complete; returns ``summary`` with its ``text``."""
    if timing and timing.get("episodes_run"):
        summary["timing"]["episodes_per_s"] = timing["episodes_run"] / max(timing["total_s"], 1e-9)
    write_json(out / "summary.json", summary)
    if failed:
        raise FinishError(
            f"{out}: episodes.parquet and summary.json are written, but {'; '.join(failed)}"
            f" (run 'jaxservo merge {out}' to retry)"
        )
    io.mark_complete(out, "study")
    summary["text"] = text
    return summary


def finish(
    cfg: StudyConfig, out: str | Path, *, timing: dict | None = None, devices: int = 1, processes: int = 1
) -> dict:
    """Merge the chunks, write ``episodes.parquet``, the summary files and plots,
    then ``summary.json`` and (last) ``job.json`` marked complete. Returns the
    summary dict (also ``summary.json``).

    A failure after the merge loses nothing: every file that can still be
    written is written (``summary.json`` lists what failed under ``failed``)
    and a :class:`StudyError` says what failed; ``jaxservo merge`` retries.
    """
    from jaxservo.plots import study_figures
    from jaxservo.report import write_report

    out = Path(out)
    table = merge(cfg, out)
    docs = {**EPISODE_DOCS, **{k: DESIGN_COLUMNS[k] for k in cfg.design_columns}, **METRIC_DOCS}
    if cfg.design is not None:
        docs["pose"] = "random-draw index of the design row (initial pose, hand-eye directions, noise)"
    table = table.replace_schema_metadata({"jaxservo.columns": json.dumps(docs)})
    _write_parquet(out / "episodes.parquet", table)
    write_json(out / "columns.json", docs)
    df = table.to_pandas()
    if cfg.design is not None:
        return _finish_design(cfg, out, df, timing=timing, devices=devices, processes=processes)
    failed: list[str] = []
    s, text, figures = None, "", []
    try:
        s = condition_summary(df)
        with atomic_open(out / "summary.csv", "w") as f:
            s.to_csv(f, index=False)
        text = format_condition_summary(s)
        atomic_write_text(out / "summary.txt", text + "\n")
    except Exception as e:  # the finishing step must not lose the table
        failed.append(f"the per-condition summary: {type(e).__name__}: {e}")
    if s is not None:
        try:
            figures = study_figures(df, out, horizon=cfg.scenario.duration)
        except Exception as e:
            failed.append(f"the figures: {type(e).__name__}: {e}")
    if s is not None:
        try:
            write_report(
                out, s, figures, title=f"Study {cfg.name} ({cfg.backend}, {cfg.n_episodes} episodes)"
            )
        except Exception as e:
            failed.append(f"the report: {type(e).__name__}: {e}")
    summary = {
        **_summary_head(cfg, df, devices, processes, timing, figures),
        "conditions": len(cfg.conditions),
        "by_condition": s.to_dict(orient="records") if s is not None else None,
        "failed": failed,
        **io.provenance(),
    }
    return _close(out, summary, failed, timing, text)


def design_outputs(cfg: StudyConfig, df) -> dict[str, np.ndarray]:
    """The design's outputs (``cfg.design.outputs``) of the episode table ``df``
    in episode order, as float arrays: booleans as 0/1, a settling time that
    never came (inf) as the episode's duration (censored at the horizon)."""
    df = df.sort_values("episode")
    out = {}
    for name in cfg.design.outputs:
        y = df[name].to_numpy(np.float64, na_value=np.nan)
        if name == "settling_time_s":
            y = np.where(np.isposinf(y), cfg.scenario.duration, y)
        out[name] = y
    return out


def design_indices(cfg: StudyConfig, df) -> dict[str, dict]:
    """The sensitivity indices (:func:`jaxservo.gsa.analyze`) of each output of a
    design study's episode table ``df``, by output name."""
    d = cfg.design
    X, _ = design_rows(d)
    bounds = d.factors.bounds()
    return {
        name: gsa.analyze(
            d.method,
            bounds,
            X,
            y,
            levels=d.levels,
            bootstrap=d.bootstrap,
            conf_level=d.conf_level,
            seed=d.seed,
        )
        for name, y in design_outputs(cfg, df).items()
    }


def _finish_design(cfg: StudyConfig, out: Path, df, *, timing, devices: int, processes: int) -> dict:
    """:func:`finish` of a design study: the indices files, their figure,
    report.html, summary.json."""
    import pandas as pd

    from jaxservo.plots import sensitivity_figure
    from jaxservo.report import design_sections, write_report

    failed: list[str] = []
    indices, text, figures, design = None, "", [], None
    ok = df["start_ok"].to_numpy(bool)
    try:
        indices = design_indices(cfg, df)
        design = {
            "method": cfg.design.method,
            "samples": cfg.design.samples,
            **({"levels": cfg.design.levels} if cfg.design.method == "morris" else {}),
            "episodes": cfg.n_episodes,
            "conf_level": cfg.design.conf_level,
            "bootstrap": cfg.design.bootstrap,
            "factors": {k: list(v) for k, v in cfg.design.factors.bounds().items()},
            "outputs": indices,
        }
        write_json(out / "indices.json", design)
        with atomic_open(out / "indices.csv", "w") as f:
            pd.DataFrame(gsa.indices_rows(indices)).to_csv(f, index=False)
        text = gsa.format_indices(indices)
        atomic_write_text(out / "indices.txt", text + "\n")
    except Exception as e:  # the finishing step must not lose the table
        failed.append(f"the sensitivity indices: {type(e).__name__}: {e}")
    if indices is not None:
        try:
            figures = [sensitivity_figure(indices, out / "sensitivity_indices.png")]
        except Exception as e:
            failed.append(f"the figures: {type(e).__name__}: {e}")
        try:
            conv = df["converged"].to_numpy(bool)[ok]
            write_report(
                out,
                None,
                figures,
                title=f"Design study {cfg.name} ({cfg.backend}, {cfg.design.method}, {cfg.n_episodes} episodes)",
                notes=[
                    f"{int(ok.sum())} valid starts of {cfg.n_episodes} episodes, {int(conv.sum())} converged;"
                    " the indices use every episode (indices.json, indices.csv, indices.txt)."
                ],
                sections=design_sections(design),
            )
        except Exception as e:
            failed.append(f"the report: {type(e).__name__}: {e}")
    summary = {
        **_summary_head(cfg, df, devices, processes, timing, figures),
        "design": cfg.design.method,
        "indices": indices,
        "failed": failed,
        **io.provenance(),
    }
    return _close(out, summary, failed, timing, text)
