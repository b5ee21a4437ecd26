"""Random poses of a planar face in front of the camera, for Monte Carlo studies.

A pose is ``(R_c_o, t_c_o)``: object frame to camera frame. The face lies in
its object plane z = 0 and faces the camera when ``R_c_o = I``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxservo._checks import check_positive_int, check_shape
from jaxservo.camera import Camera, in_view, normalize
from jaxservo.geometry import Rectangle
from jaxservo.transforms import so3_exp, transform_points

Array = jax.Array


def sample_face_pose(
    key: Array,
    camera: Camera,
    *,
    depth_range: tuple[float, float],
    max_tilt: float,
    centre_fraction: float = 0.6,
) -> tuple[Array, Array]:
    """One random pose of a face in front of ``camera``.

    The face centre has depth ``Z ~ U(depth_range)`` [m] and projects uniformly
    into the central ``centre_fraction`` of the image; the face is tilted by
    ``U(0, max_tilt)`` rad about a random in-plane axis and turned by
    ``U(-pi, pi)`` about its normal. Returns ``R_c_o`` (3, 3), ``t_c_o`` (3,).
    """
    dtype = jnp.asarray(camera.fx).dtype
    k_z, k_uv, k_axis, k_tilt, k_spin = jax.random.split(key, 5)
    z = jax.random.uniform(k_z, (), dtype, depth_range[0], depth_range[1])
    lo = 0.5 - centre_fraction / 2
    frac = jax.random.uniform(k_uv, (2,), dtype, lo, 1.0 - lo)
    uv = frac * jnp.asarray([camera.width, camera.height], dtype) - 0.5
    xy = normalize(camera, uv)
    t = jnp.stack([xy[0] * z, xy[1] * z, z])
    phi = jax.random.uniform(k_axis, (), dtype, -jnp.pi, jnp.pi)
    tilt = jax.random.uniform(k_tilt, (), dtype, 0.0, max_tilt)
    spin = jax.random.uniform(k_spin, (), dtype, -jnp.pi, jnp.pi)
    R_tilt = so3_exp(tilt * jnp.stack([jnp.cos(phi), jnp.sin(phi), jnp.zeros_like(phi)]))
    R_spin = so3_exp(jnp.stack([jnp.zeros_like(spin), jnp.zeros_like(spin), spin]))
    return R_tilt @ R_spin, t


def face_points(face: Rectangle, R_c_o: Array, t_c_o: Array) -> Array:
    """(4, 3) vertices of ``face`` in the camera frame [m], paper label order;
    ``R_c_o`` (3, 3), ``t_c_o`` (3,) the face's pose."""
    check_shape("face_points", "R_c_o", R_c_o, (3, 3))
    check_shape("face_points", "t_c_o", t_c_o, (3,))
    return transform_points(R_c_o, t_c_o, face.vertices())


def sample_face_points(
    key: Array,
    n: int,
    camera: Camera,
    face: Rectangle,
    *,
    depth_range: tuple[float, float],
    max_tilt: float,
    centre_fraction: float = 0.6,
) -> tuple[Array, Array]:
    """``n`` random poses (vmapped :func:`sample_face_pose`): camera-frame vertices
    (n, 4, 3) [m] and a mask (n,) that all four are in view."""
    check_positive_int("sample_face_points", "n", n)

    def one(k):
        R, t = sample_face_pose(
            k, camera, depth_range=depth_range, max_tilt=max_tilt, centre_fraction=centre_fraction
        )
        p_c = face_points(face, R, t)
        return p_c, jnp.all(in_view(camera, p_c))

    return jax.vmap(one)(jax.random.split(key, n))
