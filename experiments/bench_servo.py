"""Benchmark: camera-steps per second of the IBVS loop with the depth solver in it.

jaxservo: ``jit(vmap(rollout))`` of the free-flying camera with the default
``ServoSettings`` (30 Hz; the paper's two-triplet depth estimate every step,
``depth_from_face(method="paper")``, from rounded pixels; ``L_hat`` of the
current features and estimated depths; the thresholded pseudo-inverse;
saturation at 0.25 m/s and 30 deg/s; no stopping threshold, so every episode
does the same work) at batch 1, 64, 1024, 4096, and the same with
``pinv_method="normal"``. Compile times cold (an empty persistent cache) and
warm (a cache hit) apart. Baseline: the same loop per episode in NumPy +
OpenCV, as users of ViSP's or Corke's toolboxes write it (project, round,
``cv2.solvePnP(IPPE_SQUARE)`` for the depths, ``np.linalg.pinv``, saturation,
SE(3) exponential), in the same run; the final positions of both are compared.

  python experiments/bench_servo.py [--steps 200] [--sizes 1,64,1024,4096]
      [--out results/bench_servo.json] [--jax-cache temp|none]

JSON: steps, settings, numpy_steps_per_s, jaxservo (rows: method, batch,
compile_s (= compile.cold_s), compile {cold_s, warm_s, ...}, run_s,
steps_per_s, ratio_vs_numpy), final_position_deviation_m, environment.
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

jax.config.update("jax_enable_x64", True)

from _bench_env import compile_times, environment, jax_cache, time_chunks  # noqa: E402

import jaxservo as js  # noqa: E402
from jaxservo import io  # noqa: E402
from jaxservo._chunks import cores  # noqa: E402
from jaxservo.baselines import opencv_ippe_square  # noqa: E402
from jaxservo.ibvs import form_index, source_index  # noqa: E402
from jaxservo.sim_camera import Episode, ServoSettings, rollout  # noqa: E402

CAM = js.flea3()
FACE = js.square(0.02)
#: The defaults (threshold 0: never stop early, so the work per step is fixed).
SETTINGS = ServoSettings()


def episodes(n: int, seed: int = 0, rounding: bool = True) -> Episode:
    rng = np.random.default_rng(seed)
    p_o = np.asarray(FACE.vertices())
    t_w_cs = np.array([0.0, 0.0, -0.35])
    p_cs = p_o - t_w_cs[None, :]
    uv_star = np.asarray(js.project(CAM, jnp.asarray(p_cs)))
    w = rng.normal(size=(n, 3)) * np.array([0.1, 0.1, 0.5])
    R = np.stack([cv2.Rodrigues(x)[0] for x in w])
    t = t_w_cs[None, :] + rng.normal(size=(n, 3)) * np.array([0.03, 0.03, 0.05])
    f = lambda x: jnp.asarray(np.broadcast_to(x, (n,) + np.shape(x)))  # noqa: E731
    return Episode(
        R_w_c=jnp.asarray(R),
        t_w_c=jnp.asarray(t),
        R_w_o=f(np.eye(3)),
        t_w_o=f(np.zeros(3)),
        uv_star=f(uv_star),
        z_star=f(p_cs[:, 2]),
        interaction=f(form_index("current")),
        depth_source=f(source_index("estimated")),
        gain=js.Gain(f(0.5), f(0.5), f(0.0)),
        noise_px=f(0.0),
        rounding=f(rounding),
        z_const=f(0.35),
    )


def numpy_episode(ep: dict, i: int, steps: int, K: np.ndarray, p_o: np.ndarray):
    """The same loop in NumPy + OpenCV, one episode (inputs already NumPy arrays)."""
    R, t = ep["R_w_c"][i], ep["t_w_c"][i]
    xs = (ep["uv_star"][i] - K[:2, 2]) / np.diag(K)[:2]
    z_star = ep["z_star"][i]
    limits = np.array([SETTINGS.vision.v_max] * 3 + [SETTINGS.vision.w_max] * 3)
    for _ in range(steps - 1):  # the last recorded pose is before the last motion
        p_c = (p_o - t) @ R
        uv = p_c[:, :2] / p_c[:, 2:3] * np.diag(K)[:2] + K[:2, 2]
        uv = np.round(uv) if ep["rounding"][i] else uv
        z, ok = opencv_ippe_square(0.02, uv, K)
        z = z if ok else z_star
        xy = (uv - K[:2, 2]) / np.diag(K)[:2]
        L = np.zeros((8, 6))
        for k in range(4):
            x, y, iz = xy[k, 0], xy[k, 1], 1.0 / z[k]
            L[2 * k] = [-iz, 0, x * iz, x * y, -(1 + x * x), y]
            L[2 * k + 1] = [0, -iz, y * iz, 1 + y * y, -x * y, -x]
        v = -0.5 * np.linalg.pinv(L, rcond=SETTINGS.vision.rcond) @ (xy - xs).ravel()
        v = v / max(1.0, np.max(np.abs(v) / limits))
        dR, _ = cv2.Rodrigues(v[3:] * SETTINGS.dt)
        th = np.linalg.norm(v[3:] * SETTINGS.dt)
        a = v[3:] * SETTINGS.dt
        Kw = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        V = (
            np.eye(3)
            if th < 1e-9
            else np.eye(3) + (1 - np.cos(th)) / th**2 * Kw + (th - np.sin(th)) / th**3 * Kw @ Kw
        )
        t = t + R @ (V @ (v[:3] * SETTINGS.dt))
        R = R @ dR
    return t


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--sizes", default="1,64,1024,4096")
    ap.add_argument("--numpy-episodes", type=int, default=10)
    ap.add_argument("--out", default="results/bench_servo.json")
    ap.add_argument("--exact-pixels", action="store_true", help="no rounding (checks that both loops agree)")
    ap.add_argument("--jax-cache", choices=["temp", "none"], default="temp")
    args = ap.parse_args()
    with jax_cache(args.jax_cache):
        run(args)


def run(args):
    env = environment()
    sizes = [int(s) for s in args.sizes.split(",")]
    ep = episodes(max(sizes), rounding=not args.exact_pixels)
    n_np = args.numpy_episodes
    ep_np = {k: np.asarray(v) for k, v in ep._asdict().items() if k != "gain"}
    K, p_o = np.asarray(CAM.K), np.asarray(FACE.vertices())
    t0 = time.perf_counter()
    t_np = [numpy_episode(ep_np, i, args.steps, K, p_o) for i in range(n_np)]
    np_rate = n_np * args.steps / (time.perf_counter() - t0)
    print(
        f"NumPy + OpenCV loop: {np_rate:,.0f} camera-steps/s ({n_np} episodes x {args.steps} steps)",
        flush=True,
    )
    rows, t_jax = [], None
    for method in ("svd", "normal"):
        settings = SETTINGS._replace(vision=SETTINGS.vision._replace(pinv_method=method))
        label = "default" if method == SETTINGS.vision.pinv_method else f"pinv_method={method}"
        for n in sizes:
            sub = jax.tree_util.tree_map(lambda x, n=n: x[:n], ep)
            keys = jax.random.split(jax.random.PRNGKey(0), n)

            def make(settings=settings):
                return jax.jit(
                    jax.vmap(lambda e, k: rollout(CAM, FACE, e, k, steps=args.steps, settings=settings))
                )

            comp = compile_times(make, sub, keys, repeats=2)
            rate = n * args.steps / comp["run_s"]
            rows.append(
                {
                    "method": label,
                    "batch": n,
                    "compile_s": comp["cold_s"],
                    "compile": comp,
                    "run_s": comp["run_s"],
                    "steps_per_s": rate,
                    "ratio_vs_numpy": rate / np_rate,
                }
            )
            print(
                f"  jaxservo {label:18s} batch {n:>5}: {rate:12,.0f} camera-steps/s  x{rate / np_rate:6.1f}"
                f"  (compile cold {comp['cold_s']:.1f} s, warm {comp['warm_s']:.1f} s)",
                flush=True,
            )
            if method == SETTINGS.vision.pinv_method and n >= n_np and t_jax is None:
                out = make()(sub, keys)
                t_jax = np.asarray(out.history.t_w_c[:n_np, -1])
    # The default at the large batches in chunks, one per core, at once (as
    # jaxservo run and the tuning gradient run their batches): one program,
    # compiled for the chunk.
    k = cores()
    for n in [s for s in sizes if s >= 1024] if k > 1 else []:
        sub = jax.tree_util.tree_map(lambda x, n=n: np.asarray(x)[:n], ep)
        keys = np.asarray(jax.random.split(jax.random.PRNGKey(0), n))
        one = lambda e, kk: rollout(CAM, FACE, e, kk, steps=args.steps, settings=SETTINGS)  # noqa: E731
        f = jax.jit(lambda b, one=one: jax.vmap(one)(*b))
        compile_s, run_s, _ = time_chunks(f, (sub, keys), k)
        rate = n * args.steps / run_s
        label = f"default, {k} chunks at once"
        rows.append(
            {
                "method": label,
                "batch": n,
                "chunks": k,
                "compile_s": compile_s,
                "run_s": run_s,
                "steps_per_s": rate,
                "ratio_vs_numpy": rate / np_rate,
            }
        )
        print(
            f"  jaxservo {label:18s} batch {n:>5}: {rate:12,.0f} camera-steps/s  x{rate / np_rate:6.1f}",
            flush=True,
        )
    # Same trajectories: the final camera positions of the NumPy episodes agree.
    dev = float(np.max(np.abs(t_jax - np.asarray(t_np))))
    print(
        f"max |t_w_c(jax) - t_w_c(numpy)| after {args.steps} steps: {dev:.2e} m (last step recorded before its motion)"
    )
    io.write_json(
        args.out,
        {
            "benchmark": "bench_servo",
            "steps": args.steps,
            "settings": {k: v for k, v in SETTINGS.vision._asdict().items() if k != "controller"},
            "numpy_steps_per_s": np_rate,
            "numpy_episodes": n_np,
            "jaxservo": rows,
            "final_position_deviation_m": dev,
            "environment": environment(started=env),
        },
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
