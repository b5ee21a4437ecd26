"""Process setup for entry points: the CLI, scripts and notebooks call
:func:`configure_jax` once, before their first JAX computation. The library
itself never changes the environment or JAX's configuration.
"""

from __future__ import annotations

import os

#: XLA's CPU flag the entry points set (docs/scale.md: MJX batches about 100x
#: faster on CPU without the fusion emitters; pinned jaxlib 0.10.2).
XLA_CPU_FLAGS = "--xla_cpu_use_fusion_emitters=false"
#: The persistent compilation cache, unless ``JAXSERVO_JAX_CACHE`` names another.
DEFAULT_CACHE = "~/.cache/jaxservo/jax"


def default_cache_dir() -> str:
    """The persistent cache's folder: ``$JAXSERVO_JAX_CACHE``, else :data:`DEFAULT_CACHE`
    (expanded). JAX-free: the CLI's remembered checks live there too."""
    return os.environ.get("JAXSERVO_JAX_CACHE") or os.path.expanduser(DEFAULT_CACHE)


def xla_flags(host_devices: int | None = None) -> str:
    """``XLA_FLAGS`` as :func:`configure_jax` sets it: the environment's, with
    :data:`XLA_CPU_FLAGS` (unless it sets that flag) and the host device count."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" not in flags:
        flags = (flags + " " + XLA_CPU_FLAGS).strip()
    if host_devices and "xla_force_host_platform_device_count" not in flags:
        flags += f" --xla_force_host_platform_device_count={host_devices}"
    return flags


def configure_jax(
    dtype: str = "float64",
    host_devices: int | None = None,
    cache_dir: str | None = None,
    *,
    min_compile_time_s: float = 0.5,
) -> None:
    """Set up JAX for jaxservo in this process.

    - ``XLA_FLAGS`` gains :data:`XLA_CPU_FLAGS` (unless it sets that flag) and,
      with ``host_devices = N``, ``--xla_force_host_platform_device_count=N``
      (N CPU devices, for sharded studies). XLA reads it when the backend
      starts, so call this before the first computation;
    - ``jax_enable_x64`` for ``dtype == "float64"``;
    - the persistent compilation cache in ``cache_dir`` (default:
      ``$JAXSERVO_JAX_CACHE`` or :data:`DEFAULT_CACHE`), for compiles over
      ``min_compile_time_s`` seconds (a lower threshold caches more programs,
      in more files: the tests use 0.2 s).
    """
    os.environ["XLA_FLAGS"] = xla_flags(host_devices)
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")
    jax.config.update("jax_compilation_cache_dir", cache_dir or default_cache_dir())
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_time_s)
