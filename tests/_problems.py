"""Shared, seeded problem generators and compiled solvers for the tests.

Compiled functions are built once per dtype and shared across test modules
(JAX compile time dominates the test run).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

import jaxservo as js


def random_triplets(seed: int, n: int):
    """Random triangles in front of the camera: points (n, 3, 3), distances (n, 3)."""
    rng = np.random.default_rng(seed)
    P = np.concatenate([rng.uniform(-0.3, 0.3, (n, 3, 2)), rng.uniform(0.2, 1.0, (n, 3, 1))], axis=-1)
    d = np.linalg.norm(P[:, [0, 0, 1]] - P[:, [1, 2, 2]], axis=-1)
    return P, d


def random_squares(seed: int, n: int, depth_range=(0.2, 0.7), max_tilt=1.0, side=0.02):
    """Random in-view poses of a square: camera-frame vertices (n, 4, 3), float64."""
    cam = js.flea3(jnp.float64)
    P, ok = js.sample_face_points(
        jax.random.PRNGKey(seed), n, cam, js.square(side), depth_range=depth_range, max_tilt=max_tilt
    )
    return np.asarray(P)[np.asarray(ok)]


@functools.cache
def triplet_solver(dtype, method="p3p", with_prior=False):
    cam = js.flea3(dtype)
    if with_prior:
        f = lambda uv, d, zp: js.depth_from_triplet(cam, uv, d, z_prior=zp, method=method)
    else:
        f = lambda uv, d: js.depth_from_triplet(cam, uv, d, method=method)
    return jax.jit(jax.vmap(f))


@functools.cache
def face_solver(dtype, method="refine"):
    cam = js.flea3(dtype)
    return jax.jit(jax.vmap(lambda uv, a: js.depth_from_face(cam, uv, js.Rectangle(a, a), method=method)))


@functools.cache
def two_triplet_solver(dtype):
    cam = js.flea3(dtype)
    return jax.jit(jax.vmap(lambda uv, a: js.two_triplet_depths(cam, uv, js.Rectangle(a, a))))


def project(P, dtype=jnp.float64):
    cam = js.flea3(dtype)
    return np.asarray(js.project(cam, jnp.asarray(P, dtype)))
