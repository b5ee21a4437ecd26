"""Benchmark: triplet depth solves per second, jaxservo (jit + vmap) vs
cv2.solveP3P and PoseLib's p3p.

Same problems for all: random in-view poses of the 2 cm square at 0.2-0.7 m,
exact pixels of vertices 1-3. jaxservo: ``jax.jit(jax.vmap(depth_from_triplet))``
(closed-form P3P, 4 candidates, Newton polish), at batch 1, 1e3, 1e5, 1e6, in
float32 and float64; compile time is reported apart, cold (the first call of a
fresh ``jax.jit`` minus a steady call) and warm (the same for a second, fresh
``jax.jit`` of the same function in the same process: a persistent-cache hit,
or with ``--jax-cache none`` a retrace and recompile). Peers, each called once
per problem from Python in the same run:

- OpenCV: ``cv2.solveP3P(SOLVEPNP_P3P)``, bare (pixels and K in, rotation
  vectors out) and with the conversion of its poses to depths
  (``baselines.opencv_p3p``, what a user needs);
- PoseLib (``pip install -e '.[bench]'``): ``poselib.p3p(x, X)``, bare (unit
  bearing vectors computed beforehand, ``CameraPose`` objects out) and with the
  pixels-to-bearings and poses-to-depths conversions
  (``baselines.poselib_p3p``). Without PoseLib the run goes on and records
  ``"poselib": null`` with the reason.

Accuracy: the relative depth error of the candidate nearest the truth, for
each, on the same problems.

  python experiments/bench_depth.py [--out results/bench_depth.json] [--sizes 1,1000,100000,1000000]
      [--peer-problems 20000] [--jax-cache temp|none]

XLA_FLAGS defaults to --xla_cpu_use_fusion_emitters=false (set before JAX
starts); run with XLA_FLAGS=--xla_cpu_use_fusion_emitters=true to measure without it.
``--jax-cache temp`` (default) compiles into a new, empty persistent cache
(a temporary folder, removed at the end), so that cold is a true compile and
warm is a cache hit, what a rerun of the CLI costs.

The JSON written (experiments/speed_table.py renders it for the README):

    {
      "benchmark": "bench_depth", "what": str, "unit": "solves/s",
      "sizes": [int], "dtypes": ["float32", "float64"],
      "peer_problems": int, "jax_cache": "temp" | "none",
      "xla_flags": str | null, "cpu_count": int,
      "environment": {...},          # experiments/_bench_env.environment()
      "peers": {
        "opencv": {"name", "version", "problems",
                   "bare_solves_per_s", "with_depths_solves_per_s"},
        "poselib": {same keys} | null
      },
      "peers_absent": {"poselib": str},  # only for a peer that is null: why
      "jaxservo": [{"batch", "dtype", "compile_s" (= compile.cold_s),
                    "compile": {"cold_s", "warm_s", "warm_is", "run_s", ...},
                    "solve_s", "solves_per_s",
                    "ratio_vs_opencv_bare", "ratio_vs_opencv_with_depths",
                    "ratio_vs_poselib_bare" | null, "ratio_vs_poselib_with_depths" | null}],
      "accuracy": {"float32" | "float64" | "opencv_P3P" | "poselib_p3p":
                   {"problems", "median", "worst", "failures"}}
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
from _bench_env import environment, error_quantiles, jax_cache, jit_and_time  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jaxservo as js  # noqa: E402
from jaxservo import io  # noqa: E402
from jaxservo.baselines import opencv_p3p, poselib_p3p  # noqa: E402

DTYPES = (jnp.float32, jnp.float64)


def problems(n: int, seed: int = 0):
    cam = js.flea3(jnp.float64)
    P, ok = js.sample_face_points(
        jax.random.PRNGKey(seed), int(n * 1.3) + 64, cam, js.square(), depth_range=(0.2, 0.7), max_tilt=1.0
    )
    P = np.asarray(P)[np.asarray(ok)][:n, :3]
    uv = np.asarray(js.project(cam, jnp.asarray(P)))
    return P, uv


def bench_jax(P, uv, sizes, dtype):
    cam = js.flea3(dtype)
    d = js.square(jnp.asarray(0.02, dtype)).distances()
    rows = []
    for n in sizes:
        reps = -(-n // len(uv))
        u = jnp.asarray(np.tile(uv, (reps, 1, 1))[:n], dtype)
        comp, out, t = jit_and_time(jax.vmap(lambda x: js.depth_from_triplet(cam, x, d)), u)
        rows.append(
            {
                "batch": n,
                "dtype": jnp.dtype(dtype).name,
                "compile_s": comp["cold_s"],
                "compile": comp,
                "solve_s": t,
                "solves_per_s": n / t,
            }
        )
        print(
            f"  jaxservo {jnp.dtype(dtype).name:7} batch {n:>8}: {n / t:12,.0f} solves/s"
            f"  (compile cold {comp['cold_s']:.2f} s, warm {comp['warm_s']:.2f} s: {comp['warm_is']})",
            flush=True,
        )
    cands = np.asarray(out.candidates, np.float64)[: len(P)]
    valid = np.asarray(out.candidate_valid)[: len(P)]
    return rows, best_root_error(cands, valid, P[: len(cands), :, 2])


def best_root_error(cands, valid, z):
    err = np.abs(cands / z[:, None, :] - 1).max(axis=-1)
    return np.where(valid, err, np.inf).min(axis=1)


def _nearest(sols, P):
    """Error of the solution nearest the truth, per problem (inf: no solution)."""
    return np.array(
        [np.abs(s / P[i, :, 2] - 1).max(axis=1).min() if len(s) else np.inf for i, s in enumerate(sols)]
    )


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
    row = {
        "name": "cv2.solveP3P (SOLVEPNP_P3P)",
        "version": cv2.__version__,
        "problems": n,
        "bare_solves_per_s": 1 / bare,
        "with_depths_solves_per_s": 1 / full,
    }
    return row, _nearest(sols, P)


def bench_poselib(P, uv, n):
    """PoseLib's p3p on the same problems: (row, errors), or (None, None, reason)
    when PoseLib is not installed."""
    try:
        import poselib
    except ImportError as e:
        return None, None, f"PoseLib not installed ({e}); pip install -e '.[bench]'"
    cam = js.flea3(jnp.float64)
    K = np.asarray(cam.K)
    p_o = np.ascontiguousarray(np.asarray(js.square().vertices())[:3], np.float64)
    uv = np.ascontiguousarray(uv[:n], np.float64)
    # poselib.p3p wants unit bearing vectors (NaN poses otherwise): made apart.
    rays = np.concatenate([uv, np.ones((n, 3, 1))], axis=-1) @ np.linalg.inv(K).T
    rays = np.ascontiguousarray(rays / np.linalg.norm(rays, axis=-1, keepdims=True))
    t0 = time.perf_counter()
    for i in range(n):
        poselib.p3p(rays[i], p_o)
    bare = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    sols = [poselib_p3p(p_o, uv[i], K) for i in range(n)]
    full = (time.perf_counter() - t0) / n
    row = {
        "name": "poselib.p3p",
        "version": getattr(poselib, "__version__", None),
        "problems": n,
        "bare_solves_per_s": 1 / bare,
        "with_depths_solves_per_s": 1 / full,
    }
    return row, _nearest(sols, P), None


def _acc(err):
    return {
        "problems": int(len(err)),
        **error_quantiles(err, ("median", "worst")),
        "failures": int((~np.isfinite(err)).sum()),
    }


def _ratio(rate, peer, key):
    return None if peer is None else rate / peer[key]


def _fmt_ratio(x):
    return f"{'-':>9}" if x is None else f"{x:9.1f}"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="results/bench_depth.json")
    ap.add_argument("--sizes", default="1,1000,100000,1000000")
    ap.add_argument(
        "--peer-problems",
        "--opencv-problems",
        dest="peer_problems",
        type=int,
        default=20000,
        help="problems each peer (OpenCV, PoseLib) solves one call at a time",
    )
    ap.add_argument(
        "--jax-cache",
        choices=["temp", "none"],
        default="temp",
        help="temp: a new, empty persistent compilation cache (warm = cache hit); none: no cache",
    )
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    with jax_cache(args.jax_cache):
        run(args, sizes)


def run(args, sizes):
    env = environment()
    n_peer = args.peer_problems
    P, uv = problems(max(20000, n_peer))
    print(
        f"machine: {env['cpu_model']}, {env['cpu_count']} cores, load {env['load_avg']['start']};"
        f" XLA_FLAGS={env['xla_flags']!r}"
    )
    cv, cv_err = bench_opencv(P, uv, n_peer)
    print(
        f"  cv2.solveP3P per call: {cv['bare_solves_per_s']:,.0f} solves/s bare,"
        f" {cv['with_depths_solves_per_s']:,.0f} with depths",
        flush=True,
    )
    pl, pl_err, pl_absent = bench_poselib(P, uv, n_peer)
    if pl is None:
        print(f"  poselib.p3p: absent ({pl_absent})", flush=True)
    else:
        print(
            f"  poselib.p3p per call: {pl['bare_solves_per_s']:,.0f} solves/s bare,"
            f" {pl['with_depths_solves_per_s']:,.0f} with depths",
            flush=True,
        )
    rows, accs = [], {}
    for dtype in DTYPES:
        r, err = bench_jax(P, uv, sizes, dtype)
        rows += r
        accs[jnp.dtype(dtype).name] = _acc(err[:n_peer])
    accs["opencv_P3P"] = _acc(cv_err)
    if pl is not None:
        accs["poselib_p3p"] = _acc(pl_err)
    print()
    hdr = (
        f"{'dtype':8} {'batch':>9} {'solves/s':>13} {'cold s':>7} {'warm s':>7}"
        f" {'x cv2':>9} {'x cv2+z':>9} {'x poselib':>9} {'x pl+z':>9}"
    )
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        rate = r["solves_per_s"]
        r["ratio_vs_opencv_bare"] = _ratio(rate, cv, "bare_solves_per_s")
        r["ratio_vs_opencv_with_depths"] = _ratio(rate, cv, "with_depths_solves_per_s")
        r["ratio_vs_poselib_bare"] = _ratio(rate, pl, "bare_solves_per_s")
        r["ratio_vs_poselib_with_depths"] = _ratio(rate, pl, "with_depths_solves_per_s")
        print(
            f"{r['dtype']:8} {r['batch']:>9} {rate:13,.0f} {r['compile']['cold_s']:7.2f}"
            f" {r['compile']['warm_s']:7.2f} {_fmt_ratio(r['ratio_vs_opencv_bare'])}"
            f" {_fmt_ratio(r['ratio_vs_opencv_with_depths'])} {_fmt_ratio(r['ratio_vs_poselib_bare'])}"
            f" {_fmt_ratio(r['ratio_vs_poselib_with_depths'])}"
        )
    print("(x peer: jaxservo's rate over the peer's, bare call; +z: with the conversion to depths)")
    print()
    print("accuracy on the same problems (exact pixels; error of the root nearest the truth):")
    for k, a in accs.items():
        med = "-" if a["median"] is None else f"{a['median']:.2e}"
        worst = "-" if a["worst"] is None else f"{a['worst']:.2e}"
        print(f"  {k:12} median {med}  worst {worst}  failures {a['failures']} of {a['problems']}")
    env = environment(started=env)
    print(f"load at the end: {env['load_avg']['end']}")
    out = {
        "benchmark": "bench_depth",
        "what": "Triplet depth solves (P3P, exact pixels of the 2 cm square at 0.2-0.7 m)",
        "unit": "solves/s",
        "sizes": sizes,
        "dtypes": [jnp.dtype(d).name for d in DTYPES],
        "peer_problems": n_peer,
        "jax_cache": args.jax_cache,
        "xla_flags": env["xla_flags"],
        "cpu_count": env["cpu_count"],
        "environment": env,
        "peers": {"opencv": cv, "poselib": pl},
        "jaxservo": rows,
        "accuracy": accs,
    }
    if pl is None:
        out["peers_absent"] = {"poselib": pl_absent}
    io.write_json(args.out, out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
