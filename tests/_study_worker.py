"""Run a study in its own process (for tests/test_study.py): ``python -m
tests._study_worker CONFIG OUT STOP_AFTER``. After writing ``STOP_AFTER`` chunks
(0: never) it waits, so that a test can kill it part way."""

import os
import sys
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update(
    "jax_compilation_cache_dir",
    os.environ.get("JAXSERVO_JAX_CACHE", os.path.expanduser("~/.cache/jaxservo/jax")),
)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)

from jaxservo import config as cfgmod  # noqa: E402
from jaxservo.study import StudyConfig  # noqa: E402
from jaxservo.study_runner import run_study  # noqa: E402

if __name__ == "__main__":
    cfg_path, out, stop_after = sys.argv[1], sys.argv[2], int(sys.argv[3])
    cfg = cfgmod.load(StudyConfig, cfg_path)
    written = []

    def on_chunk(k):
        written.append(k)
        if len(written) == stop_after:
            time.sleep(3600)

    run_study(cfg, out, progress=False, on_chunk=on_chunk)
