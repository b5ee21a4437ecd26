"""How good must calibration be? Servo success against each calibration error
alone, and the largest error at which 95 % of the episodes still converge.

One Monte Carlo study (``jaxservo.run_study``, resumable: run again to continue)
per calibration error, each sweeping that error alone on the paper's scenario
(configs/sensitivity.yaml's base: the 2 cm square at 0.30 m, 30 Hz, the paper's
interaction matrix and estimated depths, integer pixels), on the free-flying
camera backend, from the same initial poses per level:

- ``focal_error``: relative error of the controller's focal lengths;
- ``lens_k1_error``: error of the controller's ``k1`` (the true camera has the
  lens ``LENS``, a 6 mm-class barrel lens on the FLEA3 sensor);
- ``hand_eye_mm`` / ``hand_eye_deg``: the hand-eye error's translation and
  rotation, in a random direction per pose (on the free camera: the frame in
  which the commanded twist is applied).

Success: the exact image ends within ``SUCCESS_PX`` = 3 px of the desired one
(the study's ``final_true_pixel_error_px``). With integer pixels a perfectly
calibrated controller ends up to 2.45 px away (128 poses): rounding flips near
the goal drive the ill-conditioned 2 cm square along its weak direction, so the
study's ``converged`` (1 px band) holds for 91 % of the poses at zero error and
does not measure calibration (its rate is reported too). Per level: the success
rate with its 95 % Wilson interval; per error: the largest level up to which
every level's rate is at least 95 % (``tolerated``) and the first level below.

  python experiments/calibration_tolerance.py [--episodes 128] [--out results/calibration_tolerance]

Writes ``<out>/<error>/`` (each study's folder, with its resolved config) and
``<out>/calibration_tolerance.json``; prints the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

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
TARGET = 0.95
#: Success: the final exact image within this many px of the desired one.
SUCCESS_PX = 3.0


def study_config(base: StudyConfig, error: str, levels, episodes: int) -> StudyConfig:
    scenario = dataclasses.replace(base.scenario, lens=LENS) if error == "lens_k1_error" else base.scenario
    return dataclasses.replace(
        base,
        name=f"calibration-{error}",
        scenario=scenario,
        episodes_per_condition=episodes,
        rounding=(True,),
        noise_px=(0.0,),
        interaction=("paper",),
        depth_source=("estimated",),
        **{error: tuple(levels)},
    )


def summarize(df: pd.DataFrame, error: str) -> dict:
    rows = []
    for level, g in df[df["start_ok"]].groupby(error):
        k, n = int((g["final_true_pixel_error_px"] <= SUCCESS_PX).sum()), len(g)
        lo, hi = wilson_interval(k, n)
        rows.append(
            {
                "level": float(level),
                "success": k,
                "episodes": n,
                "rate": k / n,
                "ci95": [float(lo), float(hi)],
                "converged_1px_rate": float(g["converged"].mean()),
                "final_true_px_p95": float(g["final_true_pixel_error_px"].quantile(0.95)),
            }
        )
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
    for error in errors:
        cfg = study_config(base, error, SWEEPS[error], args.episodes)
        print(f"{error}: {len(SWEEPS[error])} levels x {args.episodes} episodes", flush=True)
        run_study(cfg, out / error, progress=True)
        res = summarize(pd.read_parquet(out / error / "episodes.parquet"), error)
        results.append(res)
        for r in res["levels"]:
            print(
                f"  {error} = {r['level']:<6g} success {r['success']:4d} / {r['episodes']:<4d}"
                f" = {100 * r['rate']:5.1f} %  (95 % CI {100 * r['ci95'][0]:.1f}-{100 * r['ci95'][1]:.1f});"
                f" 1 px band {100 * r['converged_1px_rate']:.1f} %; final p95 {r['final_true_px_p95']:.2f} px",
                flush=True,
            )
        print(
            f"  tolerated (>= {100 * TARGET:.0f} % success): {res['tolerated']}; first below: {res['first_below']}"
        )
    doc = {
        "what": "servo success against each calibration error alone (camera backend, the paper's scenario)",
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
