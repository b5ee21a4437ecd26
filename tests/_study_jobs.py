"""Background processes of tests/test_study.py. conftest.py starts the arm study
and a camera study that stops after two chunks (to be killed) as soon as
collection ends, so that their compiles overlap the other test modules on the
second core; the camera study over 2 host devices and over 2 jax.distributed
processes on the loopback address start later, from the persistent cache."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import threading
import time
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
    """Start the first jobs, once per session: the arm study and the camera study
    that stops after two chunks (its compile fills the persistent cache for the
    single-device camera program). Returns ``{"tmp", "procs", "logs", "cache"}``."""
    if _JOBS:
        return _JOBS
    tmp.mkdir(parents=True, exist_ok=True)
    cam, arm = tmp / "camera.yaml", tmp / "arm.yaml"
    cam.write_text(CAMERA_YAML)
    arm.write_text(ARM_YAML)
    logs = {k: open(tmp / f"{k}.log", "wb") for k in ("arm", "dev2", "dist0", "dist1", "killed")}
    procs = {
        "arm": _popen(("tests._study_worker", arm, tmp / "arm", 0), logs["arm"], cache),
        "killed": _popen(("tests._study_worker", cam, tmp / "resume", 2), logs["killed"], cache),
    }
    _JOBS.update(tmp=tmp, procs=procs, logs=logs, cache=cache)
    threading.Thread(target=_start_sharded_when_cached, daemon=True).start()
    return _JOBS


def _start_sharded_when_cached() -> None:
    """Start the sharded jobs as soon as the killed job has written a chunk (its
    compile is then in the persistent cache), so that they run while the other
    test modules do rather than at the end."""
    killed, resume = _JOBS["procs"]["killed"], _JOBS["tmp"] / "resume"
    while _JOBS and not list(resume.glob("chunks/*.parquet")) and killed.poll() is None:
        time.sleep(0.2)
    start_sharded()


def start_sharded() -> dict:
    """Start the camera study over 2 host devices and over 2 jax.distributed
    processes (after the single-device program is in the persistent cache)."""
    with _LOCK:
        return _start_sharded()


def _start_sharded() -> dict:
    if not _JOBS or "dev2" in _JOBS["procs"]:
        return _JOBS
    tmp, procs, logs, cache = (_JOBS[k] for k in ("tmp", "procs", "logs", "cache"))
    cli = ("jaxservo.cli", "study", tmp / "camera.yaml", "--no-progress")
    procs["dev2"] = _popen(cli + ("--out", tmp / "dev2", "--host-devices", 2), logs["dev2"], cache)
    port = _free_port()
    for i in (0, 1):
        dist = ("--out", tmp / "dist", "--host-devices", 1, "--coordinator", f"127.0.0.1:{port}")
        procs[f"dist{i}"] = _popen(
            cli + dist + ("--num-processes", 2, "--process-id", i), logs[f"dist{i}"], cache
        )
    return _JOBS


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
