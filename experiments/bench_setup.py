"""Benchmark: the arm's setup of a batch of initial poses once compiled (issue
27, goal 4: 1024 poses within 2 s), against the same setup one pose per call.

Two setups, each one jitted program over the whole batch:

- ``episodes_from``: :func:`jaxservo.episodes_from` (one inverse kinematics per
  pose, seeded at the desired configuration) for ``--batch`` offsets and
  rotations around the default scenario's initial pose;
- ``study_draws``: a study's episode draws on the arm
  (:func:`jaxservo.study.draw_episode` vmapped: ``poses.attempts`` candidate
  poses per episode, each with its inverse kinematics, the first in view and
  reached kept), the default :class:`jaxservo.StudyConfig` on the arm.

The alternative a user would write is a loop over the poses calling the same
function jitted for one pose (compiled once): ``--loop`` poses of it are timed
and scaled to the batch. Times are the median of ``--repeats`` calls after the
compile (the compile is reported apart, on the persistent cache in effect).

  python experiments/bench_setup.py [--batch 1024] [--loop 64] [--repeats 5] [--out docs/bench/bench_setup.json]

JSON: ``{"benchmark", "unit": "s", "environment", "batch", "cases": [{"case",
"what", "compile_s", "run_s", "runs_s", "per_pose_us", "ok", "loop_run_s"
(scaled to the batch), "loop_per_pose_us", "speedup"}]}``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
from _bench_env import environment  # noqa: E402


def _median_call(f, args, repeats: int) -> tuple[float, list[float], object]:
    import jax
    import numpy as np

    out, runs = None, []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(f(*args))
        runs.append(time.perf_counter() - t0)
    return float(np.median(runs)), runs, out


def _case(name: str, what: str, one, args, batch: int, loop: int, repeats: int, ok_of) -> dict:
    """``one`` maps one pose's arguments to its result; ``args``: the batch's."""
    import jax

    f = jax.jit(jax.vmap(one))
    t0 = time.perf_counter()
    c = f.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    run_s, runs, out = _median_call(c, args, repeats)
    g = jax.jit(one)
    first = jax.tree.map(lambda x: x[0], args)
    jax.block_until_ready(g(*first))  # compile the one-pose program
    t0 = time.perf_counter()
    for i in range(loop):
        jax.block_until_ready(g(*jax.tree.map(lambda x, i=i: x[i], args)))
    loop_s = (time.perf_counter() - t0) / loop * batch
    return {
        "case": name,
        "what": what,
        "compile_s": compile_s,
        "run_s": run_s,
        "runs_s": runs,
        "per_pose_us": run_s / batch * 1e6,
        "ok": int(ok_of(out).sum()),
        "loop_run_s": loop_s,
        "loop_per_pose_us": loop_s / batch * 1e6,
        "speedup": loop_s / run_s,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument(
        "--loop", type=int, default=64, help="poses timed in the one-pose loop (scaled to --batch)"
    )
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default="results/bench_setup.json")
    args = ap.parse_args()
    env = environment()

    from jaxservo.runtime import configure_jax

    configure_jax("float64")
    import jax
    import jax.numpy as jnp

    from jaxservo.scenario import RunConfig, build_scenario, episodes_from
    from jaxservo.study import StudyConfig, condition_arrays, draw_episode

    n = args.batch
    cfg = RunConfig(compare_rules=False)
    sc = build_scenario(cfg)
    dtype = sc.arm.q_min.dtype
    k1, k2 = jax.random.split(jax.random.key(0))
    offsets = jnp.asarray(cfg.initial_offset, dtype) + 0.01 * jax.random.normal(k1, (n, 3), dtype)
    rot = jnp.deg2rad(
        jnp.asarray(cfg.initial_rotation_deg, dtype) + 2.0 * jax.random.normal(k2, (n, 3), dtype)
    )

    def one_episode(o, r):
        eps, ok = episodes_from(sc, o[None], r[None])
        return jax.tree.map(lambda x: x[0], eps), ok[0]

    scfg = StudyConfig()
    ssc = build_scenario(scfg.scenario)
    conds = condition_arrays(scfg, ssc.arm.q_min.dtype)
    cases = [
        _case(
            "episodes_from",
            f"jaxservo.episodes_from: {n} initial poses, one inverse kinematics each",
            one_episode,
            (offsets, rot),
            n,
            args.loop,
            args.repeats,
            lambda out: out[1],
        ),
        _case(
            "study_draws",
            f"a study's arm draws: {n} episodes, {scfg.poses.attempts} candidate poses each with its inverse kinematics",
            lambda i: draw_episode(scfg, ssc, conds, i, arm=True),
            (jnp.arange(n),),
            n,
            args.loop,
            args.repeats,
            lambda out: out.start_ok,
        ),
    ]
    print(
        f"{'case':15s} {'compile s':>9s} {'run s':>7s} {'us/pose':>8s} {'ok':>6s} {'loop s':>7s} {'x loop':>7s}"
    )
    for c in cases:
        print(
            f"{c['case']:15s} {c['compile_s']:9.2f} {c['run_s']:7.3f} {c['per_pose_us']:8.1f} "
            f"{c['ok']:>6d} {c['loop_run_s']:7.2f} {c['speedup']:7.1f}"
        )
    out = {
        "benchmark": "bench_setup",
        "what": "The arm's setup of a batch of initial poses once compiled, against a loop of one-pose calls",
        "unit": "s",
        "batch": n,
        "environment": environment(started=env),
        "cases": cases,
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    print("wrote", args.out)


if __name__ == "__main__":
    main()
