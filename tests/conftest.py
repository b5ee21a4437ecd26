"""Strict test configuration (equinox style) and a shared JAX compilation cache.

float64 is enabled so both precisions can be tested: float32 tests pass float32
arrays explicitly and the library keeps their dtype.
"""

import os

# Entry point: set the XLA CPU flag before JAX starts (docs/scale.md).
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update(
    "jax_compilation_cache_dir",
    os.environ.get("JAXSERVO_JAX_CACHE", os.path.expanduser("~/.cache/jaxservo/jax")),
)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


def pytest_collection_finish(session):
    """Start the tune and study tests' background processes as soon as they are
    selected, so that their compiles overlap the other modules
    (tests/_tune_jobs.py, tests/_study_jobs.py)."""
    if any(item.nodeid.startswith("tests/test_tune.py") for item in session.items):
        from tests import _tune_jobs

        _tune_jobs.start(jax.config.jax_compilation_cache_dir)
    if any(item.nodeid.startswith("tests/test_study.py") for item in session.items):
        import tempfile
        from pathlib import Path

        from tests import _study_jobs

        _study_jobs.start(
            Path(tempfile.mkdtemp(prefix="jaxservo-study-jobs-")), jax.config.jax_compilation_cache_dir
        )


def pytest_runtest_setup(item):
    from tests import _study_jobs

    if item.nodeid >= "tests/test_depth.py":
        _study_jobs.start_arm()
    if item.nodeid >= "tests/test_ibvs.py":
        _study_jobs.start_sharded()


def pytest_sessionfinish(session, exitstatus):
    from tests import _study_jobs, _tune_jobs

    _study_jobs.stop()
    _tune_jobs.stop()
