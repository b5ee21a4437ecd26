"""Run a study in its own process (for tests/test_study.py): ``python -m
tests._study_worker CONFIG OUT STOP_AFTER``. After writing ``STOP_AFTER`` chunks
(0: never) it waits, so that a test can kill it part way."""

import sys
import time

from jaxservo.runtime import configure_jax
from tests._jobs import MIN_COMPILE_TIME_S

configure_jax("float64", min_compile_time_s=MIN_COMPILE_TIME_S)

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
