"""Benchmark: compile times of what a user runs first, cold (empty persistent
compilation cache) and warm (the cache the cold run filled), each in a fresh
process, with the time split into tracing, lowering and XLA compilation.

Cases (``--cases``, comma-separated):

- ``run``: ``jaxservo run`` on its built-in default config (the paper's arm
  experiment in MJX), called in-process as ``jaxservo.cli.main``;
- ``tune_grad``: one tuning gradient of ``configs/tune.yaml`` (reverse mode
  through the arm rollout with per-frame remat), called as the README and
  ``jaxservo tune`` call it: ``tune_runner.compiled(cfg).grad(sc, host_array(theta),
  train)``, after ``tune_runner.setup(cfg)``;
- ``tune_grad_forward``: the same gradient in forward mode (``gradient: forward``).

Each case runs twice in a new Python process: cold with ``JAXSERVO_JAX_CACHE``
set to a new empty folder, then warm on that folder. The worker listens to
JAX's monitoring events (``/jax/core/compile/jaxpr_trace_duration``,
``.../jaxpr_to_mlir_module_duration``, ``.../backend_compile_duration``,
``/jax/compilation_cache/cache_hits``) and reports their sums, the programs
whose XLA compile took over 0.5 s (by name), and the process's wall time from
the first import of the case to its end (which includes running it).

  python experiments/bench_compile.py [--cases run,tune_grad] [--out results/bench_compile.json]

The JSON written (experiments/speed_table.py renders it):

    {"benchmark": "bench_compile", "what": str, "unit": "s",
     "environment": {...},                       # experiments/_bench_env.environment()
     "cases": [{"case", "what",
                "cold": {"trace_s", "lower_s", "xla_s", "total_s", "compiles",
                         "cache_hits", "wall_s", "largest": [[name, xla_s]]},
                "warm": {... the same}}]}
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FLAG = "--xla_cpu_use_fusion_emitters=false"
EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace_s",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
    "/jax/core/compile/backend_compile_duration": "xla_s",
}
CASES = {
    "run": "jaxservo run (built-in default config: the paper's arm experiment)",
    "tune_grad": "one tuning gradient, configs/tune.yaml (reverse mode, per-frame remat)",
    "tune_grad_forward": "one tuning gradient, configs/tune.yaml, gradient: forward",
}


def _case_run(out: str) -> None:
    from jaxservo import cli

    rc = cli.main(["run", "--out", out])
    if rc != 0:
        raise RuntimeError(f"jaxservo run exited {rc}")


def _case_tune(out: str, gradient: str) -> None:
    import dataclasses

    import jax

    from jaxservo import config
    from jaxservo.runtime import configure_jax
    from jaxservo.tune import TuneConfig, initial_params
    from jaxservo.tune_runner import compiled, host_array, setup

    configure_jax()
    cfg = config.load(TuneConfig, ROOT / "configs" / "tune.yaml")
    cfg = dataclasses.replace(cfg, gradient=gradient)
    sc, train, _ = setup(cfg)
    jax.block_until_ready(compiled(cfg).grad(sc, host_array(initial_params(cfg)), train))


def worker(case: str, out: str) -> dict:
    t0 = time.perf_counter()
    from jax import monitoring

    sums = {v: 0.0 for v in EVENTS.values()}
    counts = {"compiles": 0, "cache_hits": 0}
    largest: list[tuple[str, float]] = []

    def on_duration(event: str, duration: float, **kw) -> None:
        key = EVENTS.get(event)
        if key is None:
            return
        sums[key] += duration
        if key == "xla_s":
            counts["compiles"] += 1
            if duration > 0.5:
                largest.append((str(kw.get("fun_name", "?")), duration))

    def on_event(event: str, **kw) -> None:
        if event == "/jax/compilation_cache/cache_hits":
            counts["cache_hits"] += 1

    monitoring.register_event_duration_secs_listener(on_duration)
    monitoring.register_event_listener(on_event)
    if case == "run":
        _case_run(out)
    else:
        _case_tune(out, "forward" if case == "tune_grad_forward" else "reverse")
    wall = time.perf_counter() - t0
    return {
        **{k: round(v, 3) for k, v in sums.items()},
        "total_s": round(sum(sums.values()), 3),
        **counts,
        "wall_s": round(wall, 3),
        "largest": [[n, round(d, 3)] for n, d in sorted(largest, key=lambda x: -x[1])[:6]],
    }


def _spawn(case: str, cache: str, out: str) -> dict:
    env = dict(os.environ, JAXSERVO_JAX_CACHE=cache)
    cmd = [sys.executable, __file__, "--worker", case, "--worker-out", out]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"{case} failed (exit {res.returncode}):\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def _fmt(d: dict) -> str:
    return (
        f"{d['total_s']:7.1f} s (trace {d['trace_s']:.1f}, lower {d['lower_s']:.1f}, XLA {d['xla_s']:.1f}; "
        f"{d['compiles']} compiles, {d['cache_hits']} cache hits; wall {d['wall_s']:.1f} s)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default="run,tune_grad,tune_grad_forward")
    ap.add_argument("--out", default="results/bench_compile.json")
    ap.add_argument("--worker", choices=sorted(CASES), help=argparse.SUPPRESS)
    ap.add_argument("--worker-out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(worker(args.worker, args.worker_out)))
        return
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        ap.error(f"--cases: unknown {unknown} (choose from {sorted(CASES)})")
    sys.path.insert(0, os.path.dirname(__file__))
    from _bench_env import environment

    os.environ.setdefault("XLA_FLAGS", FLAG)  # what the workers inherit, and what the JSON records
    started = environment()
    print(f"machine: {started['cpu_model']}, load {started['load_avg']['start']}", flush=True)
    rows = []
    for case in cases:
        tmp = tempfile.mkdtemp(prefix="bench_compile.")
        try:
            cache, out = os.path.join(tmp, "cache"), os.path.join(tmp, "out")
            os.makedirs(cache)
            cold = _spawn(case, cache, out + "-cold")
            print(f"  {case:18s} cold {_fmt(cold)}", flush=True)
            warm = _spawn(case, cache, out + "-warm")
            print(f"  {case:18s} warm {_fmt(warm)}", flush=True)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        rows.append({"case": case, "what": CASES[case], "cold": cold, "warm": warm})
    doc = {
        "benchmark": "bench_compile",
        "what": "Compile times, cold (empty persistent cache) and warm (its hit), each in a fresh process",
        "unit": "s",
        "environment": environment(started),
        "cases": rows,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
