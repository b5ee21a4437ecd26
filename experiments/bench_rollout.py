"""Benchmark: env-steps per second of the arm's closed loop (paper scenario, Fig. 5).

jaxservo: ``jit(vmap(sim_arm.rollout))`` at batch 1, 64, 1024, 4096, with and
without ``XLA_FLAGS=--xla_cpu_use_fusion_emitters=false`` (each in its own
process, since the flag is read when XLA starts); compile time and memory
(peak RSS of the process, XLA's temporary buffers) reported apart. One env-step
is one physics step (1 ms) of one arm, vision at 30 Hz included.

In the same run:
- the same model and controller on MuJoCo C from a Python loop
  (``arm_c.rollout_c``: mj_step1, the PI law in NumPy, mj_step2; vision once a
  frame through jaxservo's compiled vision step);
- MuJoCo C's bare physics step of the same model (``mujoco.rollout``, 2
  threads, zero control, no controller): the ceiling.

  python experiments/bench_rollout.py [--sizes 1,64,1024,4096] [--frames 30]
      [--frames-noflag 1] [--dtype float64] [--out results/bench_rollout.json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np

FLAG = "--xla_cpu_use_fusion_emitters=false"


def _jax(flag: bool, dtype: str):
    os.environ["XLA_FLAGS"] = FLAG if flag else ""
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")
    return jax


def _scenario(jax, n: int, seed: int = 0):
    import jax.numpy as jnp

    from jaxservo.scenario import RunConfig, build_scenario, episodes_from

    cfg = RunConfig(compare_rules=False)
    sc = build_scenario(cfg)
    k1, k2, k3 = jax.random.split(jax.random.key(seed), 3)
    dtype = sc.arm.q_min.dtype
    offsets = jnp.asarray(cfg.initial_offset, dtype) + 0.01 * jax.random.normal(k1, (n, 3), dtype)
    rot = jnp.deg2rad(
        jnp.asarray(cfg.initial_rotation_deg, dtype) + 2.0 * jax.random.normal(k2, (n, 3), dtype)
    )
    eps, ok = jax.jit(episodes_from)(sc, offsets, rot)  # one program (eagerly: one per operation)
    eps = eps._replace(noise_px=jnp.where(jnp.arange(n) % 2 == 0, 0.0, 0.5).astype(dtype))
    return cfg, sc, eps, ok, jax.random.split(k3, n)


def worker(args) -> dict:
    """One MJX measurement, in this process."""
    jax = _jax(args.flag == "on", args.dtype)
    from jaxservo.sim_arm import rollout

    cfg, sc, eps, ok, keys = _scenario(jax, args.batch)
    settings = cfg.settings()
    n = settings.steps_per_frame(sc.arm.dt)
    sys.path.insert(0, os.path.dirname(__file__))
    from _bench_env import jax_cache

    def make():
        return jax.jit(
            jax.vmap(lambda e, k: rollout(sc.arm, sc.target, e, k, frames=args.frames, settings=settings))
        )

    # Cold: an empty persistent cache; warm: a new jit of the same function (a hit).
    # Everything that compiles runs inside, before the cache is removed.
    with jax_cache("temp"):
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t0 = time.perf_counter()
        compiled = make().lower(eps, keys).compile()
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        make().lower(eps, keys).compile()
        warm_s = time.perf_counter() - t0
        mem = compiled.memory_analysis()
        jax.block_until_ready(compiled(eps, keys))
        runs = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            out = jax.block_until_ready(compiled(eps, keys))
            runs.append(time.perf_counter() - t0)
        run = min(runs)
        steps = args.batch * args.frames * n
        finite = bool(np.isfinite(np.asarray(out.history.q)).all())
        # The same batch in chunks, one per core, at once (jaxservo._chunks):
        # the program compiled once for the chunk's shape.
        from _bench_env import time_chunks

        from jaxservo._chunks import cores

        k = cores()
        chunked = None
        if k > 1 and args.batch >= k:
            one = lambda e, kk: rollout(sc.arm, sc.target, e, kk, frames=args.frames, settings=settings)  # noqa: E731
            f = jax.jit(lambda b: jax.vmap(one)(*b))
            c_compile_s, c_run, c_out = time_chunks(f, (eps, keys), k, args.repeats)
            chunked = {
                "chunks": k,
                "compile_s": c_compile_s,
                "run_s": c_run,
                "env_steps_per_s": steps / c_run,
                "max_q_deviation": float(
                    np.max(np.abs(np.asarray(c_out.history.q) - np.asarray(out.history.q)))
                ),
            }
    return {
        "backend": "mjx",
        "flag": args.flag,
        "batch": args.batch,
        "dtype": args.dtype,
        "frames": args.frames,
        "physics_steps": steps,
        "compile_s": compile_s,
        "compile": {
            "cold_s": compile_s,
            "warm_s": warm_s,
            "warm_is": "persistent-cache hit (trace + lower + load)",
        },
        "run_s": run,
        "env_steps_per_s": steps / run,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "rss_before_compile_mb": rss0 / 1024,
        "xla_temp_mb": mem.temp_size_in_bytes / 2**20 if mem is not None else None,
        "episodes_ok": int(ok.sum()),
        "finite": finite,
        "in_chunks": chunked,
    }


def c_python_loop(args) -> dict:
    """The same controller on MuJoCo C from a Python loop (sequential episodes)."""
    jax = _jax(True, "float64")
    from jaxservo import arm_c
    from jaxservo.arm import load_mj_model

    cfg, sc, eps, _, keys = _scenario(jax, args.c_episodes)
    settings = cfg.settings()
    m = load_mj_model()
    ctrl = arm_c.c_controller(sc.arm, sc.target, settings)
    ep = lambda i: jax.tree.map(lambda x: x[i], eps)
    arm_c.rollout_c(m, sc.arm, ctrl, ep(0), keys[0], frames=args.frames, settings=settings)  # compile
    n = settings.steps_per_frame(m.opt.timestep)
    t0 = time.perf_counter()
    for i in range(args.c_episodes):
        arm_c.rollout_c(m, sc.arm, ctrl, ep(i), keys[i], frames=args.frames, settings=settings)
    run = time.perf_counter() - t0
    steps = args.c_episodes * args.frames * n
    return {
        "backend": "c_python_loop",
        "episodes": args.c_episodes,
        "run_s": run,
        "env_steps_per_s": steps / run,
    }


def c_bare(sizes, steps: int) -> list[dict]:
    """MuJoCo C's bare step (mujoco.rollout, 2 threads, zero control)."""
    import mujoco
    from mujoco import rollout

    from jaxservo.arm import HOME_Q, load_mj_model

    m = load_mj_model()
    d = mujoco.MjData(m)
    d.qpos[:] = HOME_Q
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    s0 = np.zeros(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, s0, spec)
    rows = []
    with rollout.Rollout(nthread=2) as r:
        datas = [mujoco.MjData(m) for _ in range(2)]
        for b in sizes:
            state0 = np.tile(s0, (b, 1))
            ctrl = np.zeros((b, steps, m.nu))
            r.rollout([m] * b, datas, state0, ctrl)
            step = lambda b=b, s0=state0, u=ctrl: r.rollout([m] * b, datas, s0, u)
            best = min(_timed(step) for _ in range(3))
            rows.append(
                {"backend": "c_bare", "batch": b, "steps": steps, "env_steps_per_s": b * steps / best}
            )
    return rows


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _spawn(args, **kw) -> dict:
    cmd = [sys.executable, __file__, "--worker"]
    for k, v in kw.items():
        cmd += [f"--{k.replace('_', '-')}"] + ([] if v is True else [str(v)])
    cmd += ["--dtype", args.dtype, "--repeats", str(args.repeats)]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise RuntimeError(f"worker {kw} failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="1,64,1024,4096")
    ap.add_argument("--frames", type=int, default=30, help="camera frames per MJX episode (33 steps each)")
    ap.add_argument("--frames-noflag", type=int, default=1, help="frames without the XLA flag (slow)")
    ap.add_argument("--dtype", default="float64", choices=["float32", "float64"])
    ap.add_argument("--c-episodes", type=int, default=4)
    ap.add_argument("--bare-steps", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", default="results/bench_rollout.json")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--c-loop", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--flag", default="on", help=argparse.SUPPRESS)
    ap.add_argument("--batch", type=int, default=1, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(c_python_loop(args) if args.c_loop else worker(args)))
        return
    sys.path.insert(0, os.path.dirname(__file__))
    from _bench_env import environment

    env = environment()
    sizes = [int(s) for s in args.sizes.split(",")]
    cpu = _spawn(args, c_loop=True, frames=args.frames, c_episodes=args.c_episodes)
    print(f"MuJoCo C + Python-loop controller: {cpu['env_steps_per_s']:,.0f} env-steps/s", flush=True)
    bare = {r["batch"]: r for r in c_bare(sizes, args.bare_steps)}
    for b, r in bare.items():
        print(f"MuJoCo C bare step, batch {b}: {r['env_steps_per_s']:,.0f} env-steps/s", flush=True)
    rows = []
    for b in sizes:
        on = _spawn(args, flag="on", batch=b, frames=args.frames)
        off = _spawn(args, flag="off", batch=b, frames=args.frames_noflag)
        row = {
            "batch": b,
            "mjx": on,
            "mjx_no_flag": off,
            "c_bare_env_steps_per_s": bare[b]["env_steps_per_s"],
            "ratio_vs_c_bare": on["env_steps_per_s"] / bare[b]["env_steps_per_s"],
            "ratio_vs_c_python_loop": on["env_steps_per_s"] / cpu["env_steps_per_s"],
            "flag_speedup": on["env_steps_per_s"] / off["env_steps_per_s"],
        }
        if on.get("in_chunks"):
            ch = on["in_chunks"]
            row["mjx_chunks"] = {
                **ch,
                "ratio_vs_c_bare": ch["env_steps_per_s"] / bare[b]["env_steps_per_s"],
                "ratio_vs_c_python_loop": ch["env_steps_per_s"] / cpu["env_steps_per_s"],
            }
            print(
                f"batch {b}: MJX in {ch['chunks']} chunks at once {ch['env_steps_per_s']:,.0f}/s,"
                f" {row['mjx_chunks']['ratio_vs_c_bare']:.2f}x bare C (max |q - one call's| {ch['max_q_deviation']:.1e})",
                flush=True,
            )
        rows.append(row)
        print(
            f"batch {b}: MJX {on['env_steps_per_s']:,.0f}/s (no flag {off['env_steps_per_s']:,.0f}/s),"
            f" {row['ratio_vs_c_bare']:.2f}x bare C, {row['ratio_vs_c_python_loop']:.1f}x C Python loop",
            flush=True,
        )
    head = (
        f"{'batch':>6s} {'MJX steps/s':>12s} {'no flag':>10s} {'compile s':>9s} {'RSS MB':>7s} {'temp MB':>8s}"
        f" {'bare C':>10s} {'/bare C':>8s} {'/C loop':>8s}"
    )
    print(f"\nclosed loop ({args.dtype}); C Python loop {cpu['env_steps_per_s']:,.0f} env-steps/s\n" + head)
    for r in rows:
        on = r["mjx"]
        print(
            f"{r['batch']:6d} {on['env_steps_per_s']:12,.0f} {r['mjx_no_flag']['env_steps_per_s']:10,.0f}"
            f" {on['compile_s']:9.1f} {on['peak_rss_mb']:7.0f} {on['xla_temp_mb'] or 0:8.1f}"
            f" {r['c_bare_env_steps_per_s']:10,.0f} {r['ratio_vs_c_bare']:8.2f} {r['ratio_vs_c_python_loop']:8.1f}"
        )
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
    from jaxservo import io

    io.write_json(
        args.out,
        {
            "benchmark": "bench_rollout",
            "args": vars(args),
            "c_python_loop": cpu,
            "c_bare": list(bare.values()),
            "rows": rows,
            "environment": environment(started=env),
        },
    )
    print(f"results: {args.out}")


if __name__ == "__main__":
    main()
