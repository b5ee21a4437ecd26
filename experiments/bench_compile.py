"""Benchmark: compile times of what a user runs first, cold (empty persistent
compilation cache) and warm (the cache the cold run filled), each in a fresh
process, with the time split into tracing, lowering and XLA compilation.

Cases (``--cases``, comma-separated):

- ``run``: ``jaxservo run`` on its built-in default config (the paper's arm
  experiment in MJX), called in-process as ``jaxservo.cli.main``;
- ``tune_grad``: one tuning gradient of ``configs/tune.yaml`` as shipped
  (forward mode through the arm rollout), called as the README and
  ``jaxservo tune`` call it: ``tune_runner.compiled(cfg).grad(sc, host_array(theta),
  train)``, after ``tune_runner.setup(cfg)``;
- ``tune_grad_reverse``: the same gradient in reverse mode (``gradient: reverse``,
  per-frame remat).

Each case runs twice in a new Python process (experiments/bench_latency.py's
worker, which this benchmark shares): cold with ``JAXSERVO_JAX_CACHE``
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
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FLAG = "--xla_cpu_use_fusion_emitters=false"
CASES = {
    "run": "jaxservo run (built-in default config: the paper's arm experiment)",
    "tune_grad": "one tuning gradient, configs/tune.yaml (as shipped: forward mode)",
    "tune_grad_reverse": "one tuning gradient, configs/tune.yaml, gradient: reverse (per-frame remat)",
}


def _spawn(case: str, cache: str, out: str) -> dict:
    """One fresh worker process of experiments/bench_latency.py (its compile-event
    listeners and its in-process tuning cases), in this benchmark's schema."""
    from bench_latency import spawn

    res = spawn(["run", "--out", out] if case == "run" else [f":{case}"], cache)
    if res["exit"] != 0:
        raise RuntimeError(f"{case} failed (exit {res['exit']}):\n{res.get('output_tail', '')}")
    times = {k: res[k] for k in ("trace_s", "lower_s", "xla_s")}
    return {
        **times,
        "total_s": round(sum(times.values()), 3),
        "compiles": res["compiles"],
        "cache_hits": res["cache_hits"],
        "wall_s": res["process_s"],
        "largest": res["largest"],
    }


def _fmt(d: dict) -> str:
    return (
        f"{d['total_s']:7.1f} s (trace {d['trace_s']:.1f}, lower {d['lower_s']:.1f}, XLA {d['xla_s']:.1f}; "
        f"{d['compiles']} compiles, {d['cache_hits']} cache hits; wall {d['wall_s']:.1f} s)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default="run,tune_grad,tune_grad_reverse")
    ap.add_argument("--out", default="results/bench_compile.json")
    args = ap.parse_args()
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
