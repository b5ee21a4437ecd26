"""Background processes of tests/test_tune.py (tests/_tune_job.py), started by
conftest.py at collection so that their compiles (about two minutes for the
arm's gradient) overlap the other modules."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_JOBS: dict = {}
_LOCK = threading.Lock()
MODES = ("arm", "f32", "fwd")


def start(cache: str) -> None:
    """Start both jobs once per session."""
    with _LOCK:
        if _JOBS:
            return
        tmp = Path(tempfile.mkdtemp(prefix="jaxservo-tune-jobs-"))
        env = {**os.environ, "JAXSERVO_JAX_CACHE": cache, "PYTHONPATH": str(ROOT)}
        for mode in MODES:
            log = open(tmp / f"{mode}.log", "wb")
            proc = subprocess.Popen(
                [sys.executable, "-m", "tests._tune_job", mode, str(tmp / f"{mode}.json")],
                env=env,
                cwd=ROOT,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
            _JOBS[mode] = (proc, tmp, log)


def result(mode: str, timeout: float = 840) -> dict:
    """Wait for job ``mode`` and return its JSON (starting it if conftest did not)."""
    if mode not in _JOBS:
        import jax

        start(jax.config.jax_compilation_cache_dir)
    proc, tmp, log = _JOBS[mode]
    proc.wait(timeout=timeout)
    log.flush()
    text = (tmp / f"{mode}.log").read_text(errors="replace")[-3000:]
    assert proc.returncode == 0, text
    return json.loads((tmp / f"{mode}.json").read_text())


def stop() -> None:
    for proc, _, log in _JOBS.values():
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.close()
