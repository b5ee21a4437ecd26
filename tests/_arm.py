"""Shared arm scenario and compiled rollouts for the arm tests (compile once)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from jaxservo import arm_c
from jaxservo.arm import load_mj_model, make_arm
from jaxservo.scenario import RunConfig, build_scenario, rollout_batch
from jaxservo.sim_arm import ArmSettings

#: The default run's settings, frames (20 s) and batch (its six depth rules):
#: the tests' batch shares the compiled rollout of ``jaxservo run``.
SETTINGS = RunConfig().settings()
FRAMES = 607
BATCH = 6
#: One second of motion at 30.3 Hz.
SECOND = 31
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
def batched_rollout(settings: ArmSettings = SETTINGS, frames: int = FRAMES):
    """``f(arm, target, episodes, keys)``: :func:`jaxservo.scenario.rollout_batch`."""
    return lambda arm, target, ep, k: rollout_batch(arm, target, ep, k, frames=frames, settings=settings)


@functools.cache
def c_controller(settings: ArmSettings = SETTINGS, dtype=jnp.float64):
    _, sc = scenario(dtype)
    return arm_c.c_controller(sc.arm, sc.target, settings)


def batch(ep, n: int):
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), ep)
