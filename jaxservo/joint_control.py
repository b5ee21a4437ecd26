"""The inner joint loop of Fig. 5: a PI joint-velocity controller in torque mode
with gravity compensation, torque limits and anti-windup.

``tau = b(q, qdot) + K_p (qdot_d - qdot) + K_i integral(qdot_d - qdot) dt``,
clipped to ``[-tau_max, tau_max]`` [N m], where ``b`` is MuJoCo's bias force
``qfrc_bias`` (gravity plus Coriolis and centrifugal terms; at the servo's low
speeds it is the gravity torque ``g(q)`` of docs/model.md section 2).
Anti-windup by conditional integration: where a joint saturates and its error
pushes further into the limit, its integral is held.

The functions are written on the array API shared by ``jax.numpy`` and NumPy
(``xp``), so the MuJoCo C cross-check runs the same law.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from jaxservo._checks import check_shape


class PIGains(NamedTuple):
    """Per-joint gains: ``kp`` [N m s/rad], ``ki`` [N m/rad], each (nv,)."""

    kp: object
    ki: object


class PIState(NamedTuple):
    """The integral of the velocity error [rad], (nv,)."""

    integral: object


def pi_init(nv: int, dtype=None, xp=jnp) -> PIState:
    return PIState(xp.zeros((nv,), dtype=dtype))


def pi_torque(gains: PIGains, state: PIState, qd_ref, qd, bias, tau_max, dt, xp=jnp):
    """One step of the PI law. All vectors (nv,) (checked, with ``xp = jax.numpy``).
    Returns ``(tau, state, excess)``.

    ``dt`` [s] is the physics step; ``excess`` (nv,) is the commanded torque beyond
    the limit, ``tau_raw - tau`` [N m] (nonzero where a joint saturates).
    """
    if xp is jnp:  # at trace time; the NumPy path (the C loop, 1 kHz) is not slowed down
        dims = {}
        for name, x in (("qd_ref", qd_ref), ("qd", qd), ("bias", bias), ("state.integral", state.integral)):
            check_shape("pi_torque", name, x, ("nv",), dims)
    e = qd_ref - qd
    integral = state.integral + e * dt
    tau_raw = bias + gains.kp * e + gains.ki * integral
    tau = xp.clip(tau_raw, -tau_max, tau_max)
    excess = tau_raw - tau
    windup = (excess != 0) & (e * excess > 0)
    return tau, PIState(xp.where(windup, state.integral, integral)), excess
