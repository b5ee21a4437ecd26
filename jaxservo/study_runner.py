"""Running a :class:`jaxservo.study.StudyConfig`: chunks over devices and processes,
atomic Parquet files, resume, merge and the per-condition summary.

Layout of a study folder::

    config.yaml            the resolved configuration (a resumed run must match it)
    chunks/chunk-NNNNNN.parquet   one per chunk of episodes, written atomically
    episodes.parquet       every episode, one row each (after the merge)
    columns.json           what each column means
    summary.csv, summary.txt, summary.json   one row per condition
    *.png                  plots (see :func:`jaxservo.plots.study_figures`)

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
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from jaxservo import config as cfgmod
from jaxservo.io import _atomic, atomic_write_text, claim_folder, write_json
from jaxservo.scenario import build_scenario
from jaxservo.study import (
    CONDITION_COLUMNS,
    EPISODE_DOCS,
    METRIC_DOCS,
    StudyConfig,
    condition_arrays,
    episode_metrics,
)


class StudyError(RuntimeError):
    """A study folder cannot be used as asked (another study's, or incomplete)."""


def chunk_path(out: Path, k: int) -> Path:
    return Path(out) / "chunks" / f"chunk-{k:06d}.parquet"


def n_chunks(cfg: StudyConfig) -> int:
    return math.ceil(cfg.n_episodes / cfg.chunk_size)


@functools.lru_cache(maxsize=8)
def _compiled(cfg: StudyConfig):
    """The jitted chunk function of ``cfg``: episode indices (S,) -> dict of (S,)
    metrics. The same program runs every chunk on every device."""

    def chunk(sc, conds, idx):
        return jax.vmap(lambda i: episode_metrics(cfg, sc, conds, i))(idx)

    return jax.jit(chunk)


def setup(cfg: StudyConfig):
    """The study's base scenario and condition arrays (host-side, once)."""
    sc = build_scenario(cfg.scenario)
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
    E = cfg.episodes_per_condition
    c = idx // E
    cols = {"episode": pa.array(idx.astype(np.int64)), "condition": pa.array(c.astype(np.int32))}
    cols["pose"] = pa.array((idx % E).astype(np.int32))
    for name in CONDITION_COLUMNS:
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

    with _atomic(path, "wb") as f:
        pq.write_table(table, f)


def _check_folder(cfg: StudyConfig, out: Path) -> None:
    if not claim_folder(out, cfgmod.to_dict(cfg)):
        raise StudyError(
            f"{out} holds the results of another study (its config.yaml differs); use another folder"
        )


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
    from tqdm import tqdm

    out = Path(out)
    nproc, pid = jax.process_count(), jax.process_index()
    if pid == 0:
        _check_folder(cfg, out)
    devices = tuple(jax.local_devices() if devices is None else devices)
    mine = [k for k in range(n_chunks(cfg)) if k % nproc == pid]
    todo = [k for k in mine if not chunk_path(out, k).exists()]
    S, N = cfg.chunk_size, cfg.n_episodes
    size = lambda k: min(S, N - k * S)
    t0 = time.perf_counter()
    sc, conds = setup(cfg) if todo else (None, None)  # a finished study only re-merges
    bar = tqdm(
        total=sum(size(k) for k in mine),
        initial=sum(size(k) for k in mine if k not in todo),
        unit="ep",
        desc=f"{cfg.name} [{cfg.backend}]" + (f" process {pid}/{nproc}" if nproc > 1 else ""),
        disable=not progress,
        smoothing=0.1,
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


def wilson_interval(k: np.ndarray, n: np.ndarray, z: float = 1.959963984540054):
    """Wilson score interval (95 % by default) of a binomial proportion k / n."""
    k, n = np.asarray(k, float), np.asarray(n, float)
    safe = np.maximum(n, 1.0)
    p = k / safe
    den = 1 + z * z / safe
    centre = (p + z * z / (2 * safe)) / den
    half = z * np.sqrt(p * (1 - p) / safe + z * z / (4 * safe * safe)) / den
    lo, hi = np.where(n > 0, centre - half, np.nan), np.where(n > 0, centre + half, np.nan)
    return lo, hi


def condition_summary(df):
    """One row per condition (pandas): episodes, valid starts, success rate with its
    95 % Wilson interval, median and 90th-percentile settling time of the converged
    episodes, and medians of the final pixel error and depth errors."""
    import pandas as pd

    rows = []
    for c, g in df.groupby("condition", sort=True):
        ok = g[g["start_ok"]]
        conv = ok[ok["converged"]]
        n, k = len(ok), int(ok["converged"].sum())
        lo, hi = wilson_interval(k, n)
        t = conv["settling_time_s"].to_numpy()
        row = {name: g[name].iloc[0] for name in CONDITION_COLUMNS}
        row.update(
            condition=int(c),
            episodes=len(g),
            valid_starts=n,
            converged=k,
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


def format_condition_summary(s) -> str:
    """The summary as a fixed-width text table (varying factors only)."""
    varying = [c for c in CONDITION_COLUMNS if s[c].nunique() > 1]
    cols = ["condition", *varying, "valid_starts", "success_rate", "success_lo", "success_hi"]
    cols += ["settling_median_s", "settling_p90_s", "final_error_median_px", "depth_error_first_median"]
    fmt = {c: "{:.3f}".format for c in cols if s[c].dtype.kind == "f"}
    return s[cols].to_string(index=False, formatters=fmt)


def finish(
    cfg: StudyConfig, out: str | Path, *, timing: dict | None = None, devices: int = 1, processes: int = 1
) -> dict:
    """Merge the chunks, write ``episodes.parquet``, the summary files and plots.
    Returns the summary dict (also ``summary.json``)."""
    from jaxservo.plots import study_figures

    out = Path(out)
    table = merge(cfg, out)
    docs = {**EPISODE_DOCS, **METRIC_DOCS}
    table = table.replace_schema_metadata({"jaxservo.columns": json.dumps(docs)})
    _write_parquet(out / "episodes.parquet", table)
    write_json(out / "columns.json", docs)
    df = table.to_pandas()
    s = condition_summary(df)
    with _atomic(out / "summary.csv", "w") as f:
        s.to_csv(f, index=False)
    text = format_condition_summary(s)
    atomic_write_text(out / "summary.txt", text + "\n")
    figures = study_figures(df, s, out)
    summary = {
        "name": cfg.name,
        "backend": cfg.backend,
        "episodes": cfg.n_episodes,
        "conditions": len(cfg.conditions),
        "valid_starts": int(df["start_ok"].sum()),
        "success_rate": float(df.loc[df["start_ok"], "converged"].mean()),
        "devices_per_process": devices,
        "processes": processes,
        "timing": timing or {},
        "figures": [str(p.name) for p in figures],
        "by_condition": s.to_dict(orient="records"),
    }
    if timing and timing.get("episodes_run"):
        summary["timing"]["episodes_per_s"] = timing["episodes_run"] / max(timing["total_s"], 1e-9)
    write_json(out / "summary.json", summary)
    summary["text"] = text
    return summary


def load_study(out: str | Path) -> StudyConfig:
    """The resolved :class:`StudyConfig` saved in the study folder ``out``
    (``out/config.yaml``), e.g. to merge or summarise it again."""
    return cfgmod.load(StudyConfig, Path(out) / "config.yaml")
