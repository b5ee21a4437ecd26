"""``jaxservo vision depth`` and ``jaxservo vision servo``: the image-in-the-loop
jobs of :mod:`jaxservo.vision` with their files (the same from a notebook).

``depth`` writes ``config.yaml``, ``results.json``, ``tables.txt`` and
``examples.png`` (one rendered image per depth range, detected vertices circled
and labelled, the projected truth crossed). ``servo`` writes ``config.yaml``,
``summary.json``, ``summary.txt``, ``history.npz``, ``strip.png`` (camera frames
with the detected and desired vertices), ``camera.mp4`` (every frame) and
``images_vs_mjx.png``.

Both render the config's target (``target_kind``): the shipped MJCF's square, the
(servo only) marker board printed on the target, or
the fiducial marker printed on it (:func:`jaxservo.vision.target_model`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from jaxservo import config as cfgmod
from jaxservo import io, plots
from jaxservo.arm import make_arm
from jaxservo.render import Renderer
from jaxservo.vision import (
    VisionDepthConfig,
    VisionServoConfig,
    compare_with_mjx,
    format_servo,
    format_vision_depth,
    run_vision_depth,
    servo_from_images,
    target_model,
)


def run_depth_job(
    cfg: VisionDepthConfig, out: str | Path, progress: Callable[[str], None] | None = None
) -> dict:
    """Run :func:`jaxservo.vision.run_vision_depth` and write its files into ``out``."""
    cfg.check()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    io.write_yaml(out / "config.yaml", cfgmod.to_dict(cfg))
    m = target_model(cfg.target_kind, cfg.marker)
    arm = make_arm(m)
    examples = []

    def keep(e, i, image, det, uv_true):
        if i == 0:
            text = f"range {e + 1}: " + ("detected" if det.ok else f"FAILED: {det.reason}")
            examples.append(plots.camera_overlay(image, det.uv if det.ok else None, uv_true, text))

    lens = None if cfg.lens is None else cfg.lens.distortion()
    with Renderer(m, supersample=cfg.supersample, lens=lens) as r:
        res = run_vision_depth(cfg, r, arm, progress, keep)
    text = format_vision_depth(res)
    io.atomic_write_text(out / "tables.txt", text + "\n")
    plots.image_strip(examples, out / "examples.png", columns=len(examples), width=640)
    io.write_json(out / "results.json", {"config": cfgmod.to_dict(cfg), "results": res, **io.provenance()})
    return {"results": res, "text": text, "figures": ["examples.png"]}


def run_servo_job(
    cfg: VisionServoConfig, out: str | Path, progress: Callable[[str], None] | None = None
) -> dict:
    """Run :func:`jaxservo.vision.servo_from_images` (and the MJX comparison) and
    write its files into ``out``."""
    cfg.check()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    io.write_yaml(out / "config.yaml", cfgmod.to_dict(cfg))
    frame_dt, frames = cfg.scenario.frame_period(), cfg.scenario.frames()
    picks = set(np.linspace(0, frames - 1, cfg.strip_frames).round().astype(int).tolist())
    tiles = []
    video = None
    m = target_model(
        cfg.target_kind,
        cfg.marker,
        cfg.board,
        joint_limits=cfg.scenario.joint_limits,
        timestep=cfg.scenario.physics_dt,
    )

    def on_frame(k, image, det, uv_star):
        err = np.linalg.norm(det.uv - uv_star, axis=-1).max() if det.ok else float("nan")
        text = f"t = {k * frame_dt:5.2f} s   error {err:6.2f} px" + ("" if det.ok else "   NOT DETECTED")
        bgr = plots.camera_overlay(image, det.uv if det.ok else None, uv_star, text)
        if video is not None:
            video.write(bgr)
        if k in picks:
            tiles.append(bgr)

    lens = None if cfg.scenario.lens is None else cfg.scenario.lens.distortion()
    with Renderer(m, supersample=cfg.supersample, lens=lens) as r:
        if cfg.video:
            size = (round(r.width * cfg.video_scale), round(r.height * cfg.video_scale))
            with plots.VideoSink(out / "camera.mp4", 1.0 / frame_dt, size) as video:
                summary, h = servo_from_images(cfg, r, progress, on_frame)
        else:
            summary, h = servo_from_images(cfg, r, progress, on_frame)
    figures = [plots.image_strip(tiles, out / "strip.png").name]
    if cfg.video:
        figures.append("camera.mp4")
    mjx_h = {}
    if cfg.compare_mjx:
        summary["mjx"], runs = compare_with_mjx(cfg, summary, h, progress)
        rounded = summary["mjx"]["configured"]["rounding"]
        mjx_h = {("rounded" if k == "configured" and rounded else k): v for k, v in runs.items()}
    figures.append(
        plots.vision_servo_figure(
            h, mjx_h, np.asarray(summary["desired_image"]["detected_px"]), cfg.scenario.settle_px, out
        ).name
    )
    text = format_servo(summary)
    io.atomic_write_text(out / "summary.txt", text + "\n")
    io.write_npz(out / "history.npz", h)
    io.write_json(
        out / "summary.json", {"config": cfgmod.to_dict(cfg), "summary": summary, **io.provenance()}
    )
    return {"summary": summary, "history": h, "text": text, "figures": figures}
