"""Shared plumbing of the benchmarks: what machine and software a number was
measured on, and how long its compile took, cold and warm.

- :func:`environment` -> the ``"environment"`` block every benchmark JSON
  carries: Python, jax, jaxlib, numpy, OpenCV and PoseLib versions (``None``
  when not installed), the platform, the CPU model, family and model numbers
  (``cpu_family_model``) and SIMD extensions (``/proc/cpuinfo``;
  ``cpu_avx512``: whether it has AVX-512F), the core
  counts, the machine load (``os.getloadavg()``) at the start and the end
  of the run, the ``XLA_FLAGS`` in effect and the date (UTC). Call it once at the start and
  once at the end with the start's block: ``env = environment()`` ... ``env =
  environment(started=env)``.
- :func:`compile_times` -> ``{"cold_s", "warm_s", ...}``: the first call of a
  fresh ``jax.jit`` minus a steady call (cold), then the same for a second,
  fresh jitted function object built the same way in the same process (warm:
  retrace and lowering again, and the compile again unless the persistent
  compilation cache has it, which the result says).

Importing this module imports nothing heavy; JAX is imported inside the
functions that need it (the caller sets ``XLA_FLAGS`` before that).
"""

from __future__ import annotations

import contextlib
import datetime
import os
import platform
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from typing import Any

_DISTRIBUTIONS = {
    "jax": "jax",
    "jaxlib": "jaxlib",
    "numpy": "numpy",
    "opencv": "opencv-python-headless",
    "poselib": "poselib",
    "mujoco": "mujoco",
    "mujoco_mjx": "mujoco-mjx",
    "jaxservo": "jaxservo",
}

_SIMD = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_vnni", "amx_tile", "neon", "asimd", "sve")


def _dist_version(name: str) -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:
        return None


def _versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {"python": platform.python_version()}
    out.update({k: _dist_version(d) for k, d in _DISTRIBUTIONS.items()})
    if out["opencv"] is None:  # another OpenCV wheel (opencv-python, -contrib)
        try:
            import cv2

            out["opencv"] = cv2.__version__
        except ImportError:
            pass
    return out


def cpu_model() -> str | None:
    """The CPU's ``model name`` from ``/proc/cpuinfo`` (``None`` where there is none)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() in ("model name", "Model", "Hardware"):
                    return value.strip()
    except OSError:
        pass
    return platform.processor() or None


def cpu_family_model() -> str | None:
    """``"family F model M"`` from ``/proc/cpuinfo`` (x86: the CPU's generation,
    e.g. AMD family 23 model 49 is Zen 2, family 26 is Zen 5); None elsewhere."""
    got = {}
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() in ("cpu family", "model") and key.strip() not in got:
                    got[key.strip()] = value.strip()
                if not line.strip():
                    break
    except OSError:
        return None
    if "cpu family" not in got or "model" not in got:
        return None
    return f"family {got['cpu family']} model {got['model']}"


def cpu_simd() -> list[str]:
    """The SIMD extensions in ``/proc/cpuinfo``'s flags that XLA's CPU code can use."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() in ("flags", "Features"):
                    have = set(value.split())
                    return [x for x in _SIMD if x in have]
    except OSError:
        pass
    return []


def _load() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def environment(started: dict | None = None) -> dict[str, Any]:
    """The ``"environment"`` block of a benchmark's JSON (see the module docstring).

    ``started``: the block this returned at the start of the run; its
    ``load_avg.start`` is kept and ``load_avg.end`` is measured now."""
    try:
        available = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        available = os.cpu_count()
    env: dict[str, Any] = {
        "versions": _versions(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_model": cpu_model(),
        "cpu_family_model": cpu_family_model(),
        "cpu_simd": cpu_simd(),
        "cpu_avx512": "avx512f" in cpu_simd(),
        "cpu_count": os.cpu_count(),
        "cpus_available": available,
        "load_avg": {"start": _load(), "end": None},
        "xla_flags": os.environ.get("XLA_FLAGS"),
        "date_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    if "jax" in sys.modules:
        import jax

        env["jax_backend"] = jax.default_backend()
        env["jax_devices"] = len(jax.devices())
        env["jax_enable_x64"] = bool(jax.config.jax_enable_x64)
        env["jax_compilation_cache_dir"] = jax.config.jax_compilation_cache_dir
    if started is not None:
        env["load_avg"] = {"start": started["load_avg"]["start"], "end": _load()}
    return env


def compile_times(make_fn: Callable[[], Callable], *args, repeats: int = 3) -> dict[str, Any]:
    """Cold and warm compile seconds of the jitted function ``make_fn()`` on ``args``.

    ``make_fn`` builds a new jitted function object each call (e.g. ``lambda:
    jax.jit(jax.vmap(lambda u: solve(u)))``). Cold: its first call minus the
    fastest of ``repeats`` steady calls (``run_s``). Warm: the first call of a
    second ``make_fn()`` minus the same ``run_s``, in the same process: the
    retrace and lowering, and either a persistent-cache hit (``warm_cache_hits``
    > 0) or a full recompile. Both are differences of wall times: where a steady
    call is long and the machine busy, they carry that call's noise (``run_s``
    to ``run_s_max``), and a warm time can come out negative. A caller that
    wants the compiled function keeps it from ``make_fn`` (the last one built
    is the warm one)."""
    import jax
    from jax import monitoring

    hits = {"n": 0}

    def listener(event: str, **kwargs) -> None:
        if event == "/jax/compilation_cache/cache_hits":
            hits["n"] += 1

    def timed(f) -> float:
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        return time.perf_counter() - t0

    monitoring.register_event_listener(listener)
    try:
        f = make_fn()
        first = timed(f)
        cold_hits = hits["n"]
        runs = [timed(f) for _ in range(max(1, repeats))]
        run = min(runs)
        hits["n"] = 0
        g = make_fn()
        fresh = timed(g)
        warm_hits = hits["n"]
    finally:
        monitoring.unregister_event_listener(listener)
    cache = jax.config.jax_compilation_cache_dir
    return {
        "cold_s": first - run,
        "warm_s": fresh - run,
        "run_s": run,
        "run_s_max": max(runs),
        "first_call_s": first,
        "fresh_first_call_s": fresh,
        "persistent_cache": bool(cache),
        "cold_cache_hits": cold_hits,
        "warm_cache_hits": warm_hits,
        "warm_is": "persistent-cache hit" if warm_hits else "retrace + recompile",
    }


@contextlib.contextmanager
def jax_cache(mode: str):
    """``mode="temp"``: a new, empty persistent compilation cache for the run
    (so a cold compile is a real one and a warm one a cache hit), removed
    afterwards; ``"none"``: no persistent cache. Enter before the first compile."""
    import jax

    if mode not in ("temp", "none"):
        raise ValueError(f"jax cache mode must be 'temp' or 'none', got {mode!r}")
    cache_dir = tempfile.mkdtemp(prefix="jaxservo_bench_cache.") if mode == "temp" else None
    before = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)
    if cache_dir is not None:
        jax.config.update("jax_compilation_cache_dir", cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    try:
        yield cache_dir
    finally:
        if cache_dir is not None:
            # Compiles after the block neither write into the removed directory
            # nor land in the temporary cache.
            from jax.experimental.compilation_cache import compilation_cache

            jax.config.update("jax_compilation_cache_dir", before[0])
            jax.config.update("jax_persistent_cache_min_compile_time_secs", before[1])
            compilation_cache.reset_cache()
            shutil.rmtree(cache_dir, ignore_errors=True)


def time_call(f: Callable, *args, min_seconds: float = 1.0) -> float:
    """Mean seconds per call of ``f(*args)`` (blocking on its result), over as many
    calls as fill ``min_seconds``."""
    import jax

    reps, t = 0, 0.0
    while t < min_seconds:
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        t += time.perf_counter() - t0
        reps += 1
    return t / reps


def error_quantiles(err, quantiles=("median", "p99", "worst")) -> dict[str, float | None]:
    """Median, 99th percentile and largest of the finite entries of ``err`` (None
    where there are none)."""
    import numpy as np

    fin = np.asarray(err, np.float64)
    fin = fin[np.isfinite(fin)]
    stat = {"median": np.median, "p99": lambda x: np.quantile(x, 0.99), "worst": np.max}
    return {q: (float(stat[q](fin)) if len(fin) else None) for q in quantiles}


def jit_and_time(fn: Callable, *args, repeats: int = 3) -> tuple[dict[str, Any], Any, float]:
    """``jax.jit(fn)`` on ``args``: its :func:`compile_times` (cold and warm, each
    from a fresh ``jax.jit``), the result of the last one, and its mean seconds
    per call (:func:`time_call`)."""
    import jax

    made = []

    def make():
        # a new function object each time, so JAX's in-memory caches do not serve
        # the second one: its compile is the persistent cache's (or a recompile)
        made.append(jax.jit(lambda *a: fn(*a)))
        return made[-1]

    comp = compile_times(make, *args, repeats=repeats)
    f = made[-1]
    out = jax.block_until_ready(f(*args))
    return comp, out, time_call(f, *args)


def time_chunks(f: Callable, batch, workers: int, repeats: int = 3) -> tuple[float, float, Any]:
    """``f(batch)`` (a ``jax.jit`` of one batch-leading pytree) run as
    :func:`jaxservo._chunks.map_chunks` does it, in ``workers`` chunks at once:
    ``(compile_s, run_s, result)``, ``run_s`` the fastest of ``repeats`` calls
    after the first (which compiles the chunk's program, once)."""
    from jaxservo._chunks import map_chunks

    programs: dict = {}

    def compile(chunk):
        if "c" not in programs:
            t0 = time.perf_counter()
            programs["c"] = f.lower(chunk).compile()
            programs["compile_s"] = time.perf_counter() - t0
        return programs["c"]

    times, out = [], None
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        out = map_chunks(compile, batch, workers=workers)
        times.append(time.perf_counter() - t0)
    return programs["compile_s"], min(times[1:]), out
