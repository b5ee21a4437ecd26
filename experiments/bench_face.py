"""Benchmark: four-vertex face depth solves per second, jaxservo (jit + vmap) vs
OpenCV's ``cv2.solvePnP(SOLVEPNP_IPPE_SQUARE)``, and the accuracy of each.

Same problems for all: random in-view poses of the 2 cm square at 0.2-0.7 m
(max tilt 1 rad), pixels of vertices 1-4 rounded to integers, as a camera
delivers them. jaxservo: ``jax.jit(jax.vmap(depth_from_face))`` with
``method="refine"`` (the default: the two-triplet start, then the six-distance
least squares) and ``method="paper"`` (the paper's two-triplet procedure), at
batch 1, 1e3, 2e4, in float64; compile time is reported apart, cold (the first
call of a fresh ``jax.jit`` minus a steady call) and warm (the same for a
second, fresh ``jax.jit`` in the same process: a persistent-cache hit, or with
``--jax-cache none`` a retrace and recompile). Peer, called once per problem
from Python in the same run: ``baselines.opencv_ippe_square`` (the call, and
the conversion of its pose to the four depths). It is timed before and after
the jaxservo rows; its faster pass is the one ratios are taken against.

Accuracy, on the same problems (the batch 2e4 results): the relative depth
error ``|z / z_true - 1|`` of every vertex of every valid face (median, p99,
worst) and the number of valid faces, for each method and for OpenCV.

  python experiments/bench_face.py [--out results/bench_face.json] [--sizes 1,1000,20000]
      [--peer-problems 20000] [--jax-cache temp|none] [--dtypes float64]

XLA_FLAGS defaults to --xla_cpu_use_fusion_emitters=false (set before JAX
starts), as in the other benchmarks.

The JSON written (experiments/speed_table.py renders it; the generic schema
plus the optional fields it documents for bench_face):

    {
      "benchmark": "bench_face", "what": str, "unit": "faces/s",
      "sizes": [int], "dtypes": [str], "methods": ["refine", "paper"],
      "peer_problems": int, "jax_cache": "temp" | "none",
      "xla_flags": str | null, "cpu_count": int,
      "environment": {...},          # experiments/_bench_env.environment()
      "peers": {"ippe": {"name", "version", "problems", "rate",
                         "rate_before", "rate_after"}},
      "jaxservo": [{"method", "batch", "dtype", "rate", "solve_s",
                    "compile_s" (= compile.cold_s), "compile": {...},
                    "ratios": {"ippe": number}}],
      "accuracy_what": str,
      "accuracy": {"refine float64" | "paper float64" | "opencv_ippe_square":
                   {"problems", "valid", "median", "p99", "worst"}}
    }

Ratios are jaxservo's rate over the peer's (> 1: jaxservo is faster).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import cv2  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _bench_env import environment, error_quantiles, jax_cache, jit_and_time, time_chunks  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jaxservo as js  # noqa: E402
from jaxservo import io  # noqa: E402
from jaxservo._chunks import cores  # noqa: E402
from jaxservo.baselines import opencv_ippe_square  # noqa: E402

SIDE = 0.02
METHODS = ("refine", "paper")


def problems(n: int, seed: int = 0):
    """Camera-frame vertices (n, 4, 3) and their rounded pixels (n, 4, 2)."""
    cam = js.flea3(jnp.float64)
    P, ok = js.sample_face_points(
        jax.random.PRNGKey(seed),
        int(n * 1.3) + 64,
        cam,
        js.square(SIDE),
        depth_range=(0.2, 0.7),
        max_tilt=1.0,
    )
    P = np.asarray(P)[np.asarray(ok)][:n]
    uv = np.round(np.asarray(js.project(cam, jnp.asarray(P))))
    return P, uv


def accuracy(z, valid, P) -> dict:
    """Relative depth errors of every vertex of the valid faces."""
    z, valid = np.asarray(z, np.float64), np.asarray(valid, bool)
    err = np.abs(z / P[..., 2] - 1)[valid].ravel()
    return {"problems": int(len(valid)), "valid": int(valid.sum()), **error_quantiles(err)}


def bench_jax(P, uv, sizes, method, dtype):
    cam = js.flea3(dtype)
    face = js.square(jnp.asarray(SIDE, dtype))
    rows, out = [], None
    for n in sizes:
        reps = -(-n // len(uv))
        u = jnp.asarray(np.tile(uv, (reps, 1, 1))[:n], dtype)
        solve = jax.vmap(lambda x, method=method: js.depth_from_face(cam, x, face, method=method))
        comp, res, t = jit_and_time(solve, u)
        if n >= len(uv):
            out = res
        rows.append(
            {
                "method": method,
                "batch": n,
                "dtype": jnp.dtype(dtype).name,
                "rate": n / t,
                "solve_s": t,
                "compile_s": comp["cold_s"],
                "compile": comp,
            }
        )
        print(
            f"  jaxservo {method:6} {jnp.dtype(dtype).name:7} batch {n:>6}: {n / t:12,.0f} faces/s"
            f"  (compile cold {comp['cold_s']:.2f} s, warm {comp['warm_s']:.2f} s: {comp['warm_is']})",
            flush=True,
        )
    # The largest batch in chunks, one per core, at once (jaxservo._chunks):
    # one program, compiled for the chunk.
    k = cores()
    if k > 1 and sizes[-1] >= k:
        n = sizes[-1]
        u = np.asarray(np.tile(uv, (-(-n // len(uv)), 1, 1))[:n], dtype)
        one = lambda x, method=method: js.depth_from_face(cam, x, face, method=method)  # noqa: E731
        compile_s, t, _ = time_chunks(jax.jit(jax.vmap(one)), u, k, repeats=5)
        label = f"{method}, {k} chunks at once"
        rows.append(
            {
                "method": label,
                "batch": n,
                "dtype": jnp.dtype(dtype).name,
                "rate": n / t,
                "solve_s": t,
                "compile_s": compile_s,
            }
        )
        print(
            f"  jaxservo {label} {jnp.dtype(dtype).name:7} batch {n:>6}: {n / t:12,.0f} faces/s", flush=True
        )
    acc = None
    if out is not None:
        acc = accuracy(np.asarray(out.z)[: len(P)], np.asarray(out.valid)[: len(P)], P)
    return rows, acc


def bench_opencv(P, uv, n):
    """Rate of ``opencv_ippe_square`` per call on the first ``n`` problems, and its
    accuracy on them."""
    K = np.asarray(js.flea3(jnp.float64).K)
    uv = np.ascontiguousarray(uv[:n], np.float64)
    t0 = time.perf_counter()
    sols = [opencv_ippe_square(SIDE, uv[i], K) for i in range(n)]
    t = time.perf_counter() - t0
    z = np.stack([s[0] for s in sols])
    ok = np.array([s[1] for s in sols])
    return n / t, accuracy(z, ok, P[:n])


def _fmt(x, spec):
    return "-" if x is None else format(x, spec)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="results/bench_face.json")
    ap.add_argument("--sizes", default="1,1000,20000")
    ap.add_argument("--dtypes", default="float64", help="comma-separated: float64, float32")
    ap.add_argument(
        "--peer-problems", type=int, default=20000, help="problems OpenCV solves one call at a time"
    )
    ap.add_argument(
        "--jax-cache",
        choices=["temp", "none"],
        default="temp",
        help="temp: a new, empty persistent compilation cache (warm = cache hit); none: no cache",
    )
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    dtypes = [jnp.dtype(d) for d in args.dtypes.split(",")]
    with jax_cache(args.jax_cache):
        run(args, sizes, dtypes)


def run(args, sizes, dtypes):
    env = environment()
    n_peer = args.peer_problems
    P, uv = problems(max(max(sizes), n_peer))
    print(
        f"machine: {env['cpu_model']}, {env['cpu_count']} cores, load {env['load_avg']['start']};"
        f" XLA_FLAGS={env['xla_flags']!r}"
    )
    rate_before, cv_acc = bench_opencv(P, uv, n_peer)
    print(f"  cv2.solvePnP(IPPE_SQUARE) per call: {rate_before:,.0f} faces/s", flush=True)
    rows, accs = [], {}
    for dtype in dtypes:
        for method in METHODS:
            r, acc = bench_jax(P[: max(sizes)], uv[: max(sizes)], sizes, method, dtype)
            rows += r
            if acc is not None:
                accs[f"{method} {dtype.name}"] = acc
    rate_after, _ = bench_opencv(P, uv, n_peer)
    print(f"  cv2.solvePnP(IPPE_SQUARE) per call, again: {rate_after:,.0f} faces/s", flush=True)
    accs["opencv_ippe_square"] = cv_acc
    peer_rate = max(rate_before, rate_after)
    for r in rows:
        r["ratios"] = {"ippe": r["rate"] / peer_rate}
    print()
    hdr = f"{'method':7} {'dtype':8} {'batch':>7} {'faces/s':>12} {'cold s':>7} {'warm s':>7} {'x IPPE':>8}"
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(
            f"{r['method']:7} {r['dtype']:8} {r['batch']:>7} {r['rate']:12,.0f} {r['compile_s']:7.2f}"
            f" {r.get('compile', {}).get('warm_s', float('nan')):7.2f} {r['ratios']['ippe']:8.2f}"
        )
    print(f"{'opencv':7} {'float64':8} {'1/call':>7} {peer_rate:12,.0f}")
    print("(x IPPE: jaxservo's rate over cv2.solvePnP(IPPE_SQUARE)'s, called per face from Python)")
    print()
    what = "relative depth error |z / z_true - 1| of every vertex of the valid faces (rounded pixels)"
    print(f"accuracy on the same problems: {what}")
    for k, a in accs.items():
        print(
            f"  {k:20} median {_fmt(a['median'], '.3e')}  p99 {_fmt(a['p99'], '.3e')}"
            f"  worst {_fmt(a['worst'], '.3e')}  valid {a['valid']} of {a['problems']}"
        )
    env = environment(started=env)
    print(f"load at the end: {env['load_avg']['end']}")
    out = {
        "benchmark": "bench_face",
        "what": "Face depth solves (4 vertices, rounded pixels of the 2 cm square at 0.2-0.7 m)",
        "unit": "faces/s",
        "sizes": sizes,
        "dtypes": [d.name for d in dtypes],
        "methods": list(METHODS),
        "peer_problems": n_peer,
        "jax_cache": args.jax_cache,
        "xla_flags": env["xla_flags"],
        "cpu_count": env["cpu_count"],
        "environment": env,
        "peers": {
            "ippe": {
                "name": "cv2.solvePnP IPPE_SQUARE",
                "version": cv2.__version__,
                "problems": n_peer,
                "rate": peer_rate,
                "rate_before": rate_before,
                "rate_after": rate_after,
            }
        },
        "jaxservo": rows,
        "accuracy_what": what,
        "accuracy": accs,
    }
    io.write_json(args.out, out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
