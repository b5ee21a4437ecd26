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
from jaxservo._linalg import safe_norm, solve_small, svd_small
from jaxservo.camera import Camera, project, ray, undistort_pixels
from jaxservo.geometry import FACE_PAIRS, TRIPLET_123, TRIPLET_124, PlanarPoints, Rectangle
from jaxservo.p3p import p3p_candidates_scalar
from jaxservo.transforms import so3_exp

Array = jax.Array

_TRIPLET_PAIRS = ((0, 1), (0, 2), (1, 2))
#: Default number of Newton iterations from the closed-form candidates.
NEWTON_ITERATIONS = 2
#: Default number of Newton iterations from the paper's naive start.
NAIVE_ITERATIONS = 50
#: Default number of descent steps of the face refinement (:func:`refine_face`):
#: measured on rounded pixels, 2 steps and the Newton polish leave 97.8 % of faces
#: at a stationary point (|gradient| < 1e-12), 3 steps 98.9 %.
FACE_ITERATIONS = 2
#: Exact Newton steps on the least-squares gradient that finish the face refinement.
NEWTON_POLISH = 3
#: Smallest Levenberg-Marquardt damping of the face refinement's descent steps,
#: once a step has failed (it starts undamped).
_FACE_MU_MIN = 1e-3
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
        root with positive depths; faces: the candidate (for ``method="refine"``
        the unpolished closed form, possibly the nearest real point where rounded
        pixels leave no exact root) has positive depths.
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
    """() bool: finite intrinsics with positive focal lengths, and finite distortion
    coefficients if the camera has a distortion."""
    k = [jnp.asarray(t) for t in (camera.fx, camera.fy, camera.cx, camera.cy)]
    ok = (k[0] > 0) & (k[1] > 0)
    for t in k + jax.tree_util.tree_leaves(camera.distortion):
        ok = ok & jnp.isfinite(t)
    return ok


def _rays_from_pixels(camera: Camera, uv: Array):
    """Rays of ``uv`` (n, 2) with non-finite pixels, and pixels more than
    :data:`MAX_OUTSIDE` image sizes beyond the border, replaced *before*
    normalizing, so that no derivative (pixels or intrinsics) meets a NaN or an
    overflow. The rays are undistorted (:func:`jaxservo.undistort_pixels`).
    Returns (m, uv, ok): ``ok`` () says no pixel was replaced, the intrinsics
    are usable (:func:`_camera_ok`) and every pixel's undistortion converged."""
    size = jnp.asarray([[camera.width, camera.height]], uv.dtype)
    lo, hi = -0.5 - MAX_OUTSIDE * size, size - 0.5 + MAX_OUTSIDE * size
    good = jnp.isfinite(uv) & (uv >= lo) & (uv <= hi)
    uv = jnp.where(good, uv, jnp.zeros_like(uv))
    if camera.distortion is None:  # the pinhole: the same program as without distortion
        return ray(camera, uv), uv, jnp.all(good) & _camera_ok(camera)
    xy, converged = undistort_pixels(camera, uv)
    m = jnp.concatenate([xy, jnp.ones_like(xy[..., :1])], axis=-1)
    return m, uv, jnp.all(good) & _camera_ok(camera) & jnp.all(converged)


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
    """Newton-polished candidates of a triplet, as lists over the K slots of scalars:
    ``z`` (3-tuples), ``good`` (converged, positive), ``res`` [m], ``used``, ``starts``."""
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


def face_gradient(z: Array, theta) -> Array:
    """(4,) gradient of ``0.5 sum (|z_i m_i - z_j m_j| - d_ij)^2`` over the six pairs;
    its root is the least-squares face estimate. ``theta = (m (4, 3), d (6,))``."""
    m, d = theta
    return jax.grad(lambda zz: 0.5 * jnp.sum(distance_residual(zz, m, d, FACE_PAIRS) ** 2))(z)


# The face solver is written on scalars, like jaxservo.p3p: rays are 3-tuples (the
# third entry may be the Python float 1.0, as for the rays of pixels), depths
# 4-tuples, symmetric 4x4 matrices 10-tuples of their upper triangle in _SYM4
# order, so that under vmap every operation is element-wise over the batch.
#
# XLA's CPU compiler fuses element-wise ops into the kernels that consume them and
# re-derives a cheap value (adds, multiplies, selects) inside every kernel that
# uses it, while it computes an expensive one (a division, a square root) once and
# stores it. Without care a Newton step, whose matrix entries feed a determinant,
# four solutions and three trial costs, is re-derived a dozen times over, reading
# the batch's arrays anew each time. _Keep marks the values worth storing: it
# divides them by a run-time 1 (exact), which the compiler counts as expensive.
_SYM4 = tuple((i, j) for i in range(4) for j in range(i, 4))
_SYM4_AT = {**{p: k for k, p in enumerate(_SYM4)}, **{(j, i): k for k, (i, j) in enumerate(_SYM4)}}


class _Keep:
    """Store values once (see above): ``keep(values)`` for a tuple of floats,
    ``keep.flag(b)`` for a bool."""

    def __init__(self, x):
        dtype = jnp.result_type(x)
        # 1, unless x is NaN (then 1 + eps: garbage in, a harmless ulp off), which
        # the compiler cannot know.
        self.one = jnp.where(jnp.isnan(x), 1.0 + jnp.finfo(dtype).eps, 1.0).astype(dtype)
        self.dtype = dtype

    def __call__(self, values):
        return tuple(v / self.one for v in values)

    def flag(self, b):
        return (b.astype(self.dtype) / self.one) > 0.5


def _dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _pair_difference(z, rows, i, j):
    return tuple(z[i] * rows[i][c] - z[j] * rows[j][c] for c in range(3))


def _face_cost(z, rows, d):
    """``0.5 sum (|z_i m_i - z_j m_j| - d_ij)^2`` over :data:`FACE_PAIRS`, scalars."""
    cost = 0.0
    for k, (i, j) in enumerate(FACE_PAIRS):
        dv = _pair_difference(z, rows, i, j)
        r = jnp.sqrt(_dot3(dv, dv)) - d[k]
        cost = cost + r * r
    return 0.5 * cost


def _face_system(z, rows, d, mm, tiny, gradient_only=False):
    """The six-distance least squares at ``z`` on scalars: ``(g, newton, gauss_newton,
    cost, max_abs_residual)``. With residuals ``r_k = |D_k| - d_k``, ``D_k = z_i m_i -
    z_j m_j`` and ``u_k = D_k / |D_k|``, the Jacobian row of pair k is ``J_ki = u_k.m_i``,
    ``J_kj = -u_k.m_j``; ``g = J^T r``, Gauss-Newton ``J^T J``, and the exact Hessian adds
    ``sum_k r_k / |D_k| A_k^T (I - u_k u_k^T) A_k`` with ``A_k = [m_i, -m_j]``, whose
    entries are ``(m_i.m_i - J_ki^2)``, ``-(m_i.m_j + J_ki J_kj)``, ``(m_j.m_j - J_kj^2)``
    (``mm`` holds the ``m_i.m_j`` in :data:`_SYM4` order)."""
    g = [0.0] * 4
    newton = [0.0] * 10
    gauss = [0.0] * 10
    cost, rmax = 0.0, 0.0
    for k, (i, j) in enumerate(FACE_PAIRS):
        dv = _pair_difference(z, rows, i, j)
        n2 = _dot3(dv, dv)
        # 1 / |D_k|, from the sum taken in another order: the compiler stores rho,
        # and re-derives n2 in each kernel instead of storing it too (see _Keep).
        rho = jax.lax.rsqrt(jnp.maximum(dv[2] * dv[2] + dv[1] * dv[1] + dv[0] * dv[0], tiny))
        r = n2 * rho - d[k]
        a = _dot3(dv, rows[i]) * rho
        b = -_dot3(dv, rows[j]) * rho
        g[i] = g[i] + a * r
        g[j] = g[j] + b * r
        rmax = jnp.maximum(rmax, jnp.abs(r))
        if gradient_only:
            continue
        cost = cost + r * r
        w = r * rho
        ii, jj, ij = _SYM4_AT[(i, i)], _SYM4_AT[(j, j)], _SYM4_AT[(i, j)]
        aa, bb, ab = a * a, b * b, a * b
        gauss[ii] = gauss[ii] + aa
        gauss[jj] = gauss[jj] + bb
        gauss[ij] = ab
        newton[ii] = newton[ii] + aa + w * (mm[ii] - aa)
        newton[jj] = newton[jj] + bb + w * (mm[jj] - bb)
        newton[ij] = ab - w * (mm[ij] + ab)
    return tuple(g), tuple(newton), tuple(gauss), 0.5 * cost, rmax


def _solve_spd4(H, b, rtol, keep=None):
    """``x = H^-1 b`` for a symmetric 4x4 ``H`` (10-tuple, :data:`_SYM4` order) by the
    adjugate (Laplace expansion in 2x2 minors: one division). Returns ``(x, ok)``:
    ``ok`` where ``H`` is positive definite (positive leading minors, the
    determinant above ``rtol`` times the product of the diagonal) and ``x`` finite;
    ``x`` is zero elsewhere."""
    h = [[H[_SYM4_AT[(i, j)]] for j in range(4)] for i in range(4)]
    s0 = h[0][0] * h[1][1] - h[0][1] * h[1][0]
    s1 = h[0][0] * h[1][2] - h[0][2] * h[1][0]
    s2 = h[0][0] * h[1][3] - h[0][3] * h[1][0]
    s3 = h[0][1] * h[1][2] - h[0][2] * h[1][1]
    s4 = h[0][1] * h[1][3] - h[0][3] * h[1][1]
    s5 = h[0][2] * h[1][3] - h[0][3] * h[1][2]
    c5 = h[2][2] * h[3][3] - h[2][3] * h[3][2]
    c4 = h[2][1] * h[3][3] - h[2][3] * h[3][1]
    c3 = h[2][1] * h[3][2] - h[2][2] * h[3][1]
    c2 = h[2][0] * h[3][3] - h[2][3] * h[3][0]
    c1 = h[2][0] * h[3][2] - h[2][2] * h[3][0]
    c0 = h[2][0] * h[3][1] - h[2][1] * h[3][0]
    det = s0 * c5 - s1 * c4 + s2 * c3 + s3 * c2 - s4 * c1 + s5 * c0
    # The adjugate's upper triangle (symmetric, as H is); its (3, 3) entry is the
    # leading 3x3 minor.
    adj = {
        (0, 0): h[1][1] * c5 - h[1][2] * c4 + h[1][3] * c3,
        (0, 1): -h[0][1] * c5 + h[0][2] * c4 - h[0][3] * c3,
        (0, 2): h[3][1] * s5 - h[3][2] * s4 + h[3][3] * s3,
        (0, 3): -h[2][1] * s5 + h[2][2] * s4 - h[2][3] * s3,
        (1, 1): h[0][0] * c5 - h[0][2] * c2 + h[0][3] * c1,
        (1, 2): -h[3][0] * s5 + h[3][2] * s2 - h[3][3] * s1,
        (1, 3): h[2][0] * s5 - h[2][2] * s2 + h[2][3] * s1,
        (2, 2): h[3][0] * s4 - h[3][1] * s2 + h[3][3] * s0,
        (2, 3): -h[2][0] * s4 + h[2][1] * s2 - h[2][3] * s0,
        (3, 3): h[2][0] * s3 - h[2][1] * s1 + h[2][2] * s0,
    }
    diag = h[0][0] * h[1][1] * h[2][2] * h[3][3]
    ok = (h[0][0] > 0) & (s0 > 0) & (adj[(3, 3)] > 0) & (det > rtol * diag)
    # 1 / det, 0 where H is not positive definite: the test rides on the division,
    # which the compiler computes once (see _Keep).
    inv = jnp.where(ok, 1.0 / jnp.where(ok, det, 1.0), 0.0)
    if keep is not None:
        (inv,) = keep((inv,))
    x = [sum(adj[(min(i, j), max(i, j))] * b[j] for j in range(4)) * inv for i in range(4)]
    if keep is not None:
        x = keep(x)
    ok = (inv != 0) & jnp.isfinite(x[0] + x[1] + x[2] + x[3])
    return [jnp.where(ok, xi, 0.0) for xi in x], ok


def _max4(v):
    return jnp.maximum(jnp.maximum(jnp.abs(v[0]), jnp.abs(v[1])), jnp.maximum(jnp.abs(v[2]), jnp.abs(v[3])))


def _refine_scalar(z, rows, d, iterations: int, polish: int, cost=None):
    """:func:`refine_face` on scalars: ``z`` 4 depths, ``rows`` 4 ray 3-tuples, ``d``
    6 distances, ``cost`` the start's :func:`_face_cost` if known. Returns ``(z
    (4-tuple), used (), max_abs_residual ())``."""
    dtype = jnp.result_type(rows[0][0], z[0])
    eps = jnp.finfo(dtype).eps
    tiny = jnp.finfo(dtype).tiny
    rtol = 64 * eps
    keep = _Keep(rows[0][0])
    mm = tuple(_dot3(rows[i], rows[j]) for i, j in _SYM4)

    def moved(z, dz):
        return _max4(dz) > 4 * eps * _max4(z)

    def descent(_, carry):
        # An exact Newton step, a Levenberg-Marquardt step (Gauss-Newton damped by
        # mu diag(J^T J)) and half of it: keep the one of lowest cost, if it lowers
        # the cost. mu shrinks tenfold after a step and grows tenfold (from
        # _FACE_MU_MIN) after none.
        z, cost, mu, used = carry
        g, newton, gauss, _, _ = _face_system(z, rows, d, mm, tiny)
        ridge = eps * (gauss[0] + gauss[4] + gauss[7] + gauss[9])
        gauss = tuple(x * (1 + mu) + ridge if i == j else x for x, (i, j) in zip(gauss, _SYM4, strict=True))
        minus_g = [-x for x in g]
        dn, okn = _solve_spd4(newton, minus_g, rtol, keep)
        dg, okg = _solve_spd4(gauss, minus_g, rtol, keep)
        best_c, best_dz, take = cost, [jnp.zeros_like(x) for x in z], jnp.zeros((), bool)
        for dz, ok in ((dn, okn), (dg, okg), ([0.5 * x for x in dg], okg)):
            (c,) = keep((_face_cost(tuple(z[i] + dz[i] for i in range(4)), rows, d),))
            better = ok & (c < best_c)
            best_c = jnp.where(better, c, best_c)
            best_dz = [jnp.where(better, x, y) for x, y in zip(dz, best_dz, strict=True)]
            take = take | better
        z_new = keep(tuple(z[i] + best_dz[i] for i in range(4)))
        mu = jnp.where(take, 0.1 * mu, jnp.maximum(10.0 * mu, _FACE_MU_MIN))
        return z_new, best_c, mu, used + (take & moved(z, best_dz)).astype(jnp.int32)

    def newton(carry):
        # An exact Newton step, kept where it lowers the gradient's norm: where the
        # cost no longer resolves progress, this reaches the stationary point.
        z, g2, used = carry
        g, newton, _, _, _ = _face_system(z, rows, d, mm, tiny)
        dz, ok = _solve_spd4(newton, [-x for x in g], rtol, keep)
        z_new = tuple(z[i] + dz[i] for i in range(4))
        g_new = _face_system(z_new, rows, d, mm, tiny, gradient_only=True)[0]
        (g2_new,) = keep((sum(x * x for x in g_new),))
        take = keep.flag(ok & (g2_new < g2))
        used = used + (take & moved(z, dz)).astype(jnp.int32)
        z = keep(tuple(jnp.where(take, a, b) for a, b in zip(z_new, z, strict=True)))
        return z, jnp.where(take, g2_new, g2), used

    if cost is None:
        z = keep(tuple(z))
        (cost,) = keep((_face_cost(z, rows, d),))
    carry = (z, cost, jnp.zeros((), dtype), jnp.zeros((), jnp.int32))
    with jax.named_scope("face_descent"):
        if iterations <= 8:
            for it in range(iterations):
                carry = descent(it, carry)
        else:
            carry = jax.lax.fori_loop(0, iterations, descent, carry)
    z, _, _, used = carry
    with jax.named_scope("face_newton"):
        (g2,) = keep((sum(x * x for x in _face_system(z, rows, d, mm, tiny, gradient_only=True)[0]),))
        carry = (z, g2, used)
        for _ in range(polish):
            carry = newton(carry)
    z, _, used = carry
    with jax.named_scope("face_residual"):
        (rmax,) = keep((_face_system(z, rows, d, mm, tiny, gradient_only=True)[4],))
    return z, used, rmax


def refine_face(z0: Array, m: Array, d6: Array, iterations: int = FACE_ITERATIONS):
    """Least squares on all six pairwise distances of a four-vertex face, minimizing
    ``0.5 sum (|z_i m_i - z_j m_j| - d_ij)^2`` from ``z0``.

    ``iterations`` descent steps, each of which tries an exact Newton step, a
    Levenberg-Marquardt step (Gauss-Newton damped by ``mu diag(J^T J)``, ``mu``
    adapted from 0) and half of it, and keeps the one of the lowest cost if it
    lowers the cost; then :data:`NEWTON_POLISH` exact Newton steps, each kept
    only if it lowers the gradient's norm, so that the result is the stationary
    point :func:`face_gradient` describes (where the cost no longer resolves
    progress). Every step solves its 4x4 system in closed form (written on
    scalars, like :mod:`jaxservo.p3p`) and is taken only where that matrix is
    positive definite. Up to 8 descent steps are unrolled, more run in a
    ``fori_loop``.

    Args: ``z0`` (4,) start [m], ``m`` (4, 3) rays, ``d6`` (6,) distances of
    :data:`jaxservo.geometry.FACE_PAIRS`. Returns ``(z (4,), iterations_used ())``:
    the accepted steps (descent and Newton) that moved the depths by more than a
    few ulps.
    """
    check_shape("refine_face", "z0", z0, (4,))
    check_shape("refine_face", "m", m, (4, 3))
    check_shape("refine_face", "d6", d6, (6,))
    dtype = jnp.result_type(z0, m, d6)
    z0, m, d6 = (jnp.asarray(x, dtype) for x in (z0, m, d6))
    rows = [tuple(m[i, k] for k in range(3)) for i in range(4)]
    z, used, _ = _refine_scalar(
        tuple(z0[i] for i in range(4)), rows, [d6[k] for k in range(6)], iterations, NEWTON_POLISH
    )
    return jnp.stack(z), used


def _reprojection_error(camera: Camera, p_c: Array, uv: Array) -> Array:
    """(K,) pixel distance between ``project(p_c)`` (K, 3) and ``uv`` (2,); inf behind the camera."""
    err = safe_norm(project(camera, p_c) - uv[None, :], axis=-1)
    return jnp.where((p_c[..., 2] > 0) & jnp.isfinite(err), err, jnp.inf)


def _check_face_args(where, uv, face, visible):
    check_shape(where, "uv", uv, (4, 2))
    check_shape(where, "visible", visible, (4,))
    check_shape(where, "face.a", face.a, ())
    check_shape(where, "face.b", face.b, ())


def _face_ok(face: Rectangle) -> Array:
    a, b = jnp.asarray(face.a), jnp.asarray(face.b)
    return jnp.isfinite(a) & jnp.isfinite(b) & (a > 0) & (b > 0)


#: A closed-form triplet candidate is an exact root (not the nearest real point of
#: a complex pair) where ``|g_ij| <= _TRIPLET_ROOT_EPS eps d_ij (z_i + z_j + d_ij)``
#: for its three equations (17)-(19). Measured on the 2 cm square at 0.2-0.7 m with
#: rounded pixels: roots stay below 84 eps (float64; float32: 99.9 % below 62 eps),
#: other candidates above 1e9 eps in float64 (float32: 99 % above 648 eps).
_TRIPLET_ROOT_EPS = 256.0


def _is_triplet_root(zs, m3, d3):
    """() bool: depths ``zs`` (3 scalars) solve (17)-(19) for rays ``m3`` and distances
    ``d3`` up to :data:`_TRIPLET_ROOT_EPS` (the closed form's rounding, unpolished)."""
    eps = jnp.finfo(jnp.result_type(zs[0])).eps
    ok = jnp.ones((), bool)
    for n, (i, j) in enumerate(_TRIPLET_PAIRS):
        dv = [zs[i] * m3[i][c] - zs[j] * m3[j][c] for c in range(3)]
        g = _dot3(dv, dv) - d3[n] * d3[n]
        ok = ok & (jnp.abs(g) <= _TRIPLET_ROOT_EPS * eps * d3[n] * (jnp.abs(zs[i]) + jnp.abs(zs[j]) + d3[n]))
    return ok


def _best_triplet_seed(camera, rows, face, triplet, keep):
    """The closed-form P3P candidates of a face ``triplet`` completed to four
    vertices (the remaining vertex ``P_j + P_k - P_opposite``), and the one whose
    remaining vertex reprojects best. Exact roots (:func:`_is_triplet_root`) are
    preferred; without one (rounded pixels), the nearest real points are used.
    Scalars: ``rows`` the 4 face rays (the remaining vertex's gives its pixel).
    Returns ``(best 4-tuple, any usable, well posed, candidates (list of four
    4-tuples))``."""
    missing = next(i for i in range(4) if i not in triplet)
    weights = _COMPLETION[0] if triplet == TRIPLET_123 else _COMPLETION[1]
    m3 = [rows[i] for i in triplet]
    d3 = face.distances(triplet).astype(jnp.result_type(rows[0][0]))
    d3 = jnp.where(jnp.isfinite(d3) & (d3 > 0), d3, jnp.ones_like(d3))
    ds = [d3[0], d3[1], d3[2]]
    with jax.named_scope("face_seed_p3p"):
        starts, start_ok = p3p_candidates_scalar(m3, ds)
    x_m, y_m = rows[missing][0], rows[missing][1]  # the remaining vertex's ray (X, Y, 1)
    fulls, scores, usable = [], [], []
    with jax.named_scope("face_seed_select"):
        for zs, ok0 in zip(starts, start_ok, strict=True):
            good = ok0 & _is_triplet_root(zs, m3, ds)
            p = [sum(w * z * m[c] for w, z, m in zip(weights, zs, m3, strict=True)) for c in range(3)]
            front = p[2] > 0
            inv_z = 1.0 / jnp.where(front, p[2], 1.0)
            du = camera.fx * (p[0] * inv_z - x_m)  # the pixel error of its projection
            dv = camera.fy * (p[1] * inv_z - y_m)
            err2 = du * du + dv * dv
            ok = front & (zs[0] > 0) & (zs[1] > 0) & (zs[2] > 0) & jnp.isfinite(err2)
            # Exact roots first (a 1e6 px handicap otherwise), then the reprojection.
            (score,) = keep((jnp.where(ok, err2 + jnp.where(good, 0.0, 1e12), jnp.inf),))
            full = [None] * 4
            for a, i in enumerate(triplet):
                full[i] = zs[a]
            full[missing] = p[2]
            fulls.append(tuple(full))
            scores.append(score)
            usable.append(score < jnp.inf)
        best, best_score = fulls[0], scores[0]
        for full, score in zip(fulls[1:], scores[1:], strict=True):
            take = score < best_score
            best = tuple(jnp.where(take, a, b) for a, b in zip(full, best, strict=True))
            best_score = jnp.where(take, score, best_score)
        best = keep(best)
    m3_arr = jnp.stack([jnp.stack([jnp.asarray(x, d3.dtype) for x in r]) for r in m3])
    return best, usable[0] | usable[1] | usable[2] | usable[3], _triplet_well_posed(m3_arr, d3), fulls


def _face_seed(camera, rows, face, d6):
    """Start of the face refinement. Candidates: the paper's two-triplet estimate
    (vertices 1, 2 averaged over triplets (1, 2, 3) and (1, 2, 4), each triplet
    disambiguated by its remaining vertex) and each triplet's completed estimate
    alone; the start is the one of the lowest six-distance cost (:func:`_face_cost`).
    Returns (seed 4-tuple, its cost, ok, well_posed, candidates (8, 4), their
    depths all positive (8,))."""
    keep = _Keep(rows[0][0])
    s123, ok123, wp123, c123 = _best_triplet_seed(camera, rows, face, TRIPLET_123, keep)
    s124, ok124, wp124, c124 = _best_triplet_seed(camera, rows, face, TRIPLET_124, keep)
    both = (0.5 * (s123[0] + s124[0]), 0.5 * (s123[1] + s124[1]), s123[2], s124[3])
    with jax.named_scope("face_seed_cost"):
        options = ((both, ok123 & ok124), (s123, ok123), (s124, ok124))
        costs = keep(tuple(jnp.where(ok, _face_cost(z, rows, d6), jnp.inf) for z, ok in options))
        best, best_cost = options[0][0], costs[0]
        for (z, _), cost in zip(options[1:], costs[1:], strict=True):
            take = cost < best_cost
            best = tuple(jnp.where(take, a, b) for a, b in zip(z, best, strict=True))
            best_cost = jnp.where(take, cost, best_cost)
        kept = keep((*best, best_cost))
        best, best_cost = kept[:4], kept[4]
    cands = c123 + c124
    cand = jnp.stack([x for c in cands for x in c]).reshape(8, 4)
    positive = jnp.stack([(c[0] > 0) & (c[1] > 0) & (c[2] > 0) & (c[3] > 0) for c in cands])
    return best, best_cost, ok123 | ok124, wp123 | wp124, jnp.where(jnp.isfinite(cand), cand, 0.0), positive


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
        remaining vertex (``P_4 = P_2 + P_3 - P_1``); of their combination as
        in the paper and each triplet's estimate alone, the one of the lowest
        six-distance cost starts the least squares over all six pairwise
        distances (:func:`refine_face`); it still answers when rounded pixels
        leave a triplet without an exact root. ``"paper"``: the paper's
        two-triplet procedure alone (:func:`two_triplet_depths`).
      iterations: descent steps of the refinement (:func:`refine_face`), before
        its :data:`NEWTON_POLISH` Newton steps. Up to 8 are unrolled, more run
        in a loop.
      max_residual: for ``"refine"``, the largest distance error, as a fraction
        of the shortest side, that still counts as valid.
      visible: optional (4,) bool; any False makes the result invalid.
      label_tol_px: tolerance [px] of the labelling check below: each vertex's
        signed distance to the line through its neighbours in the cycle
        1 -> 2 -> 4 -> 3 may have the minority sign up to this much.

    Returns:
      :class:`DepthResult`; ``candidates`` (8, 4) are the candidates of
      triplets (1, 2, 3) then (1, 2, 4), completed with the predicted remaining
      vertex: for ``"refine"`` the closed-form P3P candidates, not polished
      (exact roots to about 1e-12 relative in float64); for ``"paper"``
      Newton-polished. ``iterations`` counts, for ``"refine"``, the accepted
      refinement steps (descent and Newton) that moved the depths by more than
      a few ulps. ``valid`` (either method) needs well-posed input: finite pixels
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
    with jax.named_scope("face_checks"):
        m4, uv, pixels_ok = _rays_from_pixels(camera, uv)
        m4, d6, input_ok = _sanitize_rays(m4, face.pair_distances(), visible)
        input_ok = input_ok & pixels_ok & _face_ok(face) & _convex_in_label_order(uv, label_tol_px)
    m4_s, d6_s = jax.lax.stop_gradient(m4), jax.lax.stop_gradient(d6)
    # Rays of pixels are (X, Y, 1) (_rays_from_pixels, _sanitize_rays): the constant
    # third entry is left to the compiler.
    keep = _Keep(m4_s[0, 0])
    rows = [(*keep((m4_s[i, 0], m4_s[i, 1])), 1.0) for i in range(4)]
    ds = [d6_s[k] for k in range(6)]
    seed, seed_cost, seed_ok, well_posed, cand, cand_positive = _face_seed(
        jax.tree_util.tree_map(jax.lax.stop_gradient, camera), rows, face, ds
    )
    input_ok = keep.flag(input_ok & well_posed)
    zs, used_ref, resid = _refine_scalar(seed, rows, ds, iterations, NEWTON_POLISH, seed_cost)
    z_ref = jnp.stack(zs)
    valid = (
        input_ok
        & seed_ok
        & jnp.all(z_ref > 0)
        & jnp.all(jnp.isfinite(z_ref))
        & (resid <= max_residual * jnp.min(d6_s))
    )
    with jax.named_scope("face_outputs"):
        z = implicit_root(face_gradient, z_ref, (m4, d6), valid.astype(m4.dtype))
        z = jnp.where(jnp.isfinite(z), z, 0.0)
        return DepthResult(
            z=z,
            p_c=z[:, None] * m4,
            valid=valid,
            residual=jnp.where(jnp.isfinite(resid), resid, jnp.inf),
            iterations=used_ref,
            candidates=cand,
            candidate_valid=cand_positive & input_ok,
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


# --------------------------------------------------------------------------
# n >= 4 coplanar points (a marker board): the planar pose.

#: Default Gauss-Newton steps of :func:`depth_from_plane` from each IPPE pose:
#: on the 2 x 2 marker board (16 points, 2.4 cm) at 0.2-0.7 m, tilts up to ~60
#: deg, 0.5 px noise (200 poses), 8 steps leave the depths within 6e-7 relative
#: of OpenCV's refined ``solvePnP`` (IPPE + ``solvePnPRefineLM``), 12 within 8e-9.
PLANE_ITERATIONS = 10
#: Default ``max_rms_px`` of :func:`depth_from_plane` [px]: the largest RMS
#: reprojection error of the fitted pose that is still valid.
PLANE_MAX_RMS_PX = 2.0


def _plane_residuals(R: Array, t: Array, P: Array, xy: Array, scale: Array):
    """Per-point residuals ``scale (pi(R P + t) - xy)`` (n, 2) [px] of the pose
    ``(R, t)`` of the points ``P`` (n, 3), their Jacobian (n, 2, 6) with respect
    to the left perturbation ``(dt, dw)``: ``p_c -> p_c + dt + dw x p_c``, and the depths (n,)."""
    p_c = P @ R.T + t[None, :]
    z = p_c[:, 2]
    zs = jnp.where(jnp.abs(z) > 1e-12, z, 1e-12)
    iz = 1.0 / zs
    X, Y = p_c[:, 0] * iz, p_c[:, 1] * iz
    r = (jnp.stack([X, Y], axis=-1) - xy) * scale[None, :]
    zero = jnp.zeros_like(X)
    # d pi / d p_c (n, 2, 3) and d p_c / d(dt, dw) = [I, -[p_c]x] (n, 3, 6)
    dpi = jnp.stack(
        [jnp.stack([iz, zero, -X * iz], axis=-1), jnp.stack([zero, iz, -Y * iz], axis=-1)], axis=1
    )
    x, y, w = p_c[:, 0], p_c[:, 1], p_c[:, 2]
    one = jnp.ones_like(x)
    dpc = jnp.stack(
        [
            jnp.stack([one, zero, zero, zero, w, -y], axis=-1),
            jnp.stack([zero, one, zero, -w, zero, x], axis=-1),
            jnp.stack([zero, zero, one, y, -x, zero], axis=-1),
        ],
        axis=1,
    )
    J = jnp.einsum("nij,njk->nik", dpi, dpc) * scale[None, :, None]
    return r, J, z


def _perturb(R: Array, t: Array, xi: Array) -> tuple[Array, Array]:
    """The pose ``exp(xi) (R, t)``, ``xi = (dt, dw)`` (6,)."""
    dR = so3_exp(xi[3:])
    return dR @ R, dR @ t + xi[:3]


def plane_gradient(xi: Array, theta) -> Array:
    """(6,) gradient of the weighted reprojection cost ``1/2 sum_i w_i |r_i|^2``
    at the pose ``exp(xi) (R, t)``, ``theta = (xy, P, w, scale, R, t)``: zero at
    :func:`depth_from_plane`'s optimum (its implicit-function gradient)."""
    xy, P, w, scale, R, t = theta
    R, t = _perturb(R, t, xi)
    r, J, _ = _plane_residuals(R, t, P, xy, scale)
    return jnp.einsum("ni,nik,n->k", r, J, w)


def _plane_homography(P2: Array, xy: Array, w: Array) -> tuple[Array, Array]:
    """The homography ``xy ~ H (P2, 1)`` (3, 3) of the weighted points by the
    normalized DLT, and its conditioning: the second-smallest singular value of
    the normalized system over the largest (0 for collinear points)."""
    n = P2.shape[0]
    wsum = jnp.maximum(jnp.sum(w), 1e-30)

    def normalizer(p):
        c = jnp.sum(w[:, None] * p, axis=0) / wsum
        dist = jnp.sum(w * safe_norm(p - c[None, :], axis=-1)) / wsum
        s = jnp.sqrt(2.0) / jnp.where(dist > 0, dist, 1.0)
        return c, s

    cP, sP = normalizer(P2)
    cx, sx = normalizer(xy)
    Pn, xn = (P2 - cP[None, :]) * sP, (xy - cx[None, :]) * sx
    one, zero = jnp.ones(n, P2.dtype), jnp.zeros(n, P2.dtype)
    X, Y, u, v = Pn[:, 0], Pn[:, 1], xn[:, 0], xn[:, 1]
    rows_u = jnp.stack([X, Y, one, zero, zero, zero, -u * X, -u * Y, -u], axis=-1)
    rows_v = jnp.stack([zero, zero, zero, X, Y, one, -v * X, -v * Y, -v], axis=-1)
    sw = jnp.sqrt(w)[:, None]
    A = jnp.concatenate([rows_u * sw, rows_v * sw], axis=0)
    if A.shape[0] < 9:
        A = jnp.concatenate([A, jnp.zeros((9 - A.shape[0], 9), A.dtype)], axis=0)
    _, s, V = svd_small(A)
    order = jnp.argsort(s)
    h = V[:, order[0]]
    cond = s[order[1]] / jnp.maximum(s[order[-1]], 1e-300)
    Hn = h.reshape(3, 3)
    TP = jnp.array([[sP, 0.0, -sP * cP[0]], [0.0, sP, -sP * cP[1]], [0.0, 0.0, 1.0]], P2.dtype)
    Tx_inv = jnp.array([[1.0 / sx, 0.0, cx[0]], [0.0, 1.0 / sx, cx[1]], [0.0, 0.0, 1.0]], P2.dtype)
    return Tx_inv @ Hn @ TP, cond


def _rotation_between(a: Array, b: Array) -> Array:
    """The rotation (3, 3) of least angle taking the unit vector ``a`` to ``b``."""
    axis = jnp.cross(a, b)
    sin = safe_norm(axis)
    angle = jnp.arctan2(sin, jnp.dot(a, b))
    return so3_exp(axis / jnp.maximum(sin, 1e-300) * angle)


def _translation_given_rotation(R: Array, P: Array, xy: Array, w: Array) -> Array:
    """The translation (3,) of least algebraic error for the rotation ``R``:
    ``x_i (r3 . P_i + t_z) = r1 . P_i + t_x`` and likewise ``y``, weighted."""
    q = P @ R.T
    x, y = xy[:, 0], xy[:, 1]
    one, zero = jnp.ones_like(x), jnp.zeros_like(x)
    A = jnp.concatenate([jnp.stack([one, zero, -x], -1), jnp.stack([zero, one, -y], -1)], axis=0)
    b = jnp.concatenate([x * q[:, 2] - q[:, 0], y * q[:, 2] - q[:, 1]])
    ww = jnp.concatenate([w, w])
    t, _ = solve_small(jnp.einsum("ni,nj,n->ij", A, A, ww), jnp.einsum("ni,n,n->i", A, b, ww))
    return t


def _ippe_poses(H: Array, P: Array, xy: Array, w: Array):
    """The two poses of the planar ambiguity from the homography ``H`` (plane
    z = 0 to normalized coordinates), by the infinitesimal plane-based pose
    (Collins and Bartoli, IPPE, 2014): the rotations that give the homography's
    Jacobian at the points' centroid, each with the translation of least
    algebraic error (:func:`_translation_given_rotation`)."""
    dtype = H.dtype
    wsum = jnp.maximum(jnp.sum(w), 1e-30)
    c_o = jnp.sum(w[:, None] * P, axis=0) / wsum
    Hc = H @ jnp.array([[1.0, 0.0, c_o[0]], [0.0, 1.0, c_o[1]], [0.0, 0.0, 1.0]], dtype)
    h33 = jnp.where(jnp.abs(Hc[2, 2]) > 1e-300, Hc[2, 2], 1e-300)
    v = Hc[:2, 2] / h33
    J = (Hc[:2, :2] - v[:, None] * Hc[2, :2][None, :]) / h33
    k = jnp.concatenate([v, jnp.ones(1, dtype)])
    Rv = _rotation_between(jnp.array([0.0, 0.0, 1.0], dtype), k / safe_norm(k))
    B = jnp.array([[1.0, 0.0], [0.0, 1.0]], dtype) @ Rv[:2, :2] - v[:, None] * Rv[2, :2][None, :]
    det_B = B[0, 0] * B[1, 1] - B[0, 1] * B[1, 0]
    B_inv = jnp.array([[B[1, 1], -B[0, 1]], [-B[1, 0], B[0, 0]]], dtype) / jnp.where(
        jnp.abs(det_B) > 1e-300, det_B, 1e-300
    )
    A = B_inv @ J
    ss = jnp.sum(A * A)
    det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    gamma = jnp.sqrt(jnp.maximum(0.5 * (ss + jnp.sqrt(jnp.maximum(ss * ss - 4.0 * det * det, 0.0))), 1e-300))
    R22 = A / gamma
    c0 = jnp.sqrt(jnp.maximum(1.0 - jnp.sum(R22[:, 0] ** 2), 0.0))
    c1 = jnp.sqrt(jnp.maximum(1.0 - jnp.sum(R22[:, 1] ** 2), 0.0))
    c1 = jnp.where(jnp.dot(R22[:, 0], R22[:, 1]) > 0, -c1, c1)
    poses = []
    for sign in (1.0, -1.0):
        r1 = jnp.concatenate([R22[:, 0], sign * c0[None]])
        r2 = jnp.concatenate([R22[:, 1], sign * c1[None]])
        r1 = r1 / jnp.maximum(safe_norm(r1), 1e-300)
        r2 = r2 - jnp.dot(r1, r2) * r1
        r2 = r2 / jnp.maximum(safe_norm(r2), 1e-300)
        R = Rv @ jnp.stack([r1, r2, jnp.cross(r1, r2)], axis=-1)
        poses.append((R, _translation_given_rotation(R, P, xy, w)))
    return poses


def _plane_cost(R, t, P, xy, scale, w):
    """The weighted squared reprojection error [px^2]; inf if non-finite or a used point is behind."""
    r, _, z = _plane_residuals(R, t, P, xy, scale)
    cost = jnp.sum(w[:, None] * r * r)
    return jnp.where(jnp.isfinite(cost) & jnp.all((z > 0) | (w == 0)), cost, jnp.inf)


#: Step lengths tried along each Gauss-Newton direction of :func:`depth_from_plane`
#: (the cheapest is taken; with none cheaper the pose stays).
_PLANE_STEPS = (1.0, 0.5, 0.25, 0.125)


def _plane_gauss_newton(R, t, P, xy, scale, w, iterations: int):
    """``iterations`` Gauss-Newton steps of the pose, each the cheapest of the
    lengths :data:`_PLANE_STEPS` along the Gauss-Newton direction, or none if
    none lowers the cost. Returns ``(R, t, cost)``."""
    dtype = xy.dtype
    cost = _plane_cost(R, t, P, xy, scale, w)
    for _ in range(iterations):
        r, J, _ = _plane_residuals(R, t, P, xy, scale)
        JtJ = jnp.einsum("nij,nik,n->jk", J, J, w)
        g = jnp.einsum("ni,nik,n->k", r, J, w)
        step, ok = solve_small(JtJ + 1e-12 * jnp.trace(JtJ) * jnp.eye(6, dtype=dtype), -g)
        step = jnp.where(ok, step, 0.0)
        R_best, t_best, best = R, t, cost
        for a in _PLANE_STEPS:
            R_a, t_a = _perturb(R, t, a * step)
            cost_a = _plane_cost(R_a, t_a, P, xy, scale, w)
            better = cost_a < best
            R_best, t_best = jnp.where(better, R_a, R_best), jnp.where(better, t_a, t_best)
            best = jnp.where(better, cost_a, best)
        R, t, cost = R_best, t_best, best
    return R, t, cost


def depth_from_plane(
    camera: Camera,
    uv: Array,
    plane: PlanarPoints,
    *,
    iterations: int = PLANE_ITERATIONS,
    max_rms_px: float = PLANE_MAX_RMS_PX,
    visible: Array | None = None,
) -> DepthResult:
    """Depths of ``n >= 4`` known coplanar points (a marker board) from their pixels.

    The planar pose: the normalized DLT homography of the points (pixels
    undistorted, :func:`jaxservo.undistort_pixels`), decomposed, then
    ``iterations`` Gauss-Newton steps on the reprojection error, each residual
    scaled by ``(fx, fy)`` so the cost is in pixels (OpenCV's ``solvePnP`` cost
    for a pinhole). The depths are the fitted points' ``z`` in the camera frame.
    Differentiable with respect to the pixels, the intrinsics and the points by
    the implicit function theorem at the optimum (:func:`plane_gradient`).

    Args:
      camera: intrinsics.
      uv: (n, 2) pixels of the points, in the order of ``plane.p_o``.
      plane: the model (:class:`jaxservo.geometry.PlanarPoints`), ``p_o`` (n, 3)
        [m] with ``z = 0``.
      iterations: Gauss-Newton steps (unrolled).
      max_rms_px: the largest RMS reprojection error [px] that is still valid.
      visible: optional (n,) bool: the points to use (the others' pixels may be
        anything; their depths are still the model's).

    Returns:
      :class:`DepthResult`: ``z`` (n,) depths of the fitted points, ``p_c = z m``
      on the measured rays, ``residual`` the largest pair-distance error of
      ``p_c`` against the model [m] over the used points, ``candidates`` (1, n).
      ``valid`` needs finite intrinsics with ``fx, fy > 0``, at least four used
      points with finite pixels within :data:`MAX_OUTSIDE` image sizes and not
      all on one line (the homography's second-smallest singular value above
      ``1e-6`` (float64; ``1e-3`` float32) of the largest), every fitted depth
      positive, and an RMS reprojection error within ``max_rms_px``.

    Raises:
      ValueError: an argument has the wrong shape (at trace time).
    """
    dims = {}
    check_shape("depth_from_plane", "uv", uv, ("n", 2), dims)
    check_shape("depth_from_plane", "plane.p_o", plane.p_o, ("n", 3), dims)
    check_shape("depth_from_plane", "visible", visible, ("n",), dims)
    n = uv.shape[0]
    if n < 4:
        raise ValueError(f"depth_from_plane: needs at least 4 points, got uv of shape {uv.shape}")
    dtype = uv.dtype
    P = jnp.asarray(plane.p_o, dtype)
    use = jnp.ones(n, bool) if visible is None else jnp.asarray(visible, bool)
    size = jnp.asarray([[camera.width, camera.height]], dtype)
    lo, hi = -0.5 - MAX_OUTSIDE * size, size - 0.5 + MAX_OUTSIDE * size
    good = jnp.all(jnp.isfinite(uv) & (uv >= lo) & (uv <= hi), axis=-1)
    centre = jnp.broadcast_to(
        jnp.stack([jnp.asarray(camera.cx, dtype), jnp.asarray(camera.cy, dtype)]), uv.shape
    )
    uv_safe = jnp.where((use & good)[:, None], uv, jnp.where(jnp.isfinite(centre), centre, 0.0))
    if camera.distortion is None:
        m, converged = ray(camera, uv_safe), jnp.ones(n, bool)
    else:
        xy_u, converged = undistort_pixels(camera, uv_safe)
        m = jnp.concatenate([xy_u, jnp.ones_like(xy_u[:, :1])], axis=-1)
    m = jnp.where(
        jnp.isfinite(m), m, jnp.concatenate([jnp.zeros_like(m[:, :2]), jnp.ones_like(m[:, 2:])], -1)
    )
    points_ok = jnp.all(jnp.isfinite(P)) & jnp.all(jnp.abs(P[:, 2]) <= 1e-9 + 1e-6 * jnp.max(jnp.abs(P)))
    P = jnp.where(jnp.isfinite(P), P, 0.0)
    w_used = use & good & converged
    input_ok = _camera_ok(camera) & points_ok & jnp.all(jnp.where(use, good & converged, True))
    input_ok = input_ok & (jnp.sum(w_used) >= 4)
    w = w_used.astype(dtype)
    xy = m[:, :2]
    scale = jnp.stack([jnp.asarray(camera.fx, dtype), jnp.asarray(camera.fy, dtype)])
    scale = jnp.where(jnp.isfinite(scale) & (scale > 0), scale, 1.0)
    sg = jax.lax.stop_gradient
    xy_s, P_s, scale_s = sg(xy), sg(P), sg(scale)
    H, cond = _plane_homography(P_s[:, :2], xy_s, w)
    # Both poses of the planar ambiguity, each refined; the cheaper one is kept.
    poses = _ippe_poses(H, P_s, xy_s, w)
    R2, t2 = jnp.stack([p[0] for p in poses]), jnp.stack([p[1] for p in poses])
    R2, t2, costs = jax.vmap(lambda R, t: _plane_gauss_newton(R, t, P_s, xy_s, scale_s, w, iterations))(
        R2, t2
    )
    second = costs[1] < costs[0]
    R, t = jnp.where(second, R2[1], R2[0]), jnp.where(second, t2[1], t2[0])
    r, _, z_fit = _plane_residuals(R, t, P_s, xy_s, scale_s)
    rms = jnp.sqrt(jnp.sum(w[:, None] * r * r) / jnp.maximum(jnp.sum(w), 1.0))
    tol = 1e-6 if dtype == jnp.float64 else 1e-3
    valid = (
        input_ok
        & (cond > tol)
        & jnp.all(z_fit > 0)
        & jnp.all(jnp.isfinite(z_fit))
        & jnp.all(jnp.isfinite(R))
        & (rms <= max_rms_px)
    )
    R = jnp.where(jnp.isfinite(R), R, jnp.eye(3, dtype=dtype))
    t = jnp.where(jnp.isfinite(t), t, jnp.zeros(3, dtype))
    xi = implicit_root(plane_gradient, jnp.zeros(6, dtype), (xy, P, w, scale, R, t), valid.astype(dtype))
    R, t = _perturb(R, t, xi)
    z = (P @ R.T + t[None, :])[:, 2]
    z = jnp.where(jnp.isfinite(z) & valid, z, jnp.where(jnp.isfinite(z), z, 0.0))
    p_c = z[:, None] * m
    i, j = np.triu_indices(n, 1)
    d_model = safe_norm(P[i] - P[j], axis=-1)
    err = jnp.abs(safe_norm(p_c[i] - p_c[j], axis=-1) - d_model)
    pair_used = w_used[i] & w_used[j]
    residual = jnp.max(jnp.where(pair_used, err, 0.0))
    return DepthResult(
        z=z,
        p_c=p_c,
        valid=valid,
        residual=jnp.where(jnp.isfinite(residual), residual, jnp.inf),
        iterations=jnp.asarray(iterations, jnp.int32),
        candidates=z[None, :],
        candidate_valid=valid[None],
    )
