"""Rigid transforms: SO(3) and SE(3) exponentials, point transforms and :class:`Pose`.

Naming follows jaxlie: ``R_c_o`` rotates object-frame vectors into the camera
frame, ``p_c = R_c_o @ p_o + t_c_o``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxservo._checks import check_shape

Array = jax.Array


def skew(w: Array) -> Array:
    """(3,) -> (3, 3) cross-product matrix, ``skew(w) @ v = w x v``."""
    zero = jnp.zeros_like(w[0])
    return jnp.stack(
        [
            jnp.stack([zero, -w[2], w[1]]),
            jnp.stack([w[2], zero, -w[0]]),
            jnp.stack([-w[1], w[0], zero]),
        ]
    )


def so3_exp(w: Array) -> Array:
    """Rotation vector (3,) [rad] -> rotation matrix (3, 3) (Rodrigues).

    Smooth at ``w = 0`` (Taylor branch with a double ``where``), so gradients are finite.
    """
    check_shape("so3_exp", "w", w, (3,))
    theta2 = jnp.sum(w * w)
    small = theta2 < 1e-8
    theta2_safe = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(theta2_safe)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / theta2_safe)
    K = skew(w)
    return jnp.eye(3, dtype=w.dtype) + a * K + b * (K @ K)


def transform_points(R_a_b: Array, t_a_b: Array, p_b: Array) -> Array:
    """Points ``p_b`` (n, 3) in frame b -> frame a: ``R_a_b p_b + t_a_b``; ``R_a_b``
    (3, 3), ``t_a_b`` (3,)."""
    check_shape("transform_points", "R_a_b", R_a_b, (3, 3))
    check_shape("transform_points", "t_a_b", t_a_b, (3,))
    check_shape("transform_points", "p_b", p_b, (None, 3))
    return p_b @ R_a_b.T + t_a_b[None, :]


def se3_exp(xi: Array) -> tuple[Array, Array]:
    """Exact SE(3) exponential of a twist ``xi = (v, w)`` (6,) -> ``(R (3, 3), t (3,))``.

    ``t = V(w) v`` with ``V = I + (1 - cos th) / th^2 K + (th - sin th) / th^3 K^2``;
    smooth at ``w = 0`` (Taylor branch with a double ``where``).
    """
    check_shape("se3_exp", "xi", xi, (6,))
    v, w = xi[:3], xi[3:]
    theta2 = jnp.sum(w * w)
    small = theta2 < 1e-8
    t2 = jnp.where(small, 1.0, theta2)
    th = jnp.sqrt(t2)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(th)) / t2)
    c = jnp.where(small, 1.0 / 6.0 - theta2 / 120.0, (th - jnp.sin(th)) / (t2 * th))
    K = skew(w)
    V = jnp.eye(3, dtype=xi.dtype) + b * K + c * (K @ K)
    return so3_exp(w), V @ v


def so3_log(R: Array) -> Array:
    """Rotation matrix (3, 3) -> rotation vector (3,) [rad], the inverse of :func:`so3_exp`
    for angles below pi (smooth at the identity; less accurate within ~1e-4 rad of pi)."""
    check_shape("so3_log", "R", R, (3, 3))
    w = 0.5 * jnp.stack([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s2 = jnp.sum(w * w)
    small = s2 < 1e-12
    s = jnp.sqrt(jnp.where(small, 1.0, s2))
    c = 0.5 * (jnp.trace(R) - 1.0)
    theta = jnp.arctan2(s, c)
    scale = jnp.where(small, 1.0 + s2 / 6.0, theta / s)
    return scale * w


@dataclasses.dataclass(frozen=True)
class Pose:
    """A rigid transform ``T_a_b`` (a frozen pytree): rotation ``R`` (3, 3) and
    translation ``t`` (3,) [m] taking frame-b coordinates to frame a,
    ``p_a = T_a_b @ p_b = R p_b + t``.

    Compose with ``@`` (``T_a_c = T_a_b @ T_b_c``), apply to points with ``@``
    (``p_a = T_a_b @ p_b`` for ``p_b`` (3,) or (n, 3)), invert with
    :meth:`inverse` (``T_b_a``). Name variables by their frames (``T_w_c``: the
    camera in the world), as jaxlie does.
    """

    R: Array
    t: Array

    @staticmethod
    def identity(dtype=None) -> Pose:
        return Pose(jnp.eye(3, dtype=dtype), jnp.zeros(3, dtype))

    @staticmethod
    def exp(xi: Array) -> Pose:
        """The pose of the twist ``xi = (v, w)`` (6,) integrated over unit time (:func:`se3_exp`)."""
        return Pose(*se3_exp(xi))

    def inverse(self) -> Pose:
        """``T_b_a`` of ``T_a_b``: ``(R^T, -R^T t)``."""
        return Pose(self.R.T, -(self.R.T @ self.t))

    def __matmul__(self, other):
        if isinstance(other, Pose):
            return Pose(self.R @ other.R, self.R @ other.t + self.t)
        p = jnp.asarray(other)
        check_shape("Pose @ points", "points", p, (..., 3))
        return p @ self.R.T + _like_points(self.t, p)

    def as_matrix(self) -> Array:
        """The (4, 4) homogeneous matrix (ViSP's ``vpHomogeneousMatrix``)."""
        top = jnp.concatenate([self.R, self.t[:, None]], axis=1)
        bottom = jnp.asarray([[0.0, 0.0, 0.0, 1.0]], top.dtype)
        return jnp.concatenate([top, bottom], axis=0)

    @staticmethod
    def from_matrix(T: Array) -> Pose:
        """The pose of a (4, 4) homogeneous matrix."""
        T = jnp.asarray(T)
        check_shape("Pose.from_matrix", "T", T, (4, 4))
        return Pose(T[:3, :3], T[:3, 3])


jax.tree_util.register_dataclass(Pose, data_fields=["R", "t"], meta_fields=[])


def world_to_camera(T_w_c: Pose, p_w: Array) -> Array:
    """Points ``p_w`` (n, 3) in the world -> the camera frame: ``T_w_c^-1 @ p_w``,
    i.e. ``(p_w - t_w_c) R_w_c`` row-wise (no matrix inverse)."""
    p_w = jnp.asarray(p_w)
    return (p_w - _like_points(T_w_c.t, p_w)) @ T_w_c.R


def _like_points(t: Array, p: Array) -> Array:
    """``t`` (3,) shaped to broadcast against points ``p`` (..., 3) without rank promotion."""
    return jnp.reshape(t, (1,) * (jnp.ndim(p) - 1) + (3,))
