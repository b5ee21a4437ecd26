"""jaxservo's depth solvers against OpenCV's on the same random square poses.

OpenCV is called once per problem from NumPy, as a user would. The results are
plain dicts; printing and files are the caller's.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxservo.baselines import opencv_face_from_p3p, opencv_ippe_square
from jaxservo.camera import Camera, flea3, project
from jaxservo.compare_config import CompareConfig
from jaxservo.depth import depth_from_face, two_triplet_depths
from jaxservo.geometry import square
from jaxservo.sampling import sample_face_points


def _summary(z_est: np.ndarray, ok: np.ndarray, z_true: np.ndarray, thr: float, seconds: float) -> dict:
    err = np.abs(z_est / z_true - 1).max(axis=1)
    good = ok & np.isfinite(err)
    e = err[good]
    return {
        "median_error": float(np.median(e)) if e.size else None,
        "worst_error": float(e.max()) if e.size else None,
        "wrong_root_rate": float(np.mean(e > thr)) if e.size else None,
        "failure_rate": float(1 - good.mean()),
        "us_per_problem": 1e6 * seconds / len(z_true),
    }


def _time(f, *args):
    jax.block_until_ready(f(*args))  # compile and warm up
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(*args))
    return out, time.perf_counter() - t0


def compare_with_opencv(cfg: CompareConfig, progress: Callable[[str], None] | None = None) -> dict:
    """Depth errors, wrong-root and failure rates of each solver, exact and rounded pixels.

    Triplet solvers use vertices 1-3 and pick among their roots by the
    reprojection of vertex 4 (the same rule for jaxservo and OpenCV); errors of
    triplet solvers are over vertices 1-3, of face solvers over all four.
    """
    dt = jnp.dtype(cfg.dtype)
    cam: Camera = flea3(dt)
    face = square(jnp.asarray(cfg.side, dt))
    p_c, ok = sample_face_points(
        jax.random.PRNGKey(cfg.seed),
        int(cfg.poses * 1.5) + 16,
        cam,
        face,
        depth_range=cfg.depth_range,
        max_tilt=math.radians(cfg.max_tilt_deg),
    )
    p_c = np.asarray(p_c, np.float64)[np.asarray(ok)][: cfg.poses]
    z_true = p_c[..., 2]
    K = np.asarray(flea3(jnp.float64).K)
    p_o = np.asarray(square(cfg.side).vertices(), np.float64)
    f_two = jax.jit(jax.vmap(lambda u: two_triplet_depths(cam, u, face)))
    f_face = jax.jit(jax.vmap(lambda u: depth_from_face(cam, u, face)))
    out = {}
    say = progress or (lambda s: None)
    for mode in ("exact", "rounded"):
        say(
            f"{mode} pixels: jaxservo's solvers on {len(p_c)} poses"
            + (" (compiling them first)" if mode == "exact" else "")
        )
        uv = np.asarray(project(flea3(jnp.float64), jnp.asarray(p_c)))
        if mode == "rounded":
            uv = np.round(uv)
        uv_j = jnp.asarray(uv, dt)
        rows = {}
        two, s = _time(f_two, uv_j)
        z123 = np.asarray(two.z_123, np.float64)
        # valid of the combined result needs both triplets; triplet (1, 2, 3) alone:
        v123 = np.asarray(two.result.candidate_valid[:, :4].any(axis=1))
        rows["jaxservo P3P triplet (1,2,3)"] = _summary(
            z123, v123, z_true[:, :3], cfg.wrong_root_threshold, s
        )
        rows["jaxservo two-triplet (paper)"] = _summary(
            np.asarray(two.result.z, np.float64),
            np.asarray(two.result.valid),
            z_true,
            cfg.wrong_root_threshold,
            s,
        )
        ref, s = _time(f_face, uv_j)
        rows["jaxservo face refine"] = _summary(
            np.asarray(ref.z, np.float64), np.asarray(ref.valid), z_true, cfg.wrong_root_threshold, s
        )
        say(f"{mode} pixels: OpenCV's solvers, one call per pose")
        for flag in ("P3P", "AP3P"):
            t0 = time.perf_counter()
            res = [opencv_face_from_p3p(p_o, uv[i], K, flag) for i in range(len(uv))]
            s = time.perf_counter() - t0
            z = np.stack([r[0] for r in res])[:, :3]
            rows[f"cv2.solveP3P {flag} (1,2,3)"] = _summary(
                z, np.array([r[1] for r in res]), z_true[:, :3], cfg.wrong_root_threshold, s
            )
        t0 = time.perf_counter()
        res = [opencv_ippe_square(cfg.side, uv[i], K) for i in range(len(uv))]
        s = time.perf_counter() - t0
        rows["cv2.solvePnP IPPE_SQUARE"] = _summary(
            np.stack([r[0] for r in res]), np.array([r[1] for r in res]), z_true, cfg.wrong_root_threshold, s
        )
        out[mode] = rows
        say(f"{mode} pixels: {len(uv)} poses done")
    return {"poses": int(len(z_true)), "results": out}


def format_comparison(res: dict) -> str:
    lines = []
    for mode, rows in res["results"].items():
        lines.append(f"{mode} pixels, {res['poses']} poses (relative depth error, worst vertex)")
        hdr = f"{'solver':32} {'median':>10} {'worst':>10} {'wrong root':>10} {'failures':>9} {'us/problem':>11}"
        lines += [hdr, "-" * len(hdr)]
        for name, r in rows.items():
            med = "-" if r["median_error"] is None else f"{r['median_error']:.2e}"
            worst = "-" if r["worst_error"] is None else f"{r['worst_error']:.2e}"
            wr = "-" if r["wrong_root_rate"] is None else f"{100 * r['wrong_root_rate']:.2f}%"
            lines.append(
                f"{name:32} {med:>10} {worst:>10} {wr:>10} {100 * r['failure_rate']:8.2f}% {r['us_per_problem']:11.2f}"
            )
        lines.append("")
    return "\n".join(lines)
