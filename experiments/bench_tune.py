"""Cost of one tuning gradient through the MJX arm: time and peak memory of
reverse mode with per-frame remat (what ``jaxservo tune`` uses), reverse mode
without remat, forward mode (``jax.jacfwd``) and central finite differences (the
alternative without autodiff: 2P forward rollouts), side by side.

Each mode runs in its own process (peak RSS is per process). The default is the
issue's case: configs/tune.yaml's scenario (15 s at 1 kHz, 30 Hz vision, 3
parameters) over a batch of 64 episodes. Reverse mode without remat runs only if
XLA's planned temporary memory fits ``--max-gb``; otherwise its plan is reported.

  python experiments/bench_tune.py [--batch 64] [--duration 15] [--out results/bench_tune.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODES = ("reverse_remat", "reverse", "forward", "finite_differences")


def worker(mode: str, batch: int, duration: float, max_gb: float) -> dict:
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")
    import jax

    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_compilation_cache_dir", os.path.expanduser("~/.cache/jaxservo/jax"))
    import jax.numpy as jnp

    from jaxservo import config
    from jaxservo.tune import TuneConfig, batch_terms, initial_params, loss_and_grad
    from jaxservo.tune_runner import setup

    cfg = config.load(TuneConfig, ROOT / "configs" / "tune.yaml")
    cfg = dataclasses.replace(
        cfg,
        train_episodes=batch,
        heldout_episodes=1,
        scenario=dataclasses.replace(cfg.scenario, duration=duration),
        gradient="forward" if mode == "forward" else "reverse",
    )
    sc, train, _ = setup(cfg)
    th = jnp.asarray(initial_params(cfg))
    if mode == "finite_differences":
        fn = jax.jit(lambda th: jnp.mean(batch_terms(cfg, sc, th, train).loss))
    else:
        if mode == "reverse":  # the same loss without the per-frame checkpoint
            import jaxservo.tune as tune

            orig = tune.episode_loss

            def no_remat(cfg_, sc_, th_, ep, k):
                return orig(dataclasses.replace(cfg_, gradient="forward"), sc_, th_, ep, k)

            tune.episode_loss = no_remat
        fn = jax.jit(lambda th: loss_and_grad(cfg, sc, th, train).grad)
    t0 = time.perf_counter()
    compiled = fn.lower(th).compile()
    t_compile = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    planned = (mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes) / 2**30
    res = {
        "mode": mode,
        "batch": batch,
        "duration_s": duration,
        "compile_s": t_compile,
        "planned_GiB": planned,
    }
    if planned > max_gb:
        res.update(ran=False, note=f"XLA plans {planned:.1f} GiB > --max-gb {max_gb}")
        return res
    t0 = time.perf_counter()
    if mode == "finite_differences":
        h = 1e-5
        grad = [
            float((compiled(th.at[i].add(h)) - compiled(th.at[i].add(-h))) / (2 * h))
            for i in range(th.shape[0])
        ]
    else:
        grad = [float(g) for g in jax.block_until_ready(compiled(th))]
    res.update(
        ran=True,
        run_s=time.perf_counter() - t0,
        grad=grad,
        peak_rss_GiB=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
        rollouts=(2 * th.shape[0] if mode == "finite_differences" else 1) * batch,
    )
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--duration", type=float, default=15.0)
    ap.add_argument("--max-gb", type=float, default=12.0)
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--out", default="results/bench_tune.json")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        print(json.dumps(worker(a.worker, a.batch, a.duration, a.max_gb)))
        return
    rows = []
    for mode in a.modes.split(","):
        print(f"running {mode} ...", file=sys.stderr, flush=True)
        cmd = [
            sys.executable,
            __file__,
            "--worker",
            mode,
            "--batch",
            str(a.batch),
            "--duration",
            str(a.duration),
        ]
        cmd += ["--max-gb", str(a.max_gb)]
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        if p.returncode != 0:
            rows.append({"mode": mode, "ran": False, "note": p.stderr.strip().splitlines()[-1][:200]})
        else:
            rows.append(json.loads(p.stdout.strip().splitlines()[-1]))
    ref = next((r for r in rows if r["mode"] == "reverse_remat" and r.get("ran")), None)
    print(f"\nbatch {a.batch}, {a.duration:g} s episodes at 1 kHz (float64, {os.cpu_count()} cores)")
    print(
        f"{'mode':20s} {'compile [s]':>11s} {'run [s]':>8s} {'x remat':>8s} {'peak RSS':>9s} {'XLA plan':>9s} {'max rel diff':>12s}"
    )
    for r in rows:
        if not r.get("ran"):
            plan = f"{r['planned_GiB']:8.1f}G" if "planned_GiB" in r else "        -"
            print(
                f"{r['mode']:20s} {r.get('compile_s', float('nan')):11.1f} {'-':>8s} {'-':>8s} {'-':>9s} {plan} {'':>12s} {r.get('note', '')}"
            )
            continue
        ratio = r["run_s"] / ref["run_s"] if ref else float("nan")
        diff = float("nan")
        if ref:
            diff = max(abs(x - y) for x, y in zip(r["grad"], ref["grad"], strict=True)) / max(
                map(abs, ref["grad"])
            )
        print(
            f"{r['mode']:20s} {r['compile_s']:11.1f} {r['run_s']:8.1f} {ratio:8.2f} {r['peak_rss_GiB']:8.2f}G"
            f" {r['planned_GiB']:8.2f}G {diff:12.2e}"
        )
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(
        json.dumps({"batch": a.batch, "duration_s": a.duration, "rows": rows}, indent=2) + "\n"
    )
    print(f"results: {a.out}")


if __name__ == "__main__":
    main()
