"""Benchmark: triplet depth solves per second, jaxservo (jit + vmap) vs cv2.solveP3P.

Same problems for both: random in-view poses of the 2 cm square at 0.2-0.7 m,
exact pixels of vertices 1-3. jaxservo: ``jax.jit(jax.vmap(depth_from_triplet))``
(closed-form P3P, 4 candidates, Newton polish), at batch 1, 1e3, 1e5, 1e6, in
float32 and float64; compile time is reported apart. OpenCV: ``cv2.solveP3P``
called once per problem from Python, bare and with the conversion of its poses
to depths (what a user needs). Accuracy: the error of the candidate nearest the
truth, for both, on the same problems.

  python experiments/bench_depth.py [--out results/bench_depth.json] [--sizes 1,1000,100000,1000000]

XLA_FLAGS defaults to --xla_cpu_use_fusion_emitters=false (set before JAX
starts); run with XLA_FLAGS=--xla_cpu_use_fusion_emitters=true to measure without it.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import cv2  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jaxservo as js  # noqa: E402
from jaxservo import io  # noqa: E402
from jaxservo.baselines import opencv_p3p  # noqa: E402


def problems(n: int, seed: int = 0):
    cam = js.flea3(jnp.float64)
    P, ok = js.sample_face_points(
        jax.random.PRNGKey(seed), int(n * 1.3) + 64, cam, js.square(), depth_range=(0.2, 0.7), max_tilt=1.0
    )
    P = np.asarray(P)[np.asarray(ok)][:n, :3]
    uv = np.asarray(js.project(cam, jnp.asarray(P)))
    return P, uv


def time_call(f, *args, min_seconds=1.0):
    reps, t = 0, 0.0
    while t < min_seconds:
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        t += time.perf_counter() - t0
        reps += 1
    return t / reps


def bench_jax(P, uv, sizes, dtype):
    cam = js.flea3(dtype)
    d = js.square(jnp.asarray(0.02, dtype)).distances()
    rows = []
    for n in sizes:
        f = jax.jit(jax.vmap(lambda u: js.depth_from_triplet(cam, u, d)))
        reps = -(-n // len(uv))
        u = jnp.asarray(np.tile(uv, (reps, 1, 1))[:n], dtype)
        t0 = time.perf_counter()
        out = jax.block_until_ready(f(u))
        first = time.perf_counter() - t0
        t = time_call(f, u)
        rows.append(
            {
                "batch": n,
                "dtype": jnp.dtype(dtype).name,
                "compile_s": first - t,
                "solve_s": t,
                "solves_per_s": n / t,
            }
        )
        print(
            f"  jaxservo {jnp.dtype(dtype).name:7} batch {n:>8}: {n / t:12,.0f} solves/s  (compile {first - t:.2f} s)",
            flush=True,
        )
    cands = np.asarray(out.candidates, np.float64)[: len(P)]
    valid = np.asarray(out.candidate_valid)[: len(P)]
    return rows, best_root_error(cands, valid, P[: len(cands), :, 2])


def best_root_error(cands, valid, z):
    err = np.abs(cands / z[:, None, :] - 1).max(axis=-1)
    return np.where(valid, err, np.inf).min(axis=1)


def bench_opencv(P, uv, n):
    cam = js.flea3(jnp.float64)
    K = np.asarray(cam.K)
    p_o = np.asarray(js.square().vertices())[:3]
    uv = np.ascontiguousarray(uv[:n], np.float64)
    t0 = time.perf_counter()
    for i in range(n):
        cv2.solveP3P(p_o, uv[i], K, None, flags=cv2.SOLVEPNP_P3P)
    bare = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    sols = [opencv_p3p(p_o, uv[i], K, "P3P") for i in range(n)]
    full = (time.perf_counter() - t0) / n
    err = np.array(
        [np.abs(s / P[i, :, 2] - 1).max(axis=1).min() if len(s) else np.inf for i, s in enumerate(sols)]
    )
    return {"problems": n, "bare_solves_per_s": 1 / bare, "with_depths_solves_per_s": 1 / full}, err


def _acc(err):
    fin = err[np.isfinite(err)]
    return {
        "median": float(np.median(fin)),
        "worst": float(fin.max()),
        "failures": int((~np.isfinite(err)).sum()),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="results/bench_depth.json")
    ap.add_argument("--sizes", default="1,1000,100000,1000000")
    ap.add_argument("--opencv-problems", type=int, default=20000)
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    P, uv = problems(max(20000, args.opencv_problems))
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; XLA_FLAGS={os.environ.get('XLA_FLAGS')!r}"
    )
    cv, cv_err = bench_opencv(P, uv, args.opencv_problems)
    print(
        f"  cv2.solveP3P per call: {cv['bare_solves_per_s']:,.0f} solves/s bare, {cv['with_depths_solves_per_s']:,.0f} with depths"
    )
    rows, accs = [], {}
    for dtype in (jnp.float32, jnp.float64):
        r, err = bench_jax(P, uv, sizes, dtype)
        rows += r
        accs[jnp.dtype(dtype).name] = _acc(err[: args.opencv_problems])
    accs["opencv_P3P"] = _acc(cv_err)
    print()
    hdr = (
        f"{'dtype':8} {'batch':>9} {'solves/s':>13} {'compile s':>10} {'x cv2 bare':>11} {'x cv2+depths':>13}"
    )
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        r["ratio_vs_opencv_bare"] = r["solves_per_s"] / cv["bare_solves_per_s"]
        r["ratio_vs_opencv_with_depths"] = r["solves_per_s"] / cv["with_depths_solves_per_s"]
        print(
            f"{r['dtype']:8} {r['batch']:>9} {r['solves_per_s']:13,.0f} {r['compile_s']:10.2f} "
            f"{r['ratio_vs_opencv_bare']:11.1f} {r['ratio_vs_opencv_with_depths']:13.1f}"
        )
    print()
    print("accuracy on the same problems (exact pixels; error of the root nearest the truth):")
    for k, a in accs.items():
        print(f"  {k:12} median {a['median']:.2e}  worst {a['worst']:.2e}  failures {a['failures']}")
    io.write_json(
        args.out,
        {
            "xla_flags": os.environ.get("XLA_FLAGS"),
            "cpu_count": os.cpu_count(),
            "opencv": cv,
            "jaxservo": rows,
            "accuracy": accs,
        },
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
