"""Benchmark of the image pipeline (issue 7), side by side in one run:

1. rendering: jaxservo's Renderer (own GL context) against ``mujoco.Renderer``
   (the class a user would reach for) on the same scene and camera: time per
   image and whether the images are identical; and the cost of supersampling;
2. vertex detection on the same rendered images (the square at the paper's
   three depth ranges): jaxservo's edge-line detector against OpenCV's
   ``cornerSubPix`` started from the contour's polygon, and against the
   polygon's integer corners: error to the projected truth and time per image.

Prints a table and writes JSON (default ``docs/figures/vision/bench_vision.json``).

  python experiments/bench_vision.py [--poses 60] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

# Entry point: both renderers use EGL here; mujoco.Renderer reads MUJOCO_GL at import.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import cv2  # noqa: E402
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import jaxservo as js  # noqa: E402
from jaxservo import detect, render  # noqa: E402
from jaxservo.arm import load_mj_model, make_arm  # noqa: E402
from jaxservo.scenario import RunConfig, build_scenario  # noqa: E402
from jaxservo.vision import VisionDepthConfig, target_poses  # noqa: E402


def _time(fn, repeat):
    fn()
    t0 = time.perf_counter()
    for _ in range(repeat):
        out = fn()
    return (time.perf_counter() - t0) / repeat, out


def bench_render(m, q, repeat=20):
    rows = {}
    with render.Renderer(m) as r:
        t, ours = _time(lambda: r.render(q), repeat)
        rows["jaxservo Renderer"] = {"ms_per_image": 1e3 * t}
    mr = mujoco.Renderer(m, 1024, 1280)
    d = mujoco.MjData(m)
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    opt = mujoco.MjvOption()
    opt.sitegroup[:] = 0

    def theirs():
        mr.update_scene(d, camera="eye", scene_option=opt)
        return mr.render()

    t, ref = _time(theirs, repeat)
    mr.close()
    rows["mujoco.Renderer"] = {"ms_per_image": 1e3 * t}
    diff = np.abs(ours.astype(int) - ref.astype(int))
    rows["jaxservo Renderer"]["max_grey_difference_to_mujoco_Renderer"] = int(diff.max())
    for s in (2, 3):
        with render.Renderer(m, supersample=s) as r:
            t, _ = _time(lambda r=r: r.render(q), max(3, repeat // s**2))
        rows[f"jaxservo Renderer, supersample {s}"] = {"ms_per_image": 1e3 * t}
    return rows


def _corner_subpix(image, start):
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    return cv2.cornerSubPix(grey, start.astype(np.float32).reshape(-1, 1, 2), (5, 5), (-1, -1), crit).reshape(
        -1, 2
    )


def _polygon(image, centre):
    """The contour polygon (4, 2) of the candidate quadrilateral nearest ``centre``
    (the same candidates as detect_square's; the baseline is given the right one)."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    cands, _ = detect.quad_candidates(grey, detect.DetectorConfig())
    return min(cands, key=lambda c: float(np.sum((c.mean(axis=0) - centre) ** 2))) if cands else None


def bench_detection(m, arm, poses, supersample):
    cfg = VisionDepthConfig(poses_per_range=poses)
    p_o = np.asarray(js.square(0.02).vertices())
    R_w_o, t_w_o = np.asarray(arm.R_w_o[0]), np.asarray(arm.t_w_o[0])
    errs = {
        "jaxservo detect_square": [],
        "cv2.cornerSubPix from the contour": [],
        "contour polygon (integer)": [],
    }
    times = {k: 0.0 for k in errs}
    fails = 0
    with render.Renderer(m, supersample=supersample) as r:
        for e, rng in enumerate(cfg.depth_ranges):
            R_c_o, t_c_o = target_poses(cfg, arm, jax.random.PRNGKey(100 + e), rng)
            for R, t in zip(R_c_o, t_c_o, strict=True):
                R_w_c = R_w_o @ R.T
                image = r.render_at(R_w_c, t_w_o - R_w_c @ t)
                uv = np.asarray(js.project(arm.camera, jnp.asarray(p_o @ R.T + t)))
                t0 = time.perf_counter()
                det = detect.detect_square(image)
                t1 = time.perf_counter()
                poly = _polygon(image, uv.mean(axis=0))
                t2 = time.perf_counter()
                if not det.ok or poly is None:
                    fails += 1
                    continue
                sub = _corner_subpix(image, poly)
                t3 = time.perf_counter()
                times["jaxservo detect_square"] += t1 - t0
                times["contour polygon (integer)"] += t2 - t1
                times["cv2.cornerSubPix from the contour"] += (t2 - t1) + (t3 - t2)
                # label the baselines' corners like the truth (nearest cyclic labelling)
                errs["jaxservo detect_square"].append(det.uv - uv)
                for name, pts in (
                    ("cv2.cornerSubPix from the contour", sub),
                    ("contour polygon (integer)", poly),
                ):
                    cyc = pts if detect.signed_area(pts) < 0 else pts[::-1]
                    errs[name].append(detect.label_by_reference(cyc, uv) - uv)
    n = len(errs["jaxservo detect_square"])
    rows = {}
    for name, e in errs.items():
        e = np.asarray(e)
        v = np.linalg.norm(e, axis=-1)
        rows[name] = {
            "images": n,
            "rms_per_coordinate_px": float(np.sqrt(np.mean(e**2))),
            "bias_px": e.reshape(-1, 2).mean(axis=0).tolist(),
            "p99_vertex_px": float(np.quantile(v, 0.99)),
            "max_vertex_px": float(v.max()),
            "ms_per_image": 1e3 * times[name] / n,
        }
    rows["failures"] = fails
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--poses", type=int, default=60, help="poses per depth range")
    ap.add_argument("--out", default="docs/figures/vision/bench_vision.json")
    args = ap.parse_args()
    m = load_mj_model()
    arm = make_arm(m)
    q = np.asarray(build_scenario(RunConfig()).episode.q0)
    res = {
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()},
        "render": bench_render(m, q),
        "detection": {f"supersample {s}": bench_detection(m, arm, args.poses, s) for s in (1, 2)},
    }
    print("Rendering the eye camera (1280 x 1024)")
    print(f"{'renderer':40} {'ms/image':>9}")
    for name, row in res["render"].items():
        print(f"{name:40} {row['ms_per_image']:9.1f}")
    print(
        "jaxservo's image against mujoco.Renderer's: largest grey-level difference"
        f" {res['render']['jaxservo Renderer']['max_grey_difference_to_mujoco_Renderer']}"
    )
    for s, rows in res["detection"].items():
        print(f"\nVertex detection, {s} ({rows['failures']} images failed any method)")
        print(f"{'method':38} {'n':>4} {'rms/coord':>9} {'p99':>6} {'max':>6} {'ms/image':>9}")
        for name, row in rows.items():
            if name == "failures":
                continue
            print(
                f"{name:38} {row['images']:4d} {row['rms_per_coordinate_px']:9.4f} {row['p99_vertex_px']:6.3f}"
                f" {row['max_vertex_px']:6.3f} {row['ms_per_image']:9.2f}"
            )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
