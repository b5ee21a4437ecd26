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
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" not in flags:
        flags = (flags + " " + XLA_CPU_FLAGS).strip()
    if host_devices and "xla_force_host_platform_device_count" not in flags:
        flags += f" --xla_force_host_platform_device_count={host_devices}"
    os.environ["XLA_FLAGS"] = flags
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")
    cache = cache_dir or os.environ.get("JAXSERVO_JAX_CACHE", os.path.expanduser(DEFAULT_CACHE))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_time_s)
