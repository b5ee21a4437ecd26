"""Worker of ``test_arm.test_largest_batch_in_float32_matches_float64``: the arm
rollout at the largest shipped batch (4096) in JAX's default configuration
(float32, x64 off), in its own process (the ``arm-f32`` job of tests/_jobs.py).
Writes its results to ``argv[1]`` (.npz).

MJX under ``jax_enable_x64`` promotes some float32 intermediates to float64
(e.g. its empty joint-anchor arrays), so float32 runs as users run it: x64 off.
"""

import sys

from jaxservo.runtime import configure_jax
from tests._jobs import MIN_COMPILE_TIME_S

configure_jax("float32", min_compile_time_s=MIN_COMPILE_TIME_S)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")

from jaxservo.ibvs import constant_gain  # noqa: E402
from jaxservo.scenario import rollout_batch  # noqa: E402
from tests import _arm  # noqa: E402

B = 4096
_, sc = _arm.scenario(jnp.float32)
eps = _arm.batch(sc.episode._replace(rounding=jnp.asarray(False)), B)
# Gains from 0.2 to 0.8; episode 0 keeps the scenario's 0.5.
lam = jnp.linspace(0.2, 0.8, B, dtype=jnp.float32).at[0].set(0.5)
eps = eps._replace(gain=constant_gain(lam)._replace(l0_slope=jnp.zeros(B, jnp.float32)))
keys = jax.random.split(jax.random.key(0), B)
r = rollout_batch(sc.arm, sc.target, eps, keys, frames=_arm.F32_FRAMES, settings=_arm.SETTINGS)
np.savez(sys.argv[1], q=np.asarray(r.history.q), lam=np.asarray(lam), x64=jax.config.jax_enable_x64)
