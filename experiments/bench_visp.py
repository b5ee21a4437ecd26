"""Benchmark: jaxservo's free camera against ViSP's own C++ loop, in one run.

The baseline is ViSP 3.5 (``vpServo`` + ``vpSimulatorCamera``, one thread),
``experiments/visp/ibvs_loop.cpp`` built by ``experiments/visp/build.sh``: the
loop of ViSP's ``tutorial-ibvs-4pts.cpp`` on the setting of jaxservo's free
camera with its default settings (:class:`jaxservo.sim_camera.ServoSettings`:
100 Hz, CURRENT, lambda 0.5, saturation at 1 m/s and 90 deg/s, the twist zero
below ``|e|^2 = 1e-10``), the paper's 2 cm square seen by the Flea3 camera,
the image rounded to integer pixels. Two depth sources:

- ``true``: the simulator's depths, in both;
- ``estimated``: ViSP estimates a pose every frame (``vpPose``: LAGRANGE and
  DEMENTHON, the lower residual refined by VIRTUAL_VS, as ViSP's pose tutorial
  does) and takes its depths; jaxservo its depth solver (the paper's two
  triplets, ``depth_method="paper"``).

jaxservo runs ``jit(vmap(rollout))`` of the same episodes (the initial poses of
``experiments/bench_servo.py``), at batch 1024 and 4096, each batch (a) as one
program call (about one core) and (b) in chunks, one per core, at once
(``jaxservo._chunks.map_chunks``, as ``jaxservo run`` and the tuning gradient
do). Both sides report the camera position after ``steps - 1`` motions and the
first frame's twist; with the true depths they run the same arithmetic, so
these agree to round-off (the max deviation is printed and saved). Where ViSP
is not installed (``build.sh`` exits 3) the script says so and exits 0,
writing nothing.

  python experiments/bench_visp.py [--steps 200] [--sizes 1024,4096]
      [--visp-episodes 256] [--out docs/bench/bench_visp.json]

JSON: steps, settings, visp {source: {iterations_per_s, seconds, iterations}},
jaxservo rows {source, batch, chunks, compile_s, run_s, steps_per_s,
ratio_vs_visp}, agreement {source: {max_position_m, max_twist}}, environment.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

from _bench_env import environment, time_chunks  # noqa: E402
from bench_servo import CAM, FACE, SETTINGS, episodes  # noqa: E402

from jaxservo import io  # noqa: E402
from jaxservo._chunks import cores  # noqa: E402
from jaxservo.ibvs import source_index  # noqa: E402
from jaxservo.sim_camera import rollout  # noqa: E402

HERE = Path(__file__).resolve().parent
#: jaxservo's depth source -> the C++ program's mode.
VISP_MODE = {"true": "true", "estimated": "pose"}
#: The desired camera pose of bench_servo's episodes: the face 0.35 m ahead.
T_W_CS = np.array([0.0, 0.0, -0.35])


def build_visp(work: Path) -> tuple[Path | None, str]:
    """The C++ loop built into ``work``; ``(None, reason)`` where it cannot be."""
    exe = work / "ibvs_loop"
    r = subprocess.run(
        ["bash", str(HERE / "visp" / "build.sh"), str(exe)], capture_output=True, text=True, check=False
    )
    if r.returncode != 0:
        return None, (r.stderr.strip() or f"build.sh exited {r.returncode}").splitlines()[-1]
    return exe, ""


def run_visp(exe: Path, source: str, ep, n: int, steps: int) -> dict:
    """ViSP's loop on the first ``n`` episodes: rate, final positions, first twists."""
    R, t = np.asarray(ep.R_w_c)[:n], np.asarray(ep.t_w_c)[:n]
    num = lambda xs: " ".join(f"{float(x):.17g}" for x in xs)  # noqa: E731
    lines = [num([*np.eye(3).ravel(), *T_W_CS]), str(n)]
    lines += [num([*R[i].ravel(), *t[i]]) for i in range(n)]
    argv = [str(exe), VISP_MODE[source], str(steps), *num([CAM.fx, CAM.fy, CAM.cx, CAM.cy, FACE.a]).split()]
    r = subprocess.run(argv, input="\n".join(lines) + "\n", capture_output=True, text=True, check=True)
    head, *rows = r.stdout.strip().splitlines()
    _, seconds, _, iterations = head.split()
    a = np.array([[float(x) for x in row.split()] for row in rows])
    return {
        "seconds": float(seconds),
        "iterations": int(iterations),
        "iterations_per_s": int(iterations) / float(seconds),
        "t_last": a[:, :3],
        "v_first": a[:, 3:9],
    }


def jax_rows(ep, source: str, sizes, steps: int, declared: bool, repeats: int = 3):
    """jaxservo's rate at each batch size, as one call and in chunks over the cores,
    with the batch's depth source declared (``VisionSettings.depth_sources``: the
    solver runs only for ``estimated``) or not (the solver runs every frame);
    and the final positions and first twists of the largest batch."""
    vision = SETTINGS.vision._replace(depth_sources=(source,) if declared else None)
    settings = SETTINGS._replace(vision=vision)
    ep = ep._replace(depth_source=np.full(np.shape(ep.depth_source), source_index(source), np.int32))
    one = lambda e, k: rollout(CAM, FACE, e, k, steps=steps, settings=settings)  # noqa: E731
    f = jax.jit(
        lambda b: (lambda r: (r.history.t_w_c[:, -1], r.history.v_c[:, 0]))(
            jax.vmap(one)(b[0], jax.random.wrap_key_data(b[1]))
        )
    )
    rows, last = [], None
    for n in sizes:
        sub = jax.tree.map(lambda x, n=n: np.asarray(x)[:n], ep)
        key_data = np.asarray(jax.random.key_data(jax.random.split(jax.random.key(0), n)))
        for chunks in sorted({1, cores()}):
            compile_s, run_s, out = time_chunks(f, (sub, key_data), chunks, repeats)
            rows.append(
                {
                    "source": source,
                    "depth_sources": list(vision.depth_sources or ()) or None,
                    "batch": n,
                    "chunks": min(chunks, n),
                    "compile_s": compile_s,
                    "run_s": run_s,
                    "steps_per_s": n * steps / run_s,
                }
            )
            print(
                f"  jaxservo {source:9s} {'declared' if declared else 'any':8s} batch {n:5d} chunks {chunks}: {n * steps / run_s:12,.0f} camera-steps/s"
                f"  (compile {compile_s:.1f} s)",
                flush=True,
            )
            last = out
    return rows, last


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--sizes", default="1024,4096")
    ap.add_argument("--visp-episodes", type=int, default=256)
    ap.add_argument("--out", default="results/bench_visp.json")
    args = ap.parse_args(argv)
    env = environment()
    with tempfile.TemporaryDirectory() as work:
        exe, reason = build_visp(Path(work))
        if exe is None:
            print(f"bench_visp: skipped: {reason}")
            return 0
        sizes = [int(s) for s in args.sizes.split(",")]
        ep = episodes(max(sizes))
        nv = min(args.visp_episodes, max(sizes))
        visp, rows, agreement = {}, [], {}
        for source in ("true", "estimated"):
            v = run_visp(exe, source, ep, nv, args.steps)
            print(
                f"ViSP 3.5 loop, {source} depths: {v['iterations_per_s']:,.0f} iterations/s"
                f" ({nv} episodes x {args.steps} steps, one thread)",
                flush=True,
            )
            r, (t_last, v_first) = jax_rows(ep, source, sizes, args.steps, declared=True)
            if source == "true":  # the same batch paying for the solver it does not use
                r += jax_rows(ep, source, sizes[-1:], args.steps, declared=False)[0]
            for row in r:
                row["ratio_vs_visp"] = row["steps_per_s"] / v["iterations_per_s"]
            rows += r
            agreement[source] = {
                "episodes": nv,
                "max_position_m": float(np.max(np.abs(np.asarray(t_last)[:nv] - v["t_last"]))),
                "max_twist": float(np.max(np.abs(np.asarray(v_first)[:nv] - v["v_first"]))),
            }
            visp[source] = {k: v[k] for k in ("iterations_per_s", "seconds", "iterations")}
    print(
        f"\n{'depths':10s} {'solver':>12s} {'batch':>6s} {'chunks':>6s} {'camera-steps/s':>15s} {'x ViSP':>7s}"
    )
    for row in rows:
        solver = "if used" if row["depth_sources"] else "every frame"
        print(
            f"{row['source']:10s} {solver:>12s} {row['batch']:6d} {row['chunks']:6d} {row['steps_per_s']:15,.0f}"
            f" {row['ratio_vs_visp']:7.2f}"
        )
    # With the true depths both loops run the same arithmetic; with estimated
    # depths the estimators differ (vpPose's planar pose against the paper's
    # triplets, from integer pixels of a 2 cm square): not expected to agree.
    for source, a in agreement.items():
        print(
            f"{source} depths, first {a['episodes']} episodes: max |t_w_c - ViSP's| {a['max_position_m']:.2e} m,"
            f" max |v_c(0) - ViSP's| {a['max_twist']:.2e}"
        )
    io.write_json(
        args.out,
        {
            "benchmark": "bench_visp",
            "steps": args.steps,
            "settings": {k: v for k, v in SETTINGS.vision._asdict().items() if k != "controller"},
            "visp": visp,
            "jaxservo": rows,
            "agreement": agreement,
            "environment": environment(started=env),
        },
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
