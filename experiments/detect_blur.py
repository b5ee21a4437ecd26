"""Vertex detection error under sensor effects: blur, defocus, motion, photon
and read noise, JPEG, against the exact vertices of synthetic images.

Images: the 2 cm square with its marker dot at random poses (0.24-0.64 m, tilt
up to 35 deg) in the FLEA3 camera, each pixel integrating the exact coverage
(``jaxservo.synthetic.square_image``, 8 x 8 samples per pixel), then one sensor
model per row (``jaxservo.sensor.apply_sensor``, seeded per image). Detectors,
side by side on the same images:

- ``jaxservo``: ``jaxservo.detect.detect_square`` (edge-area fit, band from the
  measured blur), told the sensor's gamma (``DetectorConfig.gamma``) except in
  the row that says it is not;
- ``cornerSubPix``: OpenCV's ``cv2.cornerSubPix`` (window 5 x 5, as its tutorial)
  from the same contour's corners, which is what a user would reach for; it is
  given the true labels (nearest vertex), so only its localisation is compared.

Per row: median, p90 and largest vertex error [px] and failures, for both.

  python experiments/detect_blur.py [--poses 48] [--out results/detect_blur.json]
      [--rows SUBSTRING ...]  (only the rows whose label contains one of them)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import cv2
import jax
import numpy as np

import jaxservo as js
from jaxservo import detect, synthetic
from jaxservo.sensor import SensorModel, apply_sensor

sys.path.insert(0, os.path.dirname(__file__))
from _bench_env import environment, error_quantiles  # noqa: E402

ROWS: tuple[tuple[str, SensorModel], ...] = (
    ("ideal", SensorModel()),
    ("gaussian sigma 0.5 px", SensorModel(blur_sigma_px=0.5)),
    ("gaussian sigma 1 px", SensorModel(blur_sigma_px=1.0)),
    ("gaussian sigma 1.5 px", SensorModel(blur_sigma_px=1.5)),
    ("gaussian sigma 2 px", SensorModel(blur_sigma_px=2.0)),
    ("gaussian sigma 3 px", SensorModel(blur_sigma_px=3.0)),
    ("defocus radius 2 px", SensorModel(defocus_px=2.0)),
    ("defocus radius 3 px", SensorModel(defocus_px=3.0)),
    ("motion 4 px", SensorModel(exposure_time_s=0.01)),
    ("photon noise, full well 20000 e", SensorModel(full_well_e=20000.0)),
    ("photon noise, full well 2000 e + read 10 e", SensorModel(full_well_e=2000.0, read_noise_e=10.0)),
    (
        "sigma 1.5 + full well 2000 e + read 10 e",
        SensorModel(blur_sigma_px=1.5, full_well_e=2000.0, read_noise_e=10.0),
    ),
    ("gamma 2.2 (detector told)", SensorModel(gamma=2.2)),
    ("gamma 2.2 (detector told) + sigma 1.5", SensorModel(gamma=2.2, blur_sigma_px=1.5)),
    ("gamma 2.2, detector not told", SensorModel(gamma=2.2)),
    ("exposure 1.3: ground saturated", SensorModel(exposure=1.3)),
    ("exposure 1.3: ground saturated + sigma 1.5", SensorModel(exposure=1.3, blur_sigma_px=1.5)),
    ("JPEG quality 90", SensorModel(jpeg_quality=90)),
    ("JPEG quality 50", SensorModel(jpeg_quality=50)),
    ("sigma 1 + noise 2000 e + JPEG 75", SensorModel(blur_sigma_px=1.0, full_well_e=2000.0, jpeg_quality=75)),
)
#: Image velocity of the "motion" row [px/s]: 4 px over its 10 ms exposure.
MOTION_PX_PER_S = np.array([320.0, 240.0])


def views(n: int, seed: int = 0):
    cam = js.flea3()
    out = []
    for k in jax.random.split(jax.random.PRNGKey(seed), n):
        R, t = js.sample_face_pose(k, cam, depth_range=(0.24, 0.64), max_tilt=0.61)
        R = np.asarray(R) @ np.diag([1.0, -1.0, -1.0])
        p_o = np.asarray(js.square(0.02).vertices())
        a = np.linspace(0, 2 * np.pi, 32, endpoint=False)
        circle = 0.55 * p_o[0] + 0.0015 * np.stack([np.cos(a), np.sin(a), 0 * a], -1)
        proj = lambda p, R=R, t=t: np.asarray(js.project(cam, p @ R.T + np.asarray(t)))  # noqa: E731
        uv = proj(p_o)
        out.append((uv, synthetic.square_image(uv, marker=proj(circle))))
    return out


def corner_subpix(grey: np.ndarray, uv_true: np.ndarray) -> np.ndarray | None:
    """OpenCV's corner refinement from the contour's polygon corners, labelled by
    the nearest true vertex; None if the contour has no single quadrilateral."""
    cands, _ = detect.quad_candidates(grey, detect.DetectorConfig())
    if len(cands) != 1:
        return None
    c = cands[0].astype(np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-3)
    c = cv2.cornerSubPix(grey, c, (5, 5), (-1, -1), crit).reshape(-1, 2).astype(np.float64)
    order = [int(np.argmin(np.linalg.norm(c - v, axis=1))) for v in uv_true]
    return c[order]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--poses", type=int, default=48)
    ap.add_argument("--out", default="results/detect_blur.json")
    ap.add_argument("--rows", nargs="*", default=None, help="only the rows whose label contains one of these")
    args = ap.parse_args()
    selected = [(n, m) for n, m in ROWS if args.rows is None or any(s in n for s in args.rows)]
    started = environment()
    scenes = views(args.poses)
    rows = []
    print(
        f"{'sensor':46s} {'jaxservo median / p90 / max [px]':>34s} {'cornerSubPix median / p90 / max':>34s}"
    )
    for name, model in selected:
        t0 = time.perf_counter()
        ours, peer, fails, peer_fails = [], [], 0, 0
        for i, (uv, img) in enumerate(scenes):
            m = dataclasses.replace(model, seed=i)
            im = apply_sensor(img, m, frame=i, motion_px_per_s=MOTION_PX_PER_S)
            told = "not told" not in name
            det = detect.detect_square(im, detect.DetectorConfig(gamma=model.gamma if told else 1.0))
            if det.ok:
                ours.append(np.linalg.norm(det.uv - uv, axis=1))
            else:
                fails += 1
            c = corner_subpix(im, uv)
            if c is None:
                peer_fails += 1
            else:
                peer.append(np.linalg.norm(c - uv, axis=1))
        e = error_quantiles(np.concatenate(ours) if ours else [], ("median", "p99", "worst"))
        p = error_quantiles(np.concatenate(peer) if peer else [], ("median", "p99", "worst"))
        e["p90"] = float(np.quantile(np.concatenate(ours), 0.9)) if ours else None
        p["p90"] = float(np.quantile(np.concatenate(peer), 0.9)) if peer else None
        rows.append(
            {
                "sensor": name,
                "model": dataclasses.asdict(model),
                "jaxservo": {**e, "failures": fails},
                "corner_subpix": {**p, "failures": peer_fails},
                "seconds": time.perf_counter() - t0,
            }
        )

        def fmt(q, f):
            if q["median"] is None:
                return f"{'all failed':>34s}"
            return f"{q['median']:9.3f} / {q['p90']:6.3f} / {q['worst']:6.3f}" + (
                f" ({f} failed)" if f else ""
            )

        print(f"{name:46s} {fmt(e, fails):>34s} {fmt(p, peer_fails):>34s}", flush=True)
    doc = {
        "what": "Vertex detection error [px] under sensor effects, synthetic images with exact coverage",
        "poses": len(scenes),
        "motion_px_per_s": MOTION_PX_PER_S.tolist(),
        "environment": environment(started),
        "rows": rows,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
