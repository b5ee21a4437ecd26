"""Brown-Conrady lens distortion, OpenCV's model (docs/model.md section 1).

On normalized image coordinates ``xy = (x, y)`` (the pinhole's ``(X / Z, Y / Z)``),
with ``r2 = x^2 + y^2``, :func:`distort` is OpenCV's formula (``cv2.projectPoints``)::

    radial = (1 + k1 r2 + k2 r2^2 + k3 r2^3) / (1 + k4 r2 + k5 r2^2 + k6 r2^3)
    x_d = x radial + 2 p1 x y + p2 (r2 + 2 x^2)
    y_d = y radial + p1 (r2 + 2 y^2) + 2 p2 x y

:func:`undistort` inverts it by a fixed number of Newton steps on this 2 x 2
system and says where it converged; its derivatives come from the implicit
function theorem at the solution, not from the iterations.

Everything is written on scalars (the two coordinates separately), so it
broadcasts over leading axes and ``vmap`` keeps it element-wise; the library
never calls ``jit``.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from jaxservo._checks import check_shape
from jaxservo.lens_config import LensConfig as LensConfig  # re-exported: its old home

Array = jax.Array

#: The coefficients in OpenCV's ``distCoeffs`` order.
COEFFICIENTS = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")

#: Default Newton steps of :func:`undistort`, from ``xy_d``. Measured on the
#: strong barrel lens of tests/test_distortion.py (k1 = -0.4, k2 = 0.2,
#: p1 = 1e-3, p2 = -1e-3, k3 = -0.05; its profile folds over at r = 1.356, whose
#: image is r_d = 0.854) with the residual tolerance below: at the FLEA3
#: intrinsics (65 x 53 pixels over the whole image, corners included, r_d up to
#: 0.36) every point converges after 3 steps in float64 (after 2 steps the
#: round trip is still 2.4e-5 px off) and 2 in float32; on 64 points round
#: circles of r_d = (0.3, 0.5, 0.7, 0.8, 0.9, 0.95, 0.99) x 0.854 (a wider
#: field of view) float64 needs (3, 4, 4, 4, 5, 5, 8) steps, float32
#: (2, 2, 3, 3, 3, 4, 6). Six steps cover 0.95 of the fold's image in float64
#: with one step of margin; closer to the fold Newton slows down (the Jacobian
#: becomes singular there) and ``converged`` says so.
UNDISTORT_ITERATIONS = 6
#: :func:`undistort`'s residual tolerance, in units of ``eps (1 + |xy_d|)``: once
#: converged the residual measured above is at most 0.6 of them (float64 and
#: float32, mild, strong and rational lenses).
UNDISTORT_TOL_ULPS = 8.0


@dataclasses.dataclass(frozen=True)
class Distortion:
    """Brown-Conrady distortion coefficients (OpenCV's model and order), a frozen pytree.

    Radial ``k1, k2, k3``, tangential ``p1, p2``, and the rational model's
    denominator ``k4, k5, k6`` (OpenCV's ``CALIB_RATIONAL_MODEL``); all are
    dimensionless traced leaves (normalized coordinates), so cameras with
    different lenses can be ``vmap``-ed over and differentiated. OpenCV's thin
    prism and tilt terms are not modelled. See :func:`distort`.
    """

    k1: Array | float
    k2: Array | float
    p1: Array | float
    p2: Array | float
    k3: Array | float = 0.0
    k4: Array | float = 0.0
    k5: Array | float = 0.0
    k6: Array | float = 0.0

    @classmethod
    def from_opencv(cls, coeffs) -> Distortion:
        """From OpenCV's ``distCoeffs``: 4, 5 or 8 numbers ``(k1, k2, p1, p2[, k3[, k4,
        k5, k6]])`` in any shape with that many elements; missing ones are 0. A JAX
        array keeps its dtype (and may be traced); anything else gives Python floats,
        which take the dtype of the camera they meet."""
        if isinstance(coeffs, jax.Array):
            c = jnp.reshape(coeffs, (-1,))
            values = [c[i] for i in range(c.shape[0])]
        else:
            values = [float(v) for v in np.asarray(coeffs, np.float64).reshape(-1)]
        if len(values) not in (4, 5, 8):
            raise ValueError(
                f"Distortion.from_opencv: coeffs must have 4, 5 or 8 elements, got {len(values)}"
            )
        return cls(*values)

    def to_opencv(self) -> np.ndarray:
        """OpenCV's ``distCoeffs``, the 8 coefficients in :data:`COEFFICIENTS` order as a
        float64 NumPy array (8,) (``(..., 8)`` for a batch of lenses)."""
        values = np.broadcast_arrays(*(np.asarray(getattr(self, n), np.float64) for n in COEFFICIENTS))
        return np.stack(values, axis=-1)

    def astype(self, dtype) -> Distortion:
        """The same lens with its coefficients cast to ``dtype``."""
        return Distortion(*(jnp.asarray(getattr(self, n), dtype) for n in COEFFICIENTS))


jax.tree_util.register_dataclass(Distortion, data_fields=list(COEFFICIENTS), meta_fields=[])


def _distort_scalar(dist: Distortion, x, y):
    """:func:`distort` on the coordinate arrays ``x``, ``y`` (...): ``(x_d, y_d)``."""
    x2, y2, xy = x * x, y * y, x * y
    r2 = x2 + y2
    num = 1.0 + r2 * (dist.k1 + r2 * (dist.k2 + r2 * dist.k3))
    den = 1.0 + r2 * (dist.k4 + r2 * (dist.k5 + r2 * dist.k6))
    radial = num / den
    x_d = x * radial + 2.0 * dist.p1 * xy + dist.p2 * (r2 + 2.0 * x2)
    y_d = y * radial + dist.p1 * (r2 + 2.0 * y2) + 2.0 * dist.p2 * xy
    return x_d, y_d


def _jacobian_scalar(dist: Distortion, x, y):
    """The 2 x 2 Jacobian of :func:`distort` at ``(x, y)``, closed form, as its entries
    ``(a, b, c, d) = (dx_d/dx, dx_d/dy, dy_d/dx, dy_d/dy)`` (here ``b = c``)."""
    x2, y2, xy = x * x, y * y, x * y
    r2 = x2 + y2
    num = 1.0 + r2 * (dist.k1 + r2 * (dist.k2 + r2 * dist.k3))
    den = 1.0 + r2 * (dist.k4 + r2 * (dist.k5 + r2 * dist.k6))
    dnum = dist.k1 + r2 * (2.0 * dist.k2 + r2 * 3.0 * dist.k3)  # d num / d r2
    dden = dist.k4 + r2 * (2.0 * dist.k5 + r2 * 3.0 * dist.k6)
    radial = num / den
    dradial = (dnum - radial * dden) / den  # d radial / d r2
    a = radial + 2.0 * x2 * dradial + 2.0 * dist.p1 * y + 6.0 * dist.p2 * x
    b = 2.0 * xy * dradial + 2.0 * dist.p1 * x + 2.0 * dist.p2 * y
    d = radial + 2.0 * y2 * dradial + 6.0 * dist.p1 * y + 2.0 * dist.p2 * x
    return a, b, b, d


def distort(dist: Distortion, xy: Array) -> Array:
    """Distort normalized coordinates ``xy`` (..., 2) -> ``xy_d`` (..., 2), both in the
    camera's normalized image plane (dimensionless), by OpenCV's Brown-Conrady
    formula (``cv2.projectPoints`` before ``K``; docs/model.md section 1): with
    ``r2 = x^2 + y^2``, ``radial = (1 + k1 r2 + k2 r2^2 + k3 r2^3) / (1 + k4 r2 +
    k5 r2^2 + k6 r2^3)``, ``x_d = x radial + 2 p1 x y + p2 (r2 + 2 x^2)``,
    ``y_d = y radial + p1 (r2 + 2 y^2) + 2 p2 x y``."""
    check_shape("distort", "xy", xy, (..., 2))
    x_d, y_d = _distort_scalar(dist, xy[..., 0], xy[..., 1])
    return jnp.stack([x_d, y_d], axis=-1)


def _newton(dist: Distortion, x_d, y_d, iterations: int):
    """Newton on ``distort(x, y) = (x_d, y_d)`` from ``(x_d, y_d)``; a step that meets a
    singular Jacobian or leaves the finite numbers is not taken."""
    tiny = jnp.finfo(jnp.result_type(x_d)).tiny

    def body(_, carry):
        x, y = carry
        fx, fy = _distort_scalar(dist, x, y)
        rx, ry = fx - x_d, fy - y_d
        a, b, c, d = _jacobian_scalar(dist, x, y)
        det = a * d - b * c
        ok = jnp.abs(det) > tiny
        inv = 1.0 / jnp.where(ok, det, 1.0)
        x_new = x - (d * rx - b * ry) * inv
        y_new = y - (a * ry - c * rx) * inv
        step = ok & jnp.isfinite(x_new) & jnp.isfinite(y_new)
        return jnp.where(step, x_new, x), jnp.where(step, y_new, y)

    return jax.lax.fori_loop(0, iterations, body, (x_d, y_d))


def _converged(dist: Distortion, x, y, x_d, y_d):
    """The residual is below :data:`UNDISTORT_TOL_ULPS` ``eps (1 + |xy_d|)`` and the
    Jacobian's determinant is positive (locally invertible, not folded over)."""
    eps = jnp.finfo(jnp.result_type(x_d)).eps
    fx, fy = _distort_scalar(dist, x, y)
    tol = UNDISTORT_TOL_ULPS * eps * (1.0 + jnp.sqrt(x_d * x_d + y_d * y_d))
    a, b, c, d = _jacobian_scalar(dist, x, y)
    det = a * d - b * c
    return (jnp.abs(fx - x_d) <= tol) & (jnp.abs(fy - y_d) <= tol) & (det > 0) & jnp.isfinite(det)


def _inputs_ok(dist: Distortion, x_d, y_d):
    ok = jnp.isfinite(x_d) & jnp.isfinite(y_d)
    for name in COEFFICIENTS:
        ok = ok & jnp.isfinite(getattr(dist, name))
    return ok


def _sanitize(dist: Distortion, x_d, y_d):
    """Non-finite input replaced by zeros (a pinhole at the centre): ``(dist, x_d, y_d, ok)``."""
    ok = _inputs_ok(dist, x_d, y_d)
    clean = lambda t: jnp.where(ok, t, jnp.zeros_like(t))  # noqa: E731
    return jax.tree_util.tree_map(clean, dist), clean(x_d), clean(y_d), ok


@partial(jax.custom_jvp, nondiff_argnums=(3,))
def _undistort(dist: Distortion, x_d, y_d, iterations: int):
    dist_c, xd_c, yd_c, ok = _sanitize(dist, x_d, y_d)
    x, y = _newton(dist_c, xd_c, yd_c, iterations)
    conv = ok & _converged(dist_c, x, y, xd_c, yd_c)
    return x, y, conv


@_undistort.defjvp
def _undistort_jvp(iterations, primals, tangents):
    # Implicit function theorem on F(xy, xy_d, dist) = distort(dist, xy) - xy_d = 0:
    # d xy = J^-1 (d xy_d - (d distort / d dist) d dist), zero where not converged.
    dist, x_d, y_d = primals
    ddist, dx_d, dy_d = tangents
    x, y, conv = _undistort(dist, x_d, y_d, iterations)
    dist_c, _, _, _ = _sanitize(dist, x_d, y_d)
    ddist_c = jax.tree_util.tree_map(lambda t: jnp.where(conv, t, jnp.zeros_like(t)), ddist)
    _, (gx, gy) = jax.jvp(lambda dd: _distort_scalar(dd, x, y), (dist_c,), (ddist_c,))
    a, b, c, d = _jacobian_scalar(dist_c, x, y)
    det = a * d - b * c
    inv = 1.0 / jnp.where(conv, det, 1.0)
    zero = jnp.zeros_like(x)
    rx = jnp.where(conv, dx_d - gx, zero)
    ry = jnp.where(conv, dy_d - gy, zero)
    dx = jnp.where(conv, (d * rx - b * ry) * inv, zero)
    dy = jnp.where(conv, (a * ry - c * rx) * inv, zero)
    return (x, y, conv), (dx, dy, np.zeros(conv.shape, jax.dtypes.float0))


def undistort(dist: Distortion, xy_d: Array, iterations: int = UNDISTORT_ITERATIONS) -> tuple[Array, Array]:
    """Invert :func:`distort`: distorted normalized coordinates ``xy_d`` (..., 2) ->
    ``(xy (..., 2), converged (...) bool)``.

    ``iterations`` Newton steps on the 2 x 2 system from ``xy = xy_d`` (closed-form
    Jacobian; default :data:`UNDISTORT_ITERATIONS`). ``converged``: the residual
    ``|distort(xy) - xy_d|`` (each coordinate) is at most :data:`UNDISTORT_TOL_ULPS`
    ``eps (1 + |xy_d|)`` and ``det(d distort / d xy) > 0`` there. A lens that folds
    over (the radial profile turns back beyond some radius) has no such ``xy`` for
    points beyond the fold's image: there, and for non-finite input, ``converged``
    is False and ``xy`` is finite (the last iterate; zeros for non-finite input).

    Derivatives (w.r.t. ``xy_d`` and the coefficients) are the implicit function
    theorem's at the solution, ``d xy = J^-1 (d xy_d - (d distort / d dist) d dist)``,
    and zero where not converged.
    """
    check_shape("undistort", "xy_d", xy_d, (..., 2))
    x, y, conv = _undistort(dist, xy_d[..., 0], xy_d[..., 1], iterations)
    return jnp.stack([x, y], axis=-1), conv
