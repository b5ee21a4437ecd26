"""Benchmark: episodes per second of a study of the paper scenario (20 s episodes,
30 Hz vision; the arm at 1 kHz physics) at batch 4096 on both backends, and what a
100,000-episode study costs.

Each configuration runs ``jaxservo.study_runner.run_study`` in its own process
(the host device count is fixed when JAX starts) on 4096 episodes: one chunk of
4096 on 1 CPU device, or two chunks of 2048 at once sharded over 2 host devices.
Compile time is reported apart (the first group of chunks includes it; a second
identical group is timed alone). The alternative a user would otherwise run is
the arm's MuJoCo C loop with the controller in Python (``jaxservo.arm_c``), timed
in the same run on a few episodes.

  python experiments/bench_study.py [--batch 4096] [--backends camera,arm] [--out results/bench_study.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time


def worker(backend: str, batch: int, devices: int) -> dict:
    os.environ["XLA_FLAGS"] = (
        f"--xla_cpu_use_fusion_emitters=false --xla_force_host_platform_device_count={devices}"
    )
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxservo.scenario import RunConfig
    from jaxservo.study import StudyConfig
    from jaxservo.study_runner import run_chunks, setup

    cfg = StudyConfig(
        backend=backend,
        scenario=RunConfig(compare_rules=False),
        episodes_per_condition=2 * batch,
        chunk_size=batch // devices,
    )
    sc, conds = setup(cfg)
    per_group = devices  # chunks per group
    t0 = time.perf_counter()
    res = run_chunks(cfg, sc, conds, list(range(per_group)))
    t1 = time.perf_counter()
    res = run_chunks(cfg, sc, conds, list(range(per_group, 2 * per_group)))
    t2 = time.perf_counter()
    return {
        "backend": backend,
        "batch": batch,
        "devices": devices,
        "first_group_s": t1 - t0,
        "run_s": t2 - t1,
        "compile_s_approx": (t1 - t0) - (t2 - t1),
        "episodes_per_s": batch / (t2 - t1),
        "converged_fraction": float(res["converged"].mean()),
    }


def c_loop(episodes: int) -> dict:
    """The arm's MuJoCo C loop with the vision law in Python (jitted per frame)."""
    os.environ["XLA_FLAGS"] = "--xla_cpu_use_fusion_emitters=false"
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxservo.arm_c import c_controller, rollout_c
    from jaxservo.scenario import RunConfig, build_scenario

    cfg = RunConfig(compare_rules=False)
    sc = build_scenario(cfg)
    from jaxservo.arm import load_mj_model

    m = load_mj_model(timestep=cfg.physics_dt)
    ctrl = c_controller(sc.arm, sc.target, cfg.settings())
    frames = cfg.frames(sc.arm)
    rollout_c(m, sc.arm, ctrl, sc.episode, jax.random.key(0), frames=3, settings=cfg.settings())  # compile
    t0 = time.perf_counter()
    for i in range(episodes):
        rollout_c(m, sc.arm, ctrl, sc.episode, jax.random.key(i), frames=frames, settings=cfg.settings())
    dt = time.perf_counter() - t0
    return {
        "backend": "arm (MuJoCo C loop, Python control)",
        "episodes": episodes,
        "episodes_per_s": episodes / dt,
    }


def _spawn(*args) -> dict:
    with tempfile.NamedTemporaryFile(suffix=".json") as f:
        subprocess.run([sys.executable, __file__, "--worker", f.name, *map(str, args)], check=True)
        return json.load(open(f.name))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--backends", default="camera,arm")
    ap.add_argument("--devices", default="1,2")
    ap.add_argument("--c-episodes", type=int, default=2)
    ap.add_argument("--out", default="results/bench_study.json")
    ap.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        path, kind, *rest = a.worker
        res = c_loop(int(rest[0])) if kind == "c" else worker(kind, int(rest[0]), int(rest[1]))
        json.dump(res, open(path, "w"))
        return
    rows = []
    for backend in a.backends.split(","):
        for d in (int(x) for x in a.devices.split(",") if x):
            rows.append(_spawn(backend, a.batch, d))
            print(json.dumps(rows[-1]), flush=True)
    if "arm" in a.backends and a.c_episodes > 0:
        rows.append(_spawn("c", a.c_episodes))
        print(json.dumps(rows[-1]), flush=True)
    c_rate = next((r["episodes_per_s"] for r in rows if "MuJoCo C" in r["backend"]), None)
    print(
        f"\n{'backend':40s} {'devices':>7s} {'batch':>6s} {'compile [s]':>11s} {'ep/s':>9s} {'100k eps':>9s} {'x C loop':>8s}"
    )
    for r in rows:
        rate = r["episodes_per_s"]
        ratio = f"{rate / c_rate:8.1f}" if c_rate and r["backend"] == "arm" else f"{'':8s}"
        print(
            f"{r['backend']:40s} {r.get('devices', 1):7d} {r.get('batch', 1):6d} {r.get('compile_s_approx', 0):11.1f}"
            f" {rate:9.2f} {1e5 / rate / 60:7.1f} min {ratio}"
        )
    from jaxservo.io import write_json

    write_json(a.out, {"rows": rows, "machine": os.uname().nodename, "cpus": os.cpu_count()})
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
