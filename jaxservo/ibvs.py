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

from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp

from jaxservo._checks import check_shape
from jaxservo._linalg import pinv_small, pinv_solve, solve_small, svd_small
from jaxservo.rules import DEPTH_RULES, DEPTH_SOURCES, INTERACTION_FORMS, LEGACY_RULES, rule_pair

Array = jax.Array


def _name_index(kind: str, names: tuple[str, ...], value) -> Array:
    if isinstance(value, str):
        if value not in names:
            raise ValueError(f"{kind} must be one of {names}, got {value!r}")
        return jnp.asarray(names.index(value), jnp.int32)
    return jnp.asarray(value, jnp.int32)


def form_index(form: str | int | Array) -> Array:
    """The index of an interaction form (a name of :data:`INTERACTION_FORMS`;
    ints and arrays pass through)."""
    return _name_index("interaction", INTERACTION_FORMS, form)


def source_index(source: str | int | Array) -> Array:
    """The index of a depth source (a name of :data:`DEPTH_SOURCES`; ints and
    arrays pass through)."""
    return _name_index("depth_source", DEPTH_SOURCES, source)


def rule_indices(rule: str | int | Array) -> tuple[Array, Array]:
    """The ``(form, source)`` indices of a legacy rule, a name or an index into
    :data:`DEPTH_RULES` (which may be traced)."""
    if isinstance(rule, str):
        form, source = rule_pair(rule)
        return form_index(form), source_index(source)
    pairs = [LEGACY_RULES[r] for r in DEPTH_RULES]
    forms = jnp.asarray([INTERACTION_FORMS.index(f) for f, _ in pairs], jnp.int32)
    sources = jnp.asarray([DEPTH_SOURCES.index(s) for _, s in pairs], jnp.int32)
    i = jnp.asarray(rule, jnp.int32)
    return forms[i], sources[i]


def rule_index(rule: str | int | Array) -> Array:
    """The index of a legacy rule name in :data:`DEPTH_RULES` (ints pass through; deprecated)."""
    return _name_index("depth rule", DEPTH_RULES, rule)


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


def depths_of(source: str | int | Array, *, z_true: Array, z_est: Array, z_const: Array | float) -> Array:
    """The depths ``Z`` (n,) [m] of a depth source (:data:`DEPTH_SOURCES`; may be
    traced): the simulator's ``z_true``, the estimate ``z_est``, or ``z_const``
    for every point."""
    dims = {}
    check_shape("depths_of", "z_true", z_true, ("n",), dims)
    check_shape("depths_of", "z_est", z_est, ("n",), dims)
    i = source_index(source)
    check_shape("depths_of", "source", i, ())
    z_c = jnp.broadcast_to(jnp.asarray(z_const, z_true.dtype), z_true.shape)
    return jnp.where(i == 0, z_true, jnp.where(i == 1, z_est, z_c))


def interaction_estimate(
    form: str | int | Array,
    xy: Array,
    xy_star: Array,
    Z: Array,
    z_star: Array,
    L_first: Array | None = None,
) -> Array:
    """``L_hat`` (2n, 6) of an interaction form (:data:`INTERACTION_FORMS`) at the
    features ``xy`` (n, 2), the desired ones ``xy_star`` (n, 2), the depths ``Z``
    (n,) of the depth source and the desired depths ``z_star`` (n,) [m].

    ``form`` may be traced (an index), so a batch can mix forms under ``vmap``.
    ``L_first`` (2n, 6) is the ``constant`` form's matrix (the first frame's
    ``L(s(0), Z(0))``; the simulators keep it); without it the ``constant`` form
    is ``current``.
    """
    dims = {}
    check_shape("interaction_estimate", "xy", xy, ("n", 2), dims)
    check_shape("interaction_estimate", "xy_star", xy_star, ("n", 2), dims)
    check_shape("interaction_estimate", "Z", Z, ("n",), dims)
    check_shape("interaction_estimate", "z_star", z_star, ("n",), dims)
    i = form_index(form)
    check_shape("interaction_estimate", "form", i, ())
    L_first = interaction_matrix(xy, Z) if L_first is None else L_first
    check_shape("interaction_estimate", "L_first", L_first, (2 * xy.shape[0], 6))
    # Two matrices, not one per form: L(s, Z_s) with Z_s = Z, or (z* + Z) / 2
    # for "paper", and L(s*, z*); "mean" halves each (exact, so it is the same
    # value as (L + L*) / 2).
    k = {f: INTERACTION_FORMS.index(f) for f in INTERACTION_FORMS}
    L_s = interaction_matrix(xy, jnp.where(i == k["paper"], 0.5 * (z_star + Z), Z))
    L_d = interaction_matrix(xy_star, z_star)
    L_hat = jnp.where(i == k["mean"], 0.5 * L_s + 0.5 * L_d, L_s)
    L_hat = jnp.where(i == k["desired"], L_d, L_hat)
    return jnp.where(i == k["constant"], L_first, L_hat)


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
    """``L_hat`` (2n, 6) under a legacy depth rule (:data:`LEGACY_RULES`; a name or
    a traced index into :data:`DEPTH_RULES`): :func:`interaction_estimate` of
    the rule's form at the depths of its source (:func:`depths_of`).
    Deprecated: use those two."""
    dims = {}
    check_shape("estimated_interaction", "xy", xy, ("n", 2), dims)
    for name, z in (("z_true", z_true), ("z_est", z_est), ("z_star", z_star)):
        check_shape("estimated_interaction", name, z, ("n",), dims)
    check_shape("estimated_interaction", "rule", rule, ())
    form, source = rule_indices(rule)
    Z = depths_of(source, z_true=z_true, z_est=z_est, z_const=z_const)
    return interaction_estimate(form, xy, xy_star, Z, z_star)


def pinv_apply(
    L: Array, e: Array, *, rcond: float = 1e-6, damping: float = 0.0, method: str = "svd"
) -> Array:
    """``pinv(L) e`` (6,) for ``L`` (2n, 6), ``e`` (2n,).

    ``method="svd"``: ``pinv(L) e`` of :func:`pinv` (ViSP's thresholded SVD),
    computed by :func:`jaxservo._linalg.pinv_solve`: Householder QR where it
    certifies that no singular value falls under ``rcond`` times the largest
    (then the two are the same least-squares solution), the Jacobi SVD
    elsewhere, and under ``vmap`` only for the elements that need it; about 35x
    the SVD's rate on CPU. ``method="normal"``: solve ``(L^T L + damping^2 I) u
    = L^T e`` by unrolled elimination; it assumes ``L`` has full column rank
    (true for three or more non-collinear points), drops no singular value, and
    returns 0 where ``L^T L`` is singular.
    """
    dims = {}
    check_shape("pinv_apply", "L", L, ("2n", 6), dims)
    check_shape("pinv_apply", "e", e, ("2n",), dims)
    if method == "svd":
        if damping > 0:
            return pinv(L, rcond=rcond, damping=damping) @ e
        return pinv_solve(L, e, rcond=rcond)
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
    if damping <= 0:
        return pinv_small(L, rcond=rcond)
    U, s, V = svd_small(L)
    inv = s / (s * s + damping * damping)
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
    r = jnp.abs(v) / limits
    # The largest ratio by index, not jnp.max: max's gradient divides by the
    # number of entries equal to the max, which a rematerialised (jax.checkpoint)
    # and vmapped backward pass can recompute as zero (0/0 in the gradient with
    # respect to traced limits where they do not bind; seen with tuned v_max).
    ratio = r[jnp.argmax(r)]
    return v / jnp.maximum(ratio, 1.0)


class ControllerState(NamedTuple):
    """State of :func:`ibvs_controller`: time since start [s] and the initial
    ``pinv(L_hat) e`` of the continuity term (6,)."""

    t: Array
    v0: Array


class ControllerInit(Protocol):
    """``state = init(L_hat, e)``: the controller's state from the first frame's
    ``L_hat`` (2n, 6) and error ``e`` (2n,)."""

    def __call__(self, L_hat: Array, e: Array) -> Any: ...


class ControllerStep(Protocol):
    """``v_c, state = step(L_hat, e, state, dt)``: the camera twist (6,) [m/s,
    rad/s] of this frame and the next state; ``dt`` [s] is the frame period."""

    def __call__(self, L_hat: Array, e: Array, state: Any, dt: float) -> tuple[Array, Any]: ...


class Controller(NamedTuple):
    """A pure controller (the optax ``GradientTransformation`` shape): a pair of
    functions with the state a pytree (a NamedTuple), so it ``jit``s, ``vmap``s
    and ``scan``s."""

    init: ControllerInit
    step: ControllerStep


class ControllerFactory(Protocol):
    """The hook of :class:`jaxservo.VisionSettings`: builds a control law from
    the episode's gain and continuity rate ``mu`` (None: no continuity term)
    and the vision settings. It must be hashable (a module-level function): it
    shapes the compiled program."""

    def __call__(self, gain: Gain, settings: Any, mu: Array | None) -> Controller: ...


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


def make_controller(gain: Gain, settings, mu: Array | float | None = None) -> Controller:
    """The control law of the vision settings ``settings``
    (:class:`jaxservo.VisionSettings`) for the episode's ``gain`` and continuity
    rate ``mu`` [1/s] (None: none): ``settings.controller(gain, settings, mu)``
    (a :class:`ControllerFactory`), or by default :func:`ibvs_controller` with
    the settings' ``rcond``, ``v_max``, ``w_max`` and ``pinv_method``."""
    if settings.controller is not None:
        return settings.controller(gain, settings, mu)
    return ibvs_controller(
        gain,
        rcond=settings.rcond,
        continuity_rate=mu,
        v_max=settings.v_max,
        w_max=settings.w_max,
        pinv_method=settings.pinv_method,
    )
