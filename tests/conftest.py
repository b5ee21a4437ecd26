"""Strict test configuration (equinox style), a shared JAX compilation cache and
the session's background jobs (tests/_jobs.py).

float64 is enabled so both precisions can be tested: float32 tests pass float32
arrays explicitly and the library keeps their dtype.
"""

import jax
import pytest

from jaxservo.runtime import configure_jax
from tests import _jobs

# Entry point: the XLA CPU flag (set before JAX starts, docs/scale.md), x64 and
# the persistent cache ($JAXSERVO_JAX_CACHE) with the tests' lower threshold.
configure_jax("float64", min_compile_time_s=_jobs.MIN_COMPILE_TIME_S)
jax.config.update("jax_numpy_rank_promotion", "raise")


def pytest_collection_modifyitems(config, items):
    """``slow`` tests run only where the ``-m`` expression names ``slow``: the
    default run (its expression deselects them) and ``-m tier2`` leave them out,
    ``-m slow`` runs them."""
    if "slow" in (config.option.markexpr or ""):
        return
    keep, slow = [], []
    for item in items:
        (slow if item.get_closest_marker("slow") is not None else keep).append(item)
    if slow:
        config.hook.pytest_deselected(items=slow)
        items[:] = keep


@pytest.fixture(scope="session", autouse=True)
def background_jobs(request, tmp_path_factory):
    """Start the background jobs that the selected test files use (in the
    registry's order, whatever the tests' order) and kill them all at the end."""
    modules = {item.path.name for item in request.session.items}
    registry = _jobs.start(tmp_path_factory.mktemp("jobs"), jax.config.jax_compilation_cache_dir, modules)
    yield registry
    _jobs.stop()
