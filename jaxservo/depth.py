"""Depth of feature points from a known geometric model (paper section III).

Three points on a face with known pairwise distances ``(d12, d13, d23)`` and
rays ``m_i = (X_i, Y_i, 1)`` satisfy ``p_i = z_i m_i`` and equations (17)-(19),
``g_ij(z) = |z_i m_i - z_j m_j|^2 - d_ij^2 = 0``. They are evaluated in this
difference form (not expanded), which keeps float32 accurate.

All solvers are written for one problem and batched by the caller with
``jax.vmap``; they never return NaN: bad input yields ``valid = False`` and
finite numbers, with finite gradients. Depths are differentiable with respect
to the pixels, the intrinsics and the distances by the implicit function
theorem (:func:`implicit_root`, a ``jax.custom_jvp``), not by unrolling the
iterations.

Shapes are checked when a function is traced (a ``ValueError`` names the
argument); values are checked in the traced program and give ``valid = False``:
non-finite pixels or distances, intrinsics that are not finite or have
``fx, fy <= 0``, pixels far outside the image (:data:`MAX_OUTSIDE`), and, for
the four vertices of a face, pixels whose labels do not follow the model's
(the quadrilateral 1 -> 2 -> 4 -> 3 is not convex).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxservo._checks import check_shape
from jaxservo._linalg import safe_norm, solve_small
from jaxservo.camera import Camera, project, ray
from jaxservo.geometry import FACE_PAIRS, TRIPLET_123, TRIPLET_124, Rectangle
from jaxservo.p3p import p3p_candidates_scalar

Array = jax.Array

_TRIPLET_PAIRS = ((0, 1), (0, 2), (1, 2))
#: Default number of Newton iterations from the closed-form candidates.
NEWTON_ITERATIONS = 2
#: Default number of Newton iterations from the paper's naive start.
NAIVE_ITERATIONS = 50
#: Default number of Levenberg-Marquardt iterations of the face refinement.
FACE_ITERATIONS = 20
#: Exact Newton steps on the least-squares gradient that finish the face refinement.
NEWTON_POLISH = 2
#: Default ``label_tol_px`` of :func:`depth_from_face` [px]: how far a vertex may
#: bend its corner of the quadrilateral 1 -> 2 -> 4 -> 3 the wrong way (rounding
#: and about 1 px of noise on a nearly edge-on face) before the labels are taken
#: to disagree with the model.
LABEL_TOL_PX = 3.0
#: Pixels more than this many image sizes beyond the image's border (u below
#: ``-0.5 - MAX_OUTSIDE * width`` or above ``width - 0.5 + MAX_OUTSIDE * width``,
#: v likewise with ``height``) make a depth result invalid: they are garbage, or
#: points near the camera's plane (``project`` clamps depths behind it to 1e-9 m,
#: giving pixels of order 1e12). The margin is wide on purpose: the solvers also
#: answer synthetic problems whose points no real image holds, such as the
#: paper's Table I, whose first point lies 13.6 image widths right of the FLEA3's
#: image (83 deg off the axis); 16 image sizes is 85 deg off the axis for the
#: FLEA3. Vertices merely outside the image are the caller's to mask
#: (``visible``, :func:`jaxservo.in_view`).
MAX_OUTSIDE = 16.0


class DepthResult(NamedTuple):
    """A depth estimate for n points and the candidates it was chosen from.

    Attributes:
      z: (n,) depths along the optical axis [m] (0 where nothing finite exists).
      p_c: (n, 3) points in the camera frame [m], ``p_c = z m``.
      valid: () bool, the estimate is trustworthy (see each solver).
      residual: () max over point pairs of ``| |p_i - p_j| - d_ij |`` [m].
      iterations: () int32, iterations taken by the chosen candidate.
      candidates: (K, n) candidate depths [m].
      candidate_valid: (K,) bool; triplets: the candidate converged to an exact
        root with positive depths; faces: the candidate (possibly an unpolished
        closed-form start, when rounded pixels leave no exact root) has positive depths.
    """

    z: Array
    p_c: Array
    valid: Array
    residual: Array
    iterations: Array
    candidates: Array
    candidate_valid: Array


class TwoTripletResult(NamedTuple):
    """The paper's two-triplet procedure (Tables VII-VIII).

    Attributes:
      result: the combined estimate of the four vertices (vertices 1 and 2 averaged).
      z_123: (3,) depths of vertices 1, 2, 3 from triplet (1, 2, 3) [m].
      z_124: (3,) depths of vertices 1, 2, 4 from triplet (1, 2, 4) [m].
      difference: (2,) ``|z_123 - z_124|`` for vertices 1 and 2 [m] (Table VIII).
      relative_difference: (2,) the same divided by the averaged depth.
    """

    result: DepthResult
    z_123: Array
    z_124: Array
    difference: Array
    relative_difference: Array


# --------------------------------------------------------------------------
# Implicit differentiation.


@partial(jax.custom_jvp, nondiff_argnums=(0,))
def implicit_root(F, z_star: Array, theta, active: Array) -> Array:
    """Return ``z_star``, a root of ``F(z, theta) = 0`` (n equations in n unknowns),
    differentiated by the implicit function theorem:
    ``dz = -(dF/dz)^-1 (dF/dtheta) dtheta``.

    ``z_star`` carries no derivative (compute it under ``stop_gradient``).
    Where ``active <= 0.5`` or ``dF/dz`` is singular the derivative is zero.
    ``F`` must be a module-level function (it is a static argument).
    """
    del F, theta, active
    return z_star


@implicit_root.defjvp
def _implicit_root_jvp(F, primals, tangents):
    z_star, theta, active = primals
    _, theta_dot, _ = tangents
    Fz = jax.jacfwd(F)(z_star, theta)
    _, Ft = jax.jvp(lambda th: F(z_star, th), (theta,), (theta_dot,))
    dz, ok = solve_small(Fz, -Ft)
    ok = ok & (active > 0.5)
    return z_star, jnp.where(ok, dz, jnp.zeros_like(dz))


# --------------------------------------------------------------------------
# Equations (17)-(19) and the paper's Newton iteration.


def _pair_diffs(z: Array, m: Array, pairs) -> Array:
    """(len(pairs), 3) differences ``z_i m_i - z_j m_j`` (static slices, no gathers)."""
    p = z[:, None] * m
    return jnp.stack([p[i] - p[j] for i, j in pairs])


def _scalar_pair_stats(z, rows, d):
    """Scalar-form (17)-(19) at ``z``: ``g_ij``, ``|p_i - p_j|`` and ``|p_i| + |p_j|``."""
    p = [tuple(z[i] * rows[i][k] for k in range(3)) for i in range(3)]
    norms = [jnp.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]) for q in p]
    out = []
    for n, (i, j) in enumerate(_TRIPLET_PAIRS):
        dd = [p[i][k] - p[j][k] for k in range(3)]
        sq = dd[0] * dd[0] + dd[1] * dd[1] + dd[2] * dd[2]
        out.append((sq - d[n] * d[n], jnp.sqrt(sq), norms[i] + norms[j]))
    return out


def triplet_equations(z: Array, theta) -> Array:
    """Equations (17)-(19), (3,): ``|z_i m_i - z_j m_j|^2 - d_ij^2``; ``theta = (m, d)``."""
    m, d = theta
    diff = _pair_diffs(z, m, _TRIPLET_PAIRS)
    return jnp.sum(diff * diff, axis=-1) - d * d


def distance_residual(z: Array, m: Array, d: Array, pairs) -> Array:
    """Signed distance errors ``|z_i m_i - z_j m_j| - d_ij`` [m] for ``pairs``."""
    return safe_norm(_pair_diffs(z, m, pairs), axis=-1) - d


def _newton_step(z, rows, d2, tiny):
    """One Newton step on (17)-(19) in scalar form; the Jacobian has the pattern
    ``[[a, b, 0], [c, 0, e], [0, f, h]]`` (``dg_ij/dz_i = 2 (p_i - p_j).m_i``,
    ``dg_ij/dz_j = -2 (p_i - p_j).m_j``) and is solved by Cramer's rule."""
    p = [tuple(z[i] * rows[i][k] for k in range(3)) for i in range(3)]
    diffs = [tuple(p[i][k] - p[j][k] for k in range(3)) for i, j in _TRIPLET_PAIRS]
    dot = lambda u, v: u[0] * v[0] + u[1] * v[1] + u[2] * v[2]  # noqa: E731
    r0, r1, r2 = (d2[n] - dot(diffs[n], diffs[n]) for n in range(3))  # -g
    a, b = 2 * dot(diffs[0], rows[0]), -2 * dot(diffs[0], rows[1])
    c, e = 2 * dot(diffs[1], rows[0]), -2 * dot(diffs[1], rows[2])
    f, h = 2 * dot(diffs[2], rows[1]), -2 * dot(diffs[2], rows[2])
    det = -a * e * f - b * c * h
    size = jnp.maximum(jnp.maximum(jnp.abs(a) + jnp.abs(b), jnp.abs(c) + jnp.abs(e)), jnp.abs(f) + jnp.abs(h))
    ok = jnp.abs(det) > 64 * jnp.finfo(det.dtype).eps * size**3 + tiny
    inv = 1.0 / jnp.where(ok, det, 1.0)
    dz = (
        (-r0 * e * f - b * r1 * h + b * e * r2) * inv,
        (a * r1 * h - a * e * r2 - r0 * c * h) * inv,
        (-a * r1 * f - b * c * r2 + r0 * c * f) * inv,
    )
    return dz, ok


def _newton_scalar(zs, rows, d, iterations: int):
    """:func:`newton_triplet` on scalars: ``zs`` 3 depths, ``rows`` 3 ray 3-tuples,
    ``d`` 3 distances. Returns ``(zs, converged, residual, used)``, all scalars."""
    dtype = jnp.result_type(rows[0][0])
    tiny = jnp.finfo(dtype).tiny
    eps = jnp.finfo(dtype).eps
    d2 = [d[n] * d[n] for n in range(3)]

    def body(_, carry):
        zs, used = carry
        dz, ok = _newton_step(zs, rows, d2, tiny)
        z_new = [zs[i] + dz[i] for i in range(3)]
        step = ok & jnp.isfinite(z_new[0] + z_new[1] + z_new[2])
        moved = jnp.abs(dz[0]) + jnp.abs(dz[1]) + jnp.abs(dz[2]) > 16 * eps * (
            jnp.abs(zs[0]) + jnp.abs(zs[1]) + jnp.abs(zs[2])
        )
        zs = tuple(jnp.where(step, z_new[i], zs[i]) for i in range(3))
        return zs, used + (step & moved).astype(jnp.int32)

    carry = (tuple(zs), jnp.zeros((), jnp.int32))
    if iterations <= 8:
        for it in range(iterations):
            carry = body(it, carry)
    else:
        carry = jax.lax.fori_loop(0, iterations, body, carry)
    zs, used = carry
    converged = jnp.isfinite(zs[0] + zs[1] + zs[2])
    res = jnp.zeros((), dtype)
    for n, (g, dist, size) in enumerate(_scalar_pair_stats(zs, rows, d)):
        # |g| = | |p_i - p_j| - d | (|p_i - p_j| + d): a distance error of at most
        # 32 eps (|p_i| + |p_j| + d), the rounding floor of the difference form.
        converged = converged & (jnp.abs(g) <= 64 * eps * d[n] * (size + d[n]))
        res = jnp.maximum(res, jnp.abs(dist - d[n]))
    return zs, converged, res, used


def newton_triplet(z0: Array, m: Array, d: Array, iterations: int):
    """The paper's iterative solution: Newton on (17)-(19) from ``z0`` (3,).

    Runs a fixed number of ``iterations`` (unrolled up to 8). Converged means
    ``|g_ij| <= 64 eps d_ij (|p_i| + |p_j| + d_ij)`` for all three equations, a
    distance error of at most ``32 eps (|p_i| + |p_j| + d_ij)`` (float32, a 2 cm
    side at 0.5 m: 4 um). Returns ``(z (3,), converged (), residual (),
    iterations_used ())``: ``residual`` is ``max | |p_i - p_j| - d_ij |`` [m];
    ``iterations_used`` counts steps that still moved the depths by more than a
    few ulps.
    """
    check_shape("newton_triplet", "z0", z0, (3,))
    check_shape("newton_triplet", "m", m, (3, 3))
    check_shape("newton_triplet", "d", d, (3,))
    rows = [tuple(m[i, k] for k in range(3)) for i in range(3)]
    zs, conv, res, used = _newton_scalar([z0[0], z0[1], z0[2]], rows, [d[0], d[1], d[2]], iterations)
    return jnp.stack(zs), conv, res, used


# --------------------------------------------------------------------------
# Input checks.


def _sanitize_rays(m: Array, d: Array, visible: Array | None):
    """Replace non-finite input by harmless values; return (m, d, input_ok)."""
    n = m.shape[0]
    finite = jnp.all(jnp.isfinite(m)) & jnp.all(jnp.isfinite(d))
    ok = finite & jnp.all(d > 0)
    if visible is not None:
        ok = ok & jnp.all(visible)
    default_m = jnp.concatenate([jnp.eye(n, 2, dtype=m.dtype) * 0.1, jnp.ones((n, 1), m.dtype)], axis=-1)
    m = jnp.where(jnp.isfinite(m), m, default_m)
    d = jnp.asarray(d).astype(m.dtype)
    d = jnp.where(jnp.isfinite(d) & (d > 0), d, jnp.ones_like(d))
    return m, d, ok


def _camera_ok(camera: Camera) -> Array:
    """() bool: finite intrinsics with positive focal lengths."""
    k = [jnp.asarray(t) for t in (camera.fx, camera.fy, camera.cx, camera.cy)]
    ok = (k[0] > 0) & (k[1] > 0)
    for t in k:
        ok = ok & jnp.isfinite(t)
    return ok


def _rays_from_pixels(camera: Camera, uv: Array):
    """Rays of ``uv`` (n, 2) with non-finite pixels, and pixels more than
    :data:`MAX_OUTSIDE` image sizes beyond the border, replaced *before*
    normalizing, so that no derivative (pixels or intrinsics) meets a NaN or an
    overflow. Returns (m, uv, ok): ``ok`` () says no pixel was replaced and the
    intrinsics are usable (:func:`_camera_ok`)."""
    size = jnp.asarray([[camera.width, camera.height]], uv.dtype)
    lo, hi = -0.5 - MAX_OUTSIDE * size, size - 0.5 + MAX_OUTSIDE * size
    good = jnp.isfinite(uv) & (uv >= lo) & (uv <= hi)
    uv = jnp.where(good, uv, jnp.zeros_like(uv))
    return ray(camera, uv), uv, jnp.all(good) & _camera_ok(camera)


def _convex_in_label_order(uv: Array, tol_px) -> Array:
    """() bool: the pixels (4, 2) of vertices 1-4 go round a convex quadrilateral
    in the cycle 1 -> 2 -> 4 -> 3, either way round, up to ``tol_px``.

    The image of a rectangle in front of the camera is convex, with its
    vertices in the cycle of the model's labels. Any other labelling of a
    square's corners (e.g. the cyclic order 1, 2, 3, 4 round the square, which
    swaps the model's 3 and 4) makes that cycle a self-intersecting bow tie.
    Each vertex's signed distance [px] to the line through its two neighbours
    in the cycle must have one sign, where it exceeds ``tol_px`` (rounded or
    noisy pixels of a nearly edge-on face may bend a corner slightly the wrong
    way). The orientation is not tested (a face seen from its back is valid).
    """
    uv = jax.lax.stop_gradient(uv)
    c = [uv[0], uv[1], uv[3], uv[2]]
    e = [c[(k + 1) % 4] - c[k] for k in range(4)]
    tiny = jnp.finfo(uv.dtype).tiny
    h = []
    for k in range(4):
        turn = e[k - 1][0] * e[k][1] - e[k - 1][1] * e[k][0]
        chord = safe_norm(e[k - 1] + e[k], axis=-1)  # c[k + 1] - c[k - 1]
        h.append(turn / jnp.maximum(chord, tiny))
    h = jnp.stack(h)
    return (jnp.min(h) >= -tol_px) | (jnp.max(h) <= tol_px)


def _triplet_well_posed(m: Array, d: Array) -> Array:
    """Rays not coplanar (pixels neither collinear nor coincident) and the
    distances a proper triangle (strict triangle inequality).

    Coplanarity is measured scale-free as ``|det(y1, y2, y3)| / max|y_i - y_j|^2``
    for unit rays ``y`` (about the sine of the image triangle's smallest angle),
    computed on differences to keep float32 meaningful.
    """
    eps = jnp.finfo(m.dtype).eps
    # On scalars (a dot of 3-vectors under vmap becomes a library call).
    rows = [[m[i, k] for k in range(3)] for i in range(3)]
    y = []
    for r in rows:
        n2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
        inv = jnp.where(n2 > 0, 1.0 / jnp.sqrt(jnp.where(n2 > 0, n2, 1.0)), 0.0)
        y.append([c * inv for c in r])
    e1, e2, e3 = ([y[b][k] - y[a][k] for k in range(3)] for a, b in ((0, 1), (0, 2), (1, 2)))
    cross = (e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0])
    vol = jnp.abs(y[0][0] * cross[0] + y[0][1] * cross[1] + y[0][2] * cross[2])
    sq = [v[0] * v[0] + v[1] * v[1] + v[2] * v[2] for v in (e1, e2, e3)]
    span2 = jnp.maximum(jnp.maximum(sq[0], sq[1]), sq[2])
    flat = vol <= 1e3 * eps * span2
    d12, d13, d23 = d[0], d[1], d[2]
    slack = jnp.minimum(jnp.minimum(d12 + d13 - d23, d12 + d23 - d13), d13 + d23 - d12)
    return ~flat & (span2 > 0) & (slack > 1e-6 * jnp.max(d))


# --------------------------------------------------------------------------
# The triplet solver.


def _triplet_candidates_scalar(m, d, method, z0, iterations):
    """Polished candidates as lists over slots of scalars (see :func:`_triplet_candidates`)."""
    rows = [tuple(m[i, k] for k in range(3)) for i in range(3)]
    ds = [d[0], d[1], d[2]]
    if method == "p3p":
        starts, start_ok = p3p_candidates_scalar(rows, ds)
        iterations = NEWTON_ITERATIONS if iterations is None else iterations
    elif method == "newton":
        z0 = jnp.full((3,), 0.5, m.dtype) if z0 is None else jnp.asarray(z0, m.dtype)
        starts, start_ok = [(z0[0], z0[1], z0[2])], [jnp.ones((), bool)]
        iterations = NAIVE_ITERATIONS if iterations is None else iterations
    else:
        raise ValueError(f"method must be 'p3p' or 'newton', got {method!r}")
    # One Newton program for every slot (vmap over the start axis), not one per slot.
    S = jnp.stack([jnp.stack(s0) for s0 in starts])
    Z, conv, R, U = jax.vmap(lambda s0: _newton_scalar([s0[0], s0[1], s0[2]], rows, ds, iterations))(S)
    Z = jnp.stack(Z, axis=-1)
    ok0 = jnp.stack(start_ok)
    G = ok0 & conv & jnp.all(Z > 0, axis=-1)
    K = len(starts)
    zs = [(Z[k, 0], Z[k, 1], Z[k, 2]) for k in range(K)]
    return zs, [G[k] for k in range(K)], [R[k] for k in range(K)], [U[k] for k in range(K)], starts


def _triplet_candidates(m, d, method, z0, iterations):
    """Newton-polished candidates of a triplet, stacked: ``z`` (K, 3), ``good``
    (K,) (converged, positive), ``res`` (K,) [m], ``used`` (K,), ``starts`` (K, 3)."""
    zs, good, res, used, starts = _triplet_candidates_scalar(m, d, method, z0, iterations)
    stack3 = lambda lst: jnp.stack([jnp.stack(z) for z in lst])  # noqa: E731
    return stack3(zs), jnp.stack(good), jnp.stack(res), jnp.stack(used), stack3(starts)


def _argmin_onehot(score: Array) -> Array:
    """One-hot (K,) of the first minimum of ``score`` (K,), by a chain of selects:
    ``argmin`` lowers to a variadic reduction, which is slow under ``vmap`` on CPU."""
    K = score.shape[0]
    best, idx = score[0], jnp.zeros((), jnp.int32)
    for k in range(1, K):
        take = score[k] < best
        best = jnp.where(take, score[k], best)
        idx = jnp.where(take, k, idx)
    return jnp.arange(K) == idx


def _select(onehot, values):
    """``values[k]`` for the one-hot ``k``, by a chain of selects over a Python list."""
    out = values[-1]
    for k in range(len(values) - 2, -1, -1):
        out = jax.tree_util.tree_map(lambda a, b, k=k: jnp.where(onehot[k], a, b), values[k], out)
    return out


def _finish(F, m, d, zs, good, res, used, score, input_ok):
    """Pick the lowest-``score`` good candidate (lists over slots of scalars),
    attach IFT gradients, sanitize."""
    K = len(zs)
    any_good = good[0]
    for g in good[1:]:
        any_good = any_good | g
    # A good slot always beats a bad one, even if its score is not finite (an inf or
    # NaN prior, a missing vertex behind the camera): map those to the largest float.
    big = jnp.finfo(m.dtype).max
    score = [
        jnp.where(
            any_good,
            jnp.where(good[k], jnp.nan_to_num(score[k], nan=big, posinf=big, neginf=big), jnp.inf),
            res[k],
        )
        for k in range(K)
    ]
    onehot = _argmin_onehot(jnp.stack(score))
    valid = any_good & input_ok
    z_star = jax.lax.stop_gradient(jnp.stack(_select(onehot, zs)))
    z = implicit_root(F, z_star, (m, d), valid.astype(m.dtype))
    z = jnp.where(jnp.isfinite(z), z, 0.0)
    residual = _select(onehot, res)
    z_all = jnp.stack([jnp.stack(zk) for zk in zs])
    return DepthResult(
        z=z,
        p_c=z[:, None] * m,
        valid=valid,
        residual=jnp.where(jnp.isfinite(residual), residual, jnp.inf),
        iterations=_select(onehot, used),
        candidates=jnp.where(jnp.isfinite(z_all), z_all, 0.0),
        candidate_valid=jnp.stack(good) & input_ok,
    )


def _check_triplet_args(where, d, z_prior, z0, visible):
    check_shape(where, "d", d, (3,))
    check_shape(where, "z_prior", z_prior, (3,))
    check_shape(where, "z0", z0, (3,))
    check_shape(where, "visible", visible, (3,))


#: The keywords of :func:`depth_from_triplet` and their defaults.
TRIPLET_OPTIONS = {"z_prior": None, "method": "p3p", "z0": None, "iterations": None, "visible": None}


def triplet_from_rays(m: Array, d: Array, **options) -> DepthResult:
    """:func:`depth_from_triplet` on rays ``m`` (3, 3) instead of pixels, with the
    same keywords (:data:`TRIPLET_OPTIONS`: ``z_prior``, ``method``, ``z0``,
    ``iterations``, ``visible``). Raises ``TypeError`` for another keyword."""
    unknown = sorted(set(options) - set(TRIPLET_OPTIONS))
    if unknown:
        raise TypeError(f"triplet_from_rays: unexpected keyword argument(s) {unknown}")
    o = {**TRIPLET_OPTIONS, **options}
    _check_triplet_args("triplet_from_rays", d, o["z_prior"], o["z0"], o["visible"])
    check_shape("triplet_from_rays", "m", m, (3, 3))
    return _triplet_from_rays(m, d, o["z_prior"], o["method"], o["z0"], o["iterations"], o["visible"])


def _triplet_from_rays(m, d, z_prior, method, z0, iterations, visible) -> DepthResult:
    m, d, input_ok = _sanitize_rays(m, d, visible)
    input_ok = input_ok & _triplet_well_posed(m, d)
    m_s, d_s = jax.lax.stop_gradient(m), jax.lax.stop_gradient(d)
    zs, good, res, used, _ = _triplet_candidates_scalar(m_s, d_s, method, z0, iterations)
    if z_prior is None:
        score = res
    else:
        zp = jax.lax.stop_gradient(z_prior)
        score = [sum(jnp.abs(z[i] - zp[i]) for i in range(3)) for z in zs]
    return _finish(triplet_equations, m, d, zs, good, res, used, score, input_ok)


def depth_from_triplet(
    camera: Camera,
    uv: Array,
    d: Array,
    *,
    z_prior: Array | None = None,
    method: str = "p3p",
    z0: Array | None = None,
    iterations: int | None = None,
    visible: Array | None = None,
) -> DepthResult:
    """Depths of three points from their pixels and pairwise distances, eqs. (17)-(19).

    Args:
      camera: intrinsics.
      uv: (3, 2) pixels of points 1, 2, 3.
      d: (3,) distances ``(d12, d13, d23)`` [m].
      z_prior: optional (3,) depths (e.g. the previous frame) [m]; the good
        candidate nearest to it (L1) is chosen. Without it, the good candidate
        with the smallest residual is chosen: a triplet alone is ambiguous (up
        to four exact roots), so prefer :func:`depth_from_face` when a fourth
        vertex is seen.
      method: ``"p3p"`` (default): Newton polish from each closed-form root of
        :func:`jaxservo.p3p.p3p_candidates` (4 slots). ``"newton"``: the paper's
        Newton iteration from the single start ``z0`` (default 0.5 m each),
        which can converge to a wrong or negative root.
      iterations: Newton iterations (default 2 from P3P roots, 50 from ``z0``).
      visible: optional (3,) bool; any False makes the result invalid.

    Returns:
      :class:`DepthResult` with ``candidates`` (4, 3) (or (1, 3)). ``valid``:
      well-posed input (finite pixels within :data:`MAX_OUTSIDE` image sizes of
      the image, intrinsics finite with ``fx, fy > 0``, positive distances of a
      proper triangle, non-collinear pixels) and an exact root (residual within
      a few ulps) with all depths positive was found.

    Raises:
      ValueError: an argument has the wrong shape (at trace time).
    """
    _check_triplet_args("depth_from_triplet", d, z_prior, z0, visible)
    check_shape("depth_from_triplet", "uv", uv, (3, 2))
    m, _, pixels_ok = _rays_from_pixels(camera, uv)
    visible = pixels_ok if visible is None else pixels_ok & jnp.all(visible)
    return _triplet_from_rays(m, d, z_prior, method, z0, iterations, visible)


# --------------------------------------------------------------------------
# Four vertices of a rectangular face.

_OPPOSITE = {0: 3, 3: 0, 1: 2, 2: 1}


def _complete_rectangle(p_c: Array, missing: int) -> Array:
    """The missing vertex of a rectangle from the other three (label order 1-4):
    ``P_l = P_j + P_k - P_opposite(l)``."""
    opp = _OPPOSITE[missing]
    j, k = (i for i in range(4) if i not in (missing, opp))
    return p_c[j] + p_c[k] - p_c[opp]


def face_gradient(z: Array, theta) -> Array:
    """(4,) gradient of ``0.5 sum (|z_i m_i - z_j m_j| - d_ij)^2`` over the six pairs;
    its root is the least-squares face estimate. ``theta = (m (4, 3), d (6,))``."""
    m, d = theta
    return jax.grad(lambda zz: 0.5 * jnp.sum(distance_residual(zz, m, d, FACE_PAIRS) ** 2))(z)


def refine_face(z0: Array, m: Array, d6: Array, iterations: int = FACE_ITERATIONS):
    """Least squares on all six pairwise distances of a four-vertex face:
    ``iterations`` Levenberg-Marquardt steps, then :data:`NEWTON_POLISH` exact
    Newton steps on the gradient (full Hessian), each kept only if it helps.

    Args: ``z0`` (4,) start [m], ``m`` (4, 3) rays, ``d6`` (6,) distances of
    :data:`jaxservo.geometry.FACE_PAIRS`. Returns ``(z (4,), iterations_used ())``
    (accepted Levenberg-Marquardt steps that moved the depths).
    """
    check_shape("refine_face", "z0", z0, (4,))
    check_shape("refine_face", "m", m, (4, 3))
    check_shape("refine_face", "d6", d6, (6,))
    pairs = np.asarray(FACE_PAIRS)

    def cost(z):
        r = distance_residual(z, m, d6, FACE_PAIRS)
        return 0.5 * jnp.sum(r * r)

    def jac(z):
        diff = _pair_diffs(z, m, FACE_PAIRS)
        u = diff / jnp.maximum(safe_norm(diff, axis=-1, keepdims=True), jnp.finfo(z.dtype).tiny)
        J = jnp.zeros((6, 4), z.dtype)
        rows = jnp.arange(6)
        J = J.at[rows, pairs[:, 0]].set(jnp.sum(u * m[pairs[:, 0]], axis=-1))
        J = J.at[rows, pairs[:, 1]].add(-jnp.sum(u * m[pairs[:, 1]], axis=-1))
        return J

    eps = jnp.finfo(z0.dtype).eps

    def body(_, carry):
        z, mu, used = carry
        r = distance_residual(z, m, d6, FACE_PAIRS)
        J = jac(z)
        H = J.T @ J
        g = J.T @ r
        c = 0.5 * jnp.sum(r * r)
        H_damped = H + mu * jnp.diag(jnp.diag(H)) + eps * jnp.trace(H) * jnp.eye(4, dtype=z.dtype)
        dz, ok = solve_small(H_damped, -g)
        z_new = z + dz
        c_new = cost(z_new)
        better = ok & jnp.isfinite(c_new) & (c_new < c)
        moved = better & (jnp.max(jnp.abs(dz)) > 4 * eps * jnp.max(jnp.abs(z)))
        return (
            jnp.where(better, z_new, z),
            jnp.where(better, mu * 0.3, mu * 10.0),
            used + moved.astype(jnp.int32),
        )

    init = (z0, jnp.asarray(1e-3, z0.dtype), jnp.zeros((), jnp.int32))
    z, _, used = jax.lax.fori_loop(0, iterations, body, init)
    # Gauss-Newton converges only linearly when rounded pixels leave a residual:
    # finish with exact Newton steps on the gradient (full Hessian), so that the
    # result is the stationary point the implicit-function derivative assumes.
    theta = (m, d6)
    for _ in range(NEWTON_POLISH):
        g = face_gradient(z, theta)
        H = jax.jacfwd(face_gradient)(z, theta)
        dz, ok = solve_small(H, -g)
        z_new = z + dz
        g_new = face_gradient(z_new, theta)
        take = ok & jnp.all(jnp.isfinite(z_new)) & (jnp.sum(g_new * g_new) < jnp.sum(g * g))
        z = jnp.where(take, z_new, z)
    return z, used


def _reprojection_error(camera: Camera, p_c: Array, uv: Array) -> Array:
    """(K,) pixel distance between ``project(p_c)`` (K, 3) and ``uv`` (2,); inf behind the camera."""
    err = safe_norm(project(camera, p_c) - uv[None, :], axis=-1)
    return jnp.where((p_c[..., 2] > 0) & jnp.isfinite(err), err, jnp.inf)


def _missing_vertex(camera, m4, uv4, z3s, triplet):
    """For candidate depths ``z3s`` (K, 3) of a face ``triplet``, the predicted
    remaining vertex (K, 3) and its reprojection error against ``uv4`` [px]."""
    idx = np.asarray(triplet)
    missing = next(i for i in range(4) if i not in triplet)
    m3 = m4[idx]

    def predicted(z3):
        p4 = jnp.zeros((4, 3), m4.dtype).at[idx].set(z3[:, None] * m3)
        return _complete_rectangle(p4, missing)

    p_missing = jax.vmap(predicted)(jax.lax.stop_gradient(z3s))
    return p_missing, _reprojection_error(camera, p_missing, jax.lax.stop_gradient(uv4[missing]))


def _check_face_args(where, uv, face, visible):
    check_shape(where, "uv", uv, (4, 2))
    check_shape(where, "visible", visible, (4,))
    check_shape(where, "face.a", face.a, ())
    check_shape(where, "face.b", face.b, ())


def _face_ok(face: Rectangle) -> Array:
    a, b = jnp.asarray(face.a), jnp.asarray(face.b)
    return jnp.isfinite(a) & jnp.isfinite(b) & (a > 0) & (b > 0)


def _best_triplet_seed(camera, m4, uv4, face, triplet):
    """Candidates of a face ``triplet`` completed to four vertices, and the one whose
    predicted remaining vertex reprojects best. Exact roots are preferred; without
    one (rounded pixels), the raw closed-form candidates are used."""
    idx = np.asarray(triplet)
    missing = next(i for i in range(4) if i not in triplet)
    m3, d3, _ = _sanitize_rays(m4[idx], face.distances(triplet), None)
    z_all, good, _, _, starts = _triplet_candidates(m3, d3, "p3p", None, None)
    seeds = jnp.where(good[:, None], z_all, starts)
    p_missing, reproj = _missing_vertex(camera, m4, uv4, seeds, triplet)
    usable = jnp.all(seeds > 0, axis=-1) & jnp.isfinite(reproj)
    # Exact roots first, then the fourth-vertex reprojection.
    score = jnp.where(usable, reproj + jnp.where(good, 0.0, 1e6), jnp.inf)
    onehot = _argmin_onehot(score)
    full = jnp.zeros((seeds.shape[0], 4), m4.dtype).at[:, idx].set(seeds).at[:, missing].set(p_missing[:, 2])
    best = jnp.sum(jnp.where(onehot[:, None], full, 0.0), axis=0)
    return best, jnp.any(usable), _triplet_well_posed(m3, d3), full


def _face_seed(camera, m4, uv4, face):
    """Start of the face refinement: the paper's two-triplet estimate (vertices 1, 2
    averaged over triplets (1, 2, 3) and (1, 2, 4)), each triplet disambiguated by
    its remaining vertex. Returns (seed (4,), ok, well_posed, candidates (8, 4))."""
    s123, ok123, wp123, c123 = _best_triplet_seed(camera, m4, uv4, face, TRIPLET_123)
    s124, ok124, wp124, c124 = _best_triplet_seed(camera, m4, uv4, face, TRIPLET_124)
    both = jnp.concatenate([0.5 * (s123[:2] + s124[:2]), s123[2:3], s124[3:4]])
    seed = jnp.where(ok123 & ok124, both, jnp.where(ok123, s123, s124))
    cand = jnp.concatenate([c123, c124], axis=0)
    return seed, ok123 | ok124, wp123 | wp124, jnp.where(jnp.isfinite(cand), cand, 0.0)


def depth_from_face(
    camera: Camera,
    uv: Array,
    face: Rectangle,
    *,
    method: str = "refine",
    iterations: int = FACE_ITERATIONS,
    max_residual: float = 0.05,
    visible: Array | None = None,
    label_tol_px: float = LABEL_TOL_PX,
) -> DepthResult:
    """Depths of the four vertices of a rectangular face from their pixels.

    Args:
      camera: intrinsics.
      uv: (4, 2) pixels of vertices 1-4 in the paper's label order
        (:mod:`jaxservo.geometry`): 1 a corner, 2 and 3 its neighbours, 4
        opposite 1. Going round the face the order is 1, 2, 4, 3; pixels listed
        in the cyclic order 1, 2, 3, 4 (as ViSP lists a square's points) must be
        relabelled (``uv[[0, 1, 3, 2]]``), or the result is invalid.
      face: the rectangle (sides ``a = d12``, ``b = d13``), sides of shape ().
      method: ``"refine"`` (default): P3P candidates of triplets (1, 2, 3) and
        (1, 2, 4), each disambiguated by the reprojection of the face's
        remaining vertex (``P_4 = P_2 + P_3 - P_1``), combined as in the paper,
        then refined by Levenberg-Marquardt over all six pairwise distances; it
        still answers when rounded pixels leave a triplet without an exact
        root. ``"paper"``: the paper's two-triplet procedure alone
        (:func:`two_triplet_depths`).
      iterations: refinement iterations.
      max_residual: for ``"refine"``, the largest distance error, as a fraction
        of the shortest side, that still counts as valid.
      visible: optional (4,) bool; any False makes the result invalid.
      label_tol_px: tolerance [px] of the labelling check below: each vertex's
        signed distance to the line through its neighbours in the cycle
        1 -> 2 -> 4 -> 3 may have the minority sign up to this much.

    Returns:
      :class:`DepthResult`; ``candidates`` (8, 4) are the candidates of
      triplets (1, 2, 3) then (1, 2, 4), completed with the predicted remaining
      vertex. ``valid`` (either method) needs well-posed input: finite pixels
      within :data:`MAX_OUTSIDE` image sizes of the image, intrinsics finite
      with ``fx, fy > 0``, positive finite sides, ``visible`` all True, and
      pixels that follow the model's labels: the quadrilateral 1 -> 2 -> 4 -> 3
      is convex, up to ``label_tol_px``, as the image of a rectangle in front
      of the camera is. Every labelling that breaks the cycle (for a square,
      every labelling inconsistent with the model; for any rectangle, the
      cyclic order 1, 2, 3, 4) fails this, except in nearly edge-on views
      whose quadrilateral is a few pixels thin. Labellings that keep the cycle
      but swap a rectangle's sides ``a`` and ``b`` pass it. ``"refine"`` then
      needs a positive least-squares solution within ``max_residual``;
      ``"paper"`` both triplets valid (:func:`two_triplet_depths`).

    Raises:
      ValueError: an argument has the wrong shape (at trace time), or ``method``
        is unknown.
    """
    _check_face_args("depth_from_face", uv, face, visible)
    if method == "paper":
        return two_triplet_depths(camera, uv, face, visible=visible, label_tol_px=label_tol_px).result
    if method != "refine":
        raise ValueError(f"method must be 'refine' or 'paper', got {method!r}")
    m4, uv, pixels_ok = _rays_from_pixels(camera, uv)
    m4, d6, input_ok = _sanitize_rays(m4, face.pair_distances(), visible)
    input_ok = input_ok & pixels_ok & _face_ok(face) & _convex_in_label_order(uv, label_tol_px)
    m4_s, d6_s = jax.lax.stop_gradient(m4), jax.lax.stop_gradient(d6)
    seed, seed_ok, well_posed, cand = _face_seed(camera, m4_s, jax.lax.stop_gradient(uv), face)
    input_ok = input_ok & well_posed
    z_ref, used_ref = refine_face(seed, m4_s, d6_s, iterations)
    resid = jnp.max(jnp.abs(distance_residual(z_ref, m4_s, d6_s, FACE_PAIRS)))
    valid = (
        input_ok
        & seed_ok
        & jnp.all(z_ref > 0)
        & jnp.all(jnp.isfinite(z_ref))
        & (resid <= max_residual * jnp.min(d6_s))
    )
    z = implicit_root(face_gradient, z_ref, (m4, d6), valid.astype(m4.dtype))
    z = jnp.where(jnp.isfinite(z), z, 0.0)
    return DepthResult(
        z=z,
        p_c=z[:, None] * m4,
        valid=valid,
        residual=jnp.where(jnp.isfinite(resid), resid, jnp.inf),
        iterations=used_ref,
        candidates=cand,
        candidate_valid=jnp.all(cand > 0, axis=-1) & input_ok,
    )


#: Weights of a triplet's three points that give the face's remaining vertex
#: (``P_missing = P_j + P_k - P_opposite``) for triplets (1, 2, 3) and (1, 2, 4).
_COMPLETION = ((-1.0, 1.0, 1.0), (1.0, -1.0, 1.0))


def _paper_triplet(camera, m3, d3, uv_missing, w, method, iterations, input_ok) -> DepthResult:
    """One triplet of :func:`two_triplet_depths`: candidates, each scored by the
    reprojection of the face's remaining vertex ``sum_i w_i z_i m_i`` against
    ``uv_missing`` (2,)."""
    m3, d3, _ = _sanitize_rays(m3, d3, None)
    zs, good, res, used, _ = _triplet_candidates_scalar(
        jax.lax.stop_gradient(m3), jax.lax.stop_gradient(d3), method, None, iterations
    )
    z_all = jax.lax.stop_gradient(jnp.stack([jnp.stack(z) for z in zs]))
    p_missing = jnp.einsum("ki,i,ij->kj", z_all, w, jax.lax.stop_gradient(m3))
    reproj = _reprojection_error(camera, p_missing, jax.lax.stop_gradient(uv_missing))
    ok = input_ok & _triplet_well_posed(m3, d3)
    score = [reproj[k] for k in range(len(zs))]
    return _finish(triplet_equations, m3, d3, zs, good, res, used, score, ok)


def two_triplet_depths(
    camera: Camera,
    uv: Array,
    face: Rectangle,
    *,
    method: str = "p3p",
    iterations: int | None = None,
    visible: Array | None = None,
    label_tol_px: float = LABEL_TOL_PX,
) -> TwoTripletResult:
    """The paper's procedure of Tables VII-VIII on a rectangular face.

    Depths of vertices (1, 2, 3) from triplet (1, 2, 3) and of (1, 2, 4) from
    triplet (1, 2, 4), each solved by :func:`depth_from_triplet` (``method``)
    and disambiguated by the reprojection of the face's remaining vertex.
    Vertices 1 and 2, estimated twice, are averaged.

    Args: ``uv`` (4, 2) pixels of vertices 1-4 in the paper's label order (see
    :func:`depth_from_face`); ``face`` the rectangle; ``visible`` optional (4,)
    bool; ``label_tol_px`` as in :func:`depth_from_face`. ``valid`` requires
    the well-posed input of :func:`depth_from_face` (labels included) and both
    triplets valid. ``result.candidates`` (8, 3): four slots of triplet
    (1, 2, 3), then four of triplet (1, 2, 4).

    Raises ``ValueError`` (at trace time) for an argument of the wrong shape.
    """
    _check_face_args("two_triplet_depths", uv, face, visible)
    m4, uv, pixels_ok = _rays_from_pixels(camera, uv)
    m4, _, input_ok = _sanitize_rays(m4, face.pair_distances(), visible)
    input_ok = input_ok & pixels_ok & _face_ok(face) & _convex_in_label_order(uv, label_tol_px)
    idx = np.asarray([TRIPLET_123, TRIPLET_124])
    # Both triplets in one program (vmap over the triplet axis): the missing
    # vertex of each, as the sum of its two neighbours minus its opposite vertex.
    missing = [next(i for i in range(4) if i not in t) for t in (TRIPLET_123, TRIPLET_124)]
    d3s = jnp.stack([face.distances(TRIPLET_123), face.distances(TRIPLET_124)])
    r2 = jax.vmap(
        lambda m3, d3, uv_m, w: _paper_triplet(camera, m3, d3, uv_m, w, method, iterations, input_ok)
    )(m4[idx], d3s, uv[np.asarray(missing)], jnp.asarray(_COMPLETION, m4.dtype))
    results = [jax.tree_util.tree_map(lambda a, k=k: a[k], r2) for k in range(2)]
    r123, r124 = results
    z12 = 0.5 * (r123.z[:2] + r124.z[:2])
    z = jnp.concatenate([z12, r123.z[2:3], r124.z[2:3]])
    valid = r123.valid & r124.valid
    diff = jnp.abs(r123.z[:2] - r124.z[:2])
    rel = diff / jnp.where(z12 > 0, z12, 1.0)
    combined = DepthResult(
        z=z,
        p_c=z[:, None] * m4,
        valid=valid,
        residual=jnp.maximum(r123.residual, r124.residual),
        iterations=jnp.maximum(r123.iterations, r124.iterations),
        candidates=jnp.concatenate([r123.candidates, r124.candidates], axis=0),
        candidate_valid=jnp.concatenate([r123.candidate_valid, r124.candidate_valid]),
    )
    return TwoTripletResult(combined, r123.z, r124.z, diff, rel)
