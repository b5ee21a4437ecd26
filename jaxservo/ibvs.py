"""Image-based visual servoing of point features (paper section II-B).

Features are normalized image coordinates ``s = (X_1, Y_1, ..., X_n, Y_n)``,
the error is ``e = s - s*`` and a camera twist ``v_c = (v, w)`` (camera frame,
m/s and rad/s) moves them as ``ds/dt = L_s v_c`` (docs/model.md section 2).
The control law is ``v_c = -lambda pinv(L_hat) e``.

Controllers follow optax: a :class:`Controller` is a NamedTuple of pure
``init`` and ``step`` functions with a NamedTuple state, so they ``jit``,
``vmap`` and ``scan``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxservo._checks import check_shape
from jaxservo._linalg import solve_small, svd_small

Array = jax.Array

#: Depth rules for the estimated interaction matrix, in index order.
DEPTH_RULES = ("true", "current", "desired", "paper", "mean", "constant")


def interaction_matrix(xy: Array, Z: Array) -> Array:
    """Point-feature interaction matrix, (2n, 6), rows (X_1, Y_1, X_2, ...).

    Args:
      xy: (n, 2) normalized image coordinates (X, Y) of the points.
      Z: (n,) their depths [m].

    Per point: ``[[-1/Z, 0, X/Z, XY, -(1 + X^2), Y], [0, -1/Z, Y/Z, 1 + Y^2, -XY, -X]]``.
    """
    dims = {}
    check_shape("interaction_matrix", "xy", xy, ("n", 2), dims)
    check_shape("interaction_matrix", "Z", Z, ("n",), dims)
    x, y = xy[:, 0], xy[:, 1]
    iz = 1.0 / Z
    zero = jnp.zeros_like(x)
    row_x = jnp.stack([-iz, zero, x * iz, x * y, -(1.0 + x * x), y], axis=-1)
    row_y = jnp.stack([zero, -iz, y * iz, 1.0 + y * y, -x * y, -x], axis=-1)
    return jnp.stack([row_x, row_y], axis=1).reshape(-1, 6)


def rule_index(rule: str | int | Array) -> Array:
    """The index of a depth rule name in :data:`DEPTH_RULES` (ints pass through)."""
    if isinstance(rule, str):
        if rule not in DEPTH_RULES:
            raise ValueError(f"depth rule must be one of {DEPTH_RULES}, got {rule!r}")
        return jnp.asarray(DEPTH_RULES.index(rule), jnp.int32)
    return jnp.asarray(rule, jnp.int32)


def estimated_interaction(
    rule: str | int | Array,
    xy: Array,
    xy_star: Array,
    *,
    z_true: Array,
    z_est: Array,
    z_star: Array,
    z_const: Array | float,
) -> Array:
    """``L_hat`` (2n, 6) under a depth rule; ``rule`` may be traced (an index), so a
    batch can mix rules under ``vmap``.

    - ``true``: ``L(s, Z)`` with the simulator's depths ``z_true``.
    - ``current``: ``L(s, Z_est)``, the depth solver's estimate this frame.
    - ``desired``: ``L(s*, Z*)`` (constant).
    - ``paper``: ``L(s, (Z* + Z_est) / 2)``, the paper's rule.
    - ``mean``: ViSP's ``(L(s, Z_est) + L(s*, Z*)) / 2``.
    - ``constant``: ``L(s, z_const)``.

    Shapes: ``xy``, ``xy_star`` (n, 2); ``z_true``, ``z_est``, ``z_star`` (n,);
    ``rule`` and ``z_const`` ().
    """
    dims = {}
    check_shape("estimated_interaction", "xy", xy, ("n", 2), dims)
    check_shape("estimated_interaction", "xy_star", xy_star, ("n", 2), dims)
    for name, z in (("z_true", z_true), ("z_est", z_est), ("z_star", z_star)):
        check_shape("estimated_interaction", name, z, ("n",), dims)
    check_shape("estimated_interaction", "rule", rule, ())
    L_current = interaction_matrix(xy, z_est)
    L_desired = interaction_matrix(xy_star, z_star)
    Ls = jnp.stack(
        [
            interaction_matrix(xy, z_true),
            L_current,
            L_desired,
            interaction_matrix(xy, 0.5 * (z_star + z_est)),
            0.5 * (L_current + L_desired),
            interaction_matrix(xy, jnp.broadcast_to(jnp.asarray(z_const, xy.dtype), z_true.shape)),
        ]
    )
    onehot = jnp.arange(len(DEPTH_RULES)) == rule_index(rule)
    return jnp.sum(jnp.where(onehot[:, None, None], Ls, 0.0), axis=0)


def pinv_apply(
    L: Array, e: Array, *, rcond: float = 1e-6, damping: float = 0.0, method: str = "svd"
) -> Array:
    """``pinv(L) e`` (6,) for ``L`` (2n, 6), ``e`` (2n,).

    ``method="svd"``: :func:`pinv` (ViSP's thresholded SVD). ``method="normal"``:
    solve ``(L^T L + damping^2 I) u = L^T e`` by unrolled elimination, about 4x
    faster under ``vmap`` on CPU (no batched LAPACK call); it assumes ``L`` has
    full column rank (true for three or more non-collinear points), drops no
    singular value, and returns 0 where ``L^T L`` is singular.
    """
    dims = {}
    check_shape("pinv_apply", "L", L, ("2n", 6), dims)
    check_shape("pinv_apply", "e", e, ("2n",), dims)
    if method == "svd":
        return pinv(L, rcond=rcond, damping=damping) @ e
    if method != "normal":
        raise ValueError(f"method must be 'svd' or 'normal', got {method!r}")
    A = jnp.sum(L[:, :, None] * L[:, None, :], axis=0) + damping * damping * jnp.eye(6, dtype=L.dtype)
    u, _ = solve_small(A, jnp.sum(L * e[:, None], axis=0))
    return u


def pinv(L: Array, *, rcond: float = 1e-6, damping: float = 0.0) -> Array:
    """Pseudo-inverse (6, 2n) of ``L`` (2n, 6) by SVD (one-sided Jacobi,
    :func:`jaxservo._linalg.svd_small`: no LAPACK call, so safe to shard).

    Singular values below ``rcond`` times the largest are dropped (as ViSP's
    ``vpMatrix::pseudoInverse``). With ``damping > 0`` it is the damped least
    squares inverse ``V diag(s / (s^2 + damping^2)) U^T`` instead.
    """
    rows = check_shape("pinv", "L", L, (None, 6))[0]
    if rows < 6:
        raise ValueError(f"pinv: L must have shape (2n, 6) with 2n >= 6, got {jnp.shape(L)}")
    U, s, V = svd_small(L)
    keep = s > rcond * jnp.max(s)
    if damping > 0:
        inv = s / (s * s + damping * damping)
    else:
        inv = jnp.where(keep, 1.0 / jnp.where(keep, s, 1.0), 0.0)
    return (V * inv[None, :]) @ U.T


class Gain(NamedTuple):
    """Adaptive gain ``lambda(x) = (l0 - linf) exp(-l0' x / (l0 - linf)) + linf``
    (ViSP's ``vpAdaptiveGain``) of ``x = ||pinv(L_hat) e||_inf``. ``l0 = linf``
    gives a constant gain."""

    l0: Array | float
    linf: Array | float
    l0_slope: Array | float

    def __call__(self, x: Array) -> Array:
        span = jnp.asarray(self.l0 - self.linf)
        safe = jnp.where(span > 0, span, 1.0)
        return jnp.where(span > 0, span * jnp.exp(-self.l0_slope * x / safe), 0.0) + self.linf


def constant_gain(lam: Array | float) -> Gain:
    """A constant gain ``lambda`` [1/s] (``l0 = linf = lam``, no slope): the paper's P-type vision loop."""
    return Gain(lam, lam, 0.0)


def saturate(v: Array, *, v_max: float = 1.0, w_max: float = jnp.pi / 2) -> Array:
    """Scale the twist ``v`` (6,) uniformly so that no linear component exceeds
    ``v_max`` [m/s] and no angular one ``w_max`` [rad/s] (ViSP's
    ``vpRobot::saturateVelocities`` defaults: 1 m/s and 90 deg/s)."""
    check_shape("saturate", "v", v, (6,))
    limits = jnp.asarray([v_max] * 3 + [w_max] * 3, v.dtype)
    ratio = jnp.max(jnp.abs(v) / limits)
    return v / jnp.maximum(ratio, 1.0)


class ControllerState(NamedTuple):
    """State of :func:`ibvs_controller`: time since start [s] and the initial
    ``pinv(L_hat) e`` of the continuity term (6,)."""

    t: Array
    v0: Array


class Controller(NamedTuple):
    """A pure controller: ``state = init(L_hat, e)``; ``v, state = step(L_hat, e, state, dt)``."""

    init: callable
    step: callable


def ibvs_controller(
    gain: Gain,
    *,
    rcond: float = 1e-6,
    damping: float = 0.0,
    continuity_rate: float | None = None,
    v_max: float = 1.0,
    w_max: float = jnp.pi / 2,
    pinv_method: str = "svd",
) -> Controller:
    """``v_c = -lambda(x) pinv(L_hat) e``, saturated, with an optional continuity term.

    ``pinv_method``: see :func:`pinv_apply`.
    With ``continuity_rate = mu`` (Mansard and Chaumette), the twist starts from
    zero: ``v_c = -lambda (pinv(L_hat) e - exp(-mu t) pinv(L_hat(0)) e(0))``.
    """

    def raw(L_hat, e):
        dims = {}
        check_shape("ibvs_controller", "L_hat", L_hat, ("2n", 6), dims)
        check_shape("ibvs_controller", "e", e, ("2n",), dims)
        u = pinv_apply(L_hat, e, rcond=rcond, damping=damping, method=pinv_method)
        return u, gain(jnp.max(jnp.abs(u)))

    def init(L_hat, e):
        u, _ = raw(L_hat, e)
        return ControllerState(jnp.zeros((), e.dtype), u)

    def step(L_hat, e, state, dt):
        u, lam = raw(L_hat, e)
        if continuity_rate is not None:
            u = u - jnp.exp(-continuity_rate * state.t) * state.v0
        v = saturate(-lam * u, v_max=v_max, w_max=w_max)
        return v, ControllerState(state.t + dt, state.v0)

    return Controller(init, step)
