"""How good must calibration be? Servo success against each calibration error
alone, and the largest error at which 95 % of the episodes still converge.

One Monte Carlo study (``jaxservo.run_study``, resumable: run again to continue)
per calibration error, each sweeping that error alone on the paper's scenario
(configs/sensitivity.yaml's base: the 2 cm square at 0.30 m, 20 s at 30 Hz, the
paper's interaction matrix and estimated depths, integer pixels), from the same
initial poses per level, on the backend ``--backend`` names:

- ``camera`` (the default): the free-flying camera, the levels ``SWEEPS``;
- ``arm``: the 6-DOF MJX arm with the eye-in-hand camera (physics at 1 kHz,
  the joint PI loop), the levels ``ARM_SWEEPS`` (the hand-eye sweeps reach
  further, to where the arm drops below the target), one level per chunk.

The errors:

- ``focal_error``: relative error of the controller's focal lengths;
- ``lens_k1_error``: error of the controller's ``k1`` (the true camera has the
  lens ``LENS``, a 6 mm-class barrel lens on the FLEA3 sensor);
- ``hand_eye_mm`` / ``hand_eye_deg``: the hand-eye error's translation and
  rotation, in a random direction per pose (on the free camera: the frame in
  which the commanded twist is applied; on the arm: the controller's
  flange-to-camera transform, whose nominal offset is 70 mm).

Success: the exact image ends within ``SUCCESS_PX`` = 3 px of the desired one
(the study's ``final_true_pixel_error_px``). With integer pixels a perfectly
calibrated free camera ends up to 2.45 px away (128 poses): rounding flips near
the goal drive the ill-conditioned 2 cm square along its weak direction, so the
study's ``converged`` (1 px band) holds for 91 % of the poses at zero error and
does not measure calibration (its rate is reported too). The arm at zero error
ends within 0.7 px on every pose (128; its rounded image comes to rest on the
desired pixels, so the twist vanishes); the failing episodes looked at under
focal and hand-eye errors wander a few px about the goal (no divergence). Per
level: the success rate with its 95 % Wilson interval (episodes with no initial
pose, ``start_ok`` false, left out); on the arm also the episodes with no
initial pose (``start_failed``), those in which a joint left its range
(``joint_limit``, and how many of them still succeeded), singular and
left-the-image ones (none of these changes the success definition). Per error:
the largest level up to which every level's rate is at least 95 %
(``tolerated``) and the first level below.

  python experiments/calibration_tolerance.py [--backend camera] [--episodes 128] [--out results/calibration_tolerance]
  python experiments/calibration_tolerance.py --backend arm --out results/calibration_tolerance_arm

Writes ``<out>/<error>/`` (each study's folder, with its resolved config) and
``<out>/calibration_tolerance.json`` (its ``what`` names the backend); prints
the table. ``--errors`` runs a subset.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

import numpy as np
import pandas as pd

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

from jaxservo import config  # noqa: E402
from jaxservo.runtime import configure_jax  # noqa: E402
from jaxservo.scenario import LensConfig  # noqa: E402
from jaxservo.stats import wilson_interval  # noqa: E402
from jaxservo.study import StudyConfig  # noqa: E402
from jaxservo.study_runner import run_study  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
from _bench_env import environment  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
#: The true lens of the lens sweep (the other sweeps use the pinhole).
LENS = LensConfig(k1=-0.3, k2=0.12, p1=0.001, p2=-0.0005)
SWEEPS = {
    "focal_error": (0.0, 0.02, 0.05, 0.1, 0.2, 0.3, 0.4),
    "lens_k1_error": (0.0, 0.05, 0.1, 0.2, 0.5, 1.0),
    "hand_eye_mm": (0.0, 5.0, 10.0, 20.0, 40.0, 80.0),
    "hand_eye_deg": (0.0, 2.0, 5.0, 10.0, 20.0, 40.0),
}
#: The arm's levels: the camera's, with the hand-eye sweeps extended and
#: refined where the arm drops below the target (translation up to 320 mm, 4.5
#: times the nominal 70 mm flange-to-camera offset; rotation 15, 30, 35 deg).
ARM_SWEEPS = {
    **SWEEPS,
    "hand_eye_mm": (0.0, 10.0, 20.0, 40.0, 80.0, 120.0, 160.0, 320.0),
    "hand_eye_deg": (0.0, 2.0, 5.0, 10.0, 15.0, 20.0, 30.0, 35.0, 40.0),
}
LEVELS = {"camera": SWEEPS, "arm": ARM_SWEEPS}
TARGET = 0.95
#: Success: the final exact image within this many px of the desired one.
SUCCESS_PX = 3.0


def study_config(
    base: StudyConfig, error: str, levels, episodes: int, backend: str = "camera"
) -> StudyConfig:
    scenario = dataclasses.replace(base.scenario, lens=LENS) if error == "lens_k1_error" else base.scenario
    # The arm's studies run one level per chunk (no padded chunk, resumable per level).
    arm = {"backend": "arm", "chunk_size": episodes} if backend == "arm" else {}
    return dataclasses.replace(
        base,
        name=f"calibration-{error}",
        scenario=scenario,
        **arm,
        episodes_per_condition=episodes,
        rounding=(True,),
        noise_px=(0.0,),
        interaction=("paper",),
        depth_source=("estimated",),
        **{error: tuple(levels)},
    )


def _quantile_or_none(g: pd.DataFrame, q: float) -> float | None:
    t = g.loc[g["converged"], "settling_time_s"]
    t = t[np.isfinite(t)]
    return float(t.quantile(q)) if len(t) else None


def _fmt_s(t: float | None) -> str:
    return "-" if t is None else f"{t:.2f} s"


def summarize(df: pd.DataFrame, error: str, backend: str = "camera") -> dict:
    rows = []
    for level, all_g in df.groupby(error):
        g = all_g[all_g["start_ok"]]
        ok = g["final_true_pixel_error_px"] <= SUCCESS_PX
        k, n = int(ok.sum()), len(g)
        if not n:  # no initial pose found at this level (as before: not listed)
            continue
        lo, hi = wilson_interval(k, n)
        row = {
            "level": float(level),
            "success": k,
            "episodes": n,
            "rate": k / n,
            "ci95": [float(lo), float(hi)],
            "converged_1px_rate": float(g["converged"].mean()),
            "final_true_px_p95": float(g["final_true_pixel_error_px"].quantile(0.95)),
            # settling into the 1 px band (the study's settling_time_s), over the episodes that settled
            "settling_time_s_median": _quantile_or_none(g, 0.5),
            "settling_time_s_p90": _quantile_or_none(g, 0.9),
        }
        if backend == "arm":
            row.update(
                start_failed=int((~all_g["start_ok"]).sum()),
                joint_limit=int(g["joint_limit"].sum()),
                joint_limit_and_success=int((g["joint_limit"] & ok).sum()),
                singular=int(g["singular"].sum()),
                left_image=int(g["left_image"].sum()),
                final_true_px_max=float(g["final_true_pixel_error_px"].max()),
            )
        rows.append(row)
    rows.sort(key=lambda r: r["level"])
    tolerated, first_below = None, None
    for r in rows:
        if r["rate"] >= TARGET and first_below is None:
            tolerated = r["level"]
        elif r["rate"] < TARGET and first_below is None:
            first_below = r["level"]
    return {"error": error, "levels": rows, "tolerated": tolerated, "first_below": first_below}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=128, help="initial poses per level")
    ap.add_argument("--out", default="results/calibration_tolerance")
    ap.add_argument(
        "--backend",
        choices=tuple(LEVELS),
        default="camera",
        help="camera: the free-flying camera; arm: the MJX arm, eye-in-hand (its own levels, ARM_SWEEPS)",
    )
    ap.add_argument(
        "--errors", default=",".join(SWEEPS), help="comma-separated subset of " + ", ".join(SWEEPS)
    )
    args = ap.parse_args()
    errors = [e.strip() for e in args.errors.split(",") if e.strip()]
    bad = [e for e in errors if e not in SWEEPS]
    if bad:
        ap.error(f"--errors: unknown {bad} (choose from {list(SWEEPS)})")
    configure_jax()
    started = environment()
    base = config.load(StudyConfig, ROOT / "configs" / "sensitivity.yaml")
    out = Path(args.out)
    results = []
    sweeps = LEVELS[args.backend]
    for error in errors:
        cfg = study_config(base, error, sweeps[error], args.episodes, args.backend)
        print(f"{error} [{args.backend}]: {len(sweeps[error])} levels x {args.episodes} episodes", flush=True)
        run_study(cfg, out / error, progress=True)
        res = summarize(pd.read_parquet(out / error / "episodes.parquet"), error, args.backend)
        results.append(res)
        for r in res["levels"]:
            arm = (
                f"; joint limit {r['joint_limit']}, start failed {r['start_failed']}"
                if args.backend == "arm"
                else ""
            )
            print(
                f"  {error} = {r['level']:<6g} success {r['success']:4d} / {r['episodes']:<4d}"
                f" = {100 * r['rate']:5.1f} %  (95 % CI {100 * r['ci95'][0]:.1f}-{100 * r['ci95'][1]:.1f});"
                f" 1 px band {100 * r['converged_1px_rate']:.1f} %; final p95 {r['final_true_px_p95']:.2f} px;"
                f" settling median {_fmt_s(r['settling_time_s_median'])}, p90 {_fmt_s(r['settling_time_s_p90'])}"
                + arm,
                flush=True,
            )
        print(
            f"  tolerated (>= {100 * TARGET:.0f} % success): {res['tolerated']}; first below: {res['first_below']}"
        )
    where = {
        "camera": "camera backend",
        "arm": "arm backend: the MJX arm, eye-in-hand; the hand-eye error is the controller's"
        " flange-to-camera transform's",
    }[args.backend]
    doc = {
        "what": f"servo success against each calibration error alone ({where}, the paper's scenario)",
        "success": f"final_true_pixel_error_px <= {SUCCESS_PX} px",
        "target_rate": TARGET,
        "lens_of_the_lens_sweep": dataclasses.asdict(LENS),
        "episodes_per_level": args.episodes,
        "environment": environment(started),
        "results": results,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "calibration_tolerance.json").write_text(json.dumps(doc, indent=2, default=float) + "\n")
    print(f"wrote {out / 'calibration_tolerance.json'}")


if __name__ == "__main__":
    main()
