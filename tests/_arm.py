"""Shared arm scenario and compiled rollouts for the arm tests (compile once)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from jaxservo import arm_c
from jaxservo.arm import load_mj_model, make_arm
from jaxservo.scenario import RunConfig, build_scenario
from jaxservo.sim_arm import ArmSettings, rollout

#: One second of motion at 30.3 Hz.
FRAMES = 31
BATCH = 5
#: Frames of the float32 batch of 4096 (its own process and compile).
F32_FRAMES = 10


@functools.cache
def mj_model():
    return load_mj_model()


@functools.cache
def scenario(dtype=jnp.float64, target: str = "square"):
    """The default run's scenario (integer pixels; flip ``episode.rounding`` per test)."""
    cfg = RunConfig(compare_rules=False, target=target)
    return cfg, build_scenario(cfg, make_arm(mj_model(), dtype=dtype))


@functools.cache
def batched_rollout(settings: ArmSettings, frames: int = FRAMES, dtype=jnp.float64):
    """``jit(vmap(rollout))`` over (episodes, keys), the arm and target as arguments:
    ``f(arm, target, episodes, keys)``."""
    f = lambda arm, target, ep, k: rollout(arm, target, ep, k, frames=frames, settings=settings)
    return jax.jit(jax.vmap(f, in_axes=(None, None, 0, 0)))


@functools.cache
def c_controller(settings: ArmSettings, dtype=jnp.float64):
    _, sc = scenario(dtype)
    return arm_c.c_controller(sc.arm, sc.target, settings)


def batch(ep, n: int):
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), ep)
