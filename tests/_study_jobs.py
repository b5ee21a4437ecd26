"""Background processes of tests/test_study.py, started by conftest.py while the
other test modules run, so that their compiles use the second core when it is
otherwise idle: a camera study that stops after two chunks (to be killed) at
collection; the arm study when tests/test_depth.py starts (after the arm
module's own background job); the camera study over 2 host devices and over 2
jax.distributed processes on the loopback address when tests/test_ibvs.py
starts, from the persistent cache the first job filled."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: Shared by both studies: the same 8 initial poses (seed 3), a gain of 2 (time
#: constant 0.5 s), real pixels.
COMMON_YAML = """
gain: [{l0: 2.0, linf: 2.0}]
episodes_per_condition: 8
poses: {offset_xy_m: 0.03, offset_z_m: [-0.1, -0.02], tilt_deg: 8.0, roll_deg: [-30.0, 30.0]}
rounding: [false]
seed: 3
"""
#: A small camera study: 16 conditions x 8 poses, chunks of 16 (8 chunks); 4 s
#: episodes, so that exact runs converge.
CAMERA_YAML = (
    COMMON_YAML
    + """
name: test-camera
backend: camera
scenario: {duration: 4.0}
noise_px: [0.0, 1.0]
depth_rule: [current, paper]
side_error: [0.0, 0.05]
hand_eye_deg: [0.0, 5.0]
chunk_size: 16
"""
)
#: The same poses on the arm, 0.2 s (7 frames), noise-free: 8 episodes, one chunk.
ARM_YAML = (
    COMMON_YAML
    + """
name: test-arm
backend: arm
scenario: {duration: 0.2}
chunk_size: 8
"""
)


_JOBS: dict = {}
_LOCK = threading.Lock()


def _env(cache: str) -> dict:
    return {**os.environ, "JAXSERVO_JAX_CACHE": cache, "PYTHONPATH": str(ROOT)}


def _popen(args, log, cache):
    return subprocess.Popen(
        [sys.executable, "-m", *map(str, args)],
        env=_env(cache),
        cwd=ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
    )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(tmp: Path, cache: str) -> dict:
    """Start the camera study that stops after two chunks (to be killed), once per
    session: its compile fills the persistent cache for the single-device camera
    program. Returns ``{"tmp", "procs", "logs", "cache"}``."""
    with _LOCK:
        if _JOBS:
            return _JOBS
        tmp.mkdir(parents=True, exist_ok=True)
        (tmp / "camera.yaml").write_text(CAMERA_YAML)
        (tmp / "arm.yaml").write_text(ARM_YAML)
        logs = {k: open(tmp / f"{k}.log", "wb") for k in ("arm", "dev2", "dist0", "dist1", "killed")}
        killed = _popen(
            ("tests._study_worker", tmp / "camera.yaml", tmp / "resume", 2), logs["killed"], cache
        )
        _JOBS.update(tmp=tmp, procs={"killed": killed}, logs=logs, cache=cache)
        return _JOBS


def start_arm() -> None:
    """Start the arm study (its own compile, about a minute)."""
    with _LOCK:
        if _JOBS and "arm" not in _JOBS["procs"]:
            tmp = _JOBS["tmp"]
            _JOBS["procs"]["arm"] = _popen(
                ("tests._study_worker", tmp / "arm.yaml", tmp / "arm", 0),
                _JOBS["logs"]["arm"],
                _JOBS["cache"],
            )


def start_sharded() -> None:
    """Start the camera study over 2 host devices and over 2 jax.distributed
    processes (best once the single-device program is in the persistent cache)."""
    with _LOCK:
        if not _JOBS or "dev2" in _JOBS["procs"]:
            return
        tmp, procs, logs, cache = (_JOBS[k] for k in ("tmp", "procs", "logs", "cache"))
        cli = ("jaxservo.cli", "study", tmp / "camera.yaml", "--no-progress")
        procs["dev2"] = _popen(cli + ("--out", tmp / "dev2", "--host-devices", 2), logs["dev2"], cache)
        port = _free_port()
        for i in (0, 1):
            dist = ("--out", tmp / "dist", "--host-devices", 1, "--coordinator", f"127.0.0.1:{port}")
            procs[f"dist{i}"] = _popen(
                cli + dist + ("--num-processes", 2, "--process-id", i), logs[f"dist{i}"], cache
            )


def stop() -> None:
    with _LOCK:  # no late start after this
        for p in _JOBS.get("procs", {}).values():
            if p.poll() is None:
                p.kill()
                p.wait()
        for f in _JOBS.get("logs", {}).values():
            f.close()
        if "tmp" in _JOBS:
            shutil.rmtree(_JOBS["tmp"], ignore_errors=True)
        _JOBS.clear()
