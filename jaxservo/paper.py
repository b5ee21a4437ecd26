"""Reproduction of the paper's depth tables (Tables I-VIII).

Tables I-VI: three camera-frame triplets, depths from integer and from real
pixels. Tables VII-VIII: the two-triplet procedure on a 2 cm square, here as a
Monte Carlo over random poses at the paper's three depth ranges. The functions
return plain dicts of numbers; printing and files are the caller's (cli, io).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxservo.camera import in_view, project, quantize
from jaxservo.depth import depth_from_face, depth_from_triplet, two_triplet_depths
from jaxservo.geometry import Rectangle, triplet_distances
from jaxservo.paper_config import PAPER_DEPTH_RANGES as PAPER_DEPTH_RANGES  # re-exported: its old home
from jaxservo.paper_config import DepthTablesConfig
from jaxservo.sampling import sample_face_points
from jaxservo.stats import error_summary

#: Tables I-III (= IV-VI): camera-frame points (x, y, z) [m].
TABLE_POINTS = {
    "I": ((0.8, 0.4, 0.1), (-0.3, -0.5, 0.2), (0.5, -0.2, 0.4)),
    "II": ((0.3, 0.08, 0.8), (0.4, -0.1, 0.7), (-0.2, 0.3, 0.6)),
    "III": ((0.03, 0.04, 0.5), (0.04, -0.1, 0.6), (0.0, 0.0, 0.3)),
}
#: The paper's estimated depths from integer pixels (Tables I-III) [m].
PAPER_INTEGER_DEPTHS = {
    "I": (0.0999, 0.2004, 0.3993),
    "II": (0.8018, 0.7063, 0.5887),
    "III": (0.5002, 0.6003, 0.3003),
}
#: Table VIII: relative difference of the two estimates of vertices 1 and 2 [%].
PAPER_TABLE_VIII_PERCENT = {"vertex_1": (0.52, 0.64, 1.22), "vertex_2": (0.35, 0.40, 1.02)}


def rounding_prediction(depth: float, focal_px: float, side: float) -> float:
    """docs/model.md section 3: rms relative depth error from rounding alone, ``0.41 Z / (f L)``."""
    return 0.41 * depth / (focal_px * side)


def tables_one_to_six(cfg: DepthTablesConfig) -> dict:
    """Tables I-VI with the configured camera: every real root, the root nearest
    the truth, and where the paper's Newton from ``newton_start`` lands."""
    cam = cfg.camera()
    dt = jnp.dtype(cfg.dtype)
    out = {}
    for name, pts in TABLE_POINTS.items():
        P = jnp.asarray(pts, dt)
        d = triplet_distances(P, (0, 1, 2))
        uv_real = project(cam, P)
        rows = {}
        for mode, uv in (("integer", quantize(uv_real)), ("real", uv_real)):
            r = depth_from_triplet(cam, uv, d)
            cands = np.asarray(r.candidates)[np.asarray(r.candidate_valid)]
            truth = np.asarray(P[:, 2], np.float64)
            nearest = cands[np.argmin(np.abs(cands / truth - 1).max(axis=1))] if len(cands) else None
            naive = depth_from_triplet(cam, uv, d, method="newton", z0=jnp.full(3, cfg.newton_start, dt))
            rows[mode] = {
                "pixels": np.asarray(uv),
                "n_roots": len(cands),
                "roots": cands,
                "estimate": nearest,
                "error": None if nearest is None else np.abs(nearest / truth - 1),
                "newton_from_start": {
                    "z": np.asarray(naive.z),
                    "converged_positive": bool(naive.valid),
                    "iterations": int(naive.iterations),
                },
            }
        paper = np.asarray(PAPER_INTEGER_DEPTHS[name])
        out[name] = {
            "points": np.asarray(pts),
            "in_image": np.asarray(in_view(cam, P)),
            "paper_integer_estimate": paper,
            "paper_integer_error": np.abs(paper / np.asarray(pts)[:, 2] - 1),
            **rows,
        }
    return out


def _mc_solver(cfg: DepthTablesConfig):
    cam = cfg.camera()
    dt = jnp.dtype(cfg.dtype)
    face = Rectangle(jnp.asarray(cfg.side, dt), jnp.asarray(cfg.side, dt))
    tilt = math.radians(cfg.max_tilt_deg)

    def one_chunk(key, lo, hi):
        k_pose, k_noise = jax.random.split(key)
        p_c, ok = sample_face_points(k_pose, cfg.chunk, cam, face, depth_range=(lo, hi), max_tilt=tilt)
        uv = jax.vmap(lambda p: project(cam, p))(p_c)
        if cfg.noise_px > 0:
            uv = uv + cfg.noise_px * jax.random.normal(k_noise, uv.shape, uv.dtype)
        if cfg.rounding:
            uv = jnp.round(uv)
        two = jax.vmap(lambda u: two_triplet_depths(cam, u, face))(uv)
        ref = jax.vmap(lambda u: depth_from_face(cam, u, face))(uv)
        return p_c[..., 2], ok, two, ref

    return jax.jit(one_chunk)


def tables_seven_eight(cfg: DepthTablesConfig, progress: Callable[[str], None] | None = None) -> dict:
    """The Tables VII-VIII procedure as a Monte Carlo over square poses."""
    solve = _mc_solver(cfg)
    key = jax.random.PRNGKey(cfg.seed)
    results = []
    for e, (lo, hi) in enumerate(cfg.depth_ranges):
        acc = {k: [] for k in ("z", "ok", "z_two", "v_two", "rel_diff", "z_ref", "v_ref")}
        n_chunks = -(-cfg.poses_per_range // cfg.chunk)
        t0 = time.perf_counter()
        for c in range(n_chunks):
            z, ok, two, ref = solve(jax.random.fold_in(jax.random.fold_in(key, e), c), lo, hi)
            for k, v in (
                ("z", z),
                ("ok", ok),
                ("z_two", two.result.z),
                ("v_two", two.result.valid),
                ("rel_diff", two.relative_difference),
                ("z_ref", ref.z),
                ("v_ref", ref.valid),
            ):
                acc[k].append(np.asarray(v))
            if progress:
                done = min((c + 1) * cfg.chunk, cfg.poses_per_range)
                rate = done / (time.perf_counter() - t0)
                progress(
                    f"range {e + 1}/{len(cfg.depth_ranges)} [{lo}, {hi}] m: {done}/{cfg.poses_per_range} poses, {rate:,.0f}/s"
                )
        a = {k: np.concatenate(v)[: cfg.poses_per_range] for k, v in acc.items()}
        ok = a["ok"]
        z = a["z"][ok]
        two_ok = a["v_two"][ok]
        ref_ok = a["v_ref"][ok]
        err_two = (a["z_two"][ok] / z - 1)[two_ok]
        err_ref = (a["z_ref"][ok] / z - 1)[ref_ok]
        rel = a["rel_diff"][ok][two_ok]
        pred = rounding_prediction(0.5 * (lo + hi), cfg.focal_px, cfg.side) if cfg.rounding else 0.0
        results.append(
            {
                "depth_range": [lo, hi],
                "poses": int(cfg.poses_per_range),
                "in_view": int(ok.sum()),
                "paper_two_triplet": {
                    "valid_rate": float(two_ok.mean()),
                    "depth_error": error_summary(err_two),
                },
                "refine": {"valid_rate": float(ref_ok.mean()), "depth_error": error_summary(err_ref)},
                "triplet_difference": {
                    "vertex_1": error_summary(rel[:, 0]),
                    "vertex_2": error_summary(rel[:, 1]),
                    "fraction_above_paper_max": float(np.mean(rel.max(axis=1) > 0.0122)),
                },
                "rounding_prediction_rms": pred,
            }
        )
    return {"experiments": results, "paper_table_viii_percent": PAPER_TABLE_VIII_PERCENT}


def run_depth_tables(cfg: DepthTablesConfig, progress: Callable[[str], None] | None = None) -> dict:
    """Tables I-VI and the Tables VII-VIII Monte Carlo."""
    if progress:
        progress("Tables I-VI: compiling the triplet solvers and solving")
    return {"tables_1_6": tables_one_to_six(cfg), "tables_7_8": tables_seven_eight(cfg, progress)}


def format_depth_tables(res: dict) -> str:
    """Human-readable tables of :func:`run_depth_tables`."""
    lines = ["Tables I-VI (depth from three points; error is relative)", ""]
    hdr = f"{'table':5} {'pt':>2} {'true z':>7} | {'paper int':>9} {'err':>7} | {'ours int':>9} {'err':>8} | {'ours real':>10} {'err':>8} | {'roots':>5} | Newton z0 -> z (real px)"
    lines.append(hdr)
    lines.append("-" * len(hdr))
    for name, t in res["tables_1_6"].items():
        for i in range(3):
            zi = t["integer"]["estimate"]
            zr = t["real"]["estimate"]
            nz = t["real"]["newton_from_start"]["z"][i]
            lines.append(
                f"{name:5} {i + 1:>2} {t['points'][i][2]:7.4f} | {t['paper_integer_estimate'][i]:9.4f} "
                f"{100 * t['paper_integer_error'][i]:6.3f}% | "
                f"{zi[i]:9.5f} {100 * t['integer']['error'][i]:7.4f}% | {zr[i]:10.7f} {t['real']['error'][i]:8.1e} | "
                f"{t['real']['n_roots']:>5} | {nz:+.4f}"
                + ("" if t["real"]["newton_from_start"]["converged_positive"] else " (not a valid root)")
            )
    lines += ["", "Tables VII-VIII as a Monte Carlo (relative errors, %)", ""]
    hdr = f"{'range [m]':13} {'n':>6} | {'two-triplet rms':>15} {'p99':>6} {'max':>6} | {'refine rms':>10} {'p99':>6} {'max':>6} | {'predicted rms':>13} | {'diff v1 med':>11} {'p99':>6} {'max':>6} | {'>1.22%':>6}"
    lines.append(hdr)
    lines.append("-" * len(hdr))
    for ex in res["tables_7_8"]["experiments"]:
        a, b = ex["paper_two_triplet"]["depth_error"], ex["refine"]["depth_error"]
        d1 = ex["triplet_difference"]["vertex_1"]
        lo, hi = ex["depth_range"]
        lines.append(
            f"[{lo:.2f}, {hi:.2f}]  {ex['in_view']:>6} | {100 * a['rms']:15.3f} {100 * a['p99']:6.3f} {100 * a['max']:6.3f} | "
            f"{100 * b['rms']:10.3f} {100 * b['p99']:6.3f} {100 * b['max']:6.3f} | {100 * ex['rounding_prediction_rms']:13.3f} | "
            f"{100 * d1['median']:11.3f} {100 * d1['p99']:6.3f} {100 * d1['max']:6.3f} | "
            f"{100 * ex['triplet_difference']['fraction_above_paper_max']:5.1f}%"
        )
    pv = res["tables_7_8"]["paper_table_viii_percent"]
    lines.append(f"paper Table VIII, vertex 1: {pv['vertex_1']} %, vertex 2: {pv['vertex_2']} % (max 1.22 %)")
    return "\n".join(lines)
