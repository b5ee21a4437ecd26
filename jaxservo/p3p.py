"""Closed-form P3P in depth form: every candidate root of equations (17)-(19).

The method is Lambda Twist (M. Persson and K. Nordberg, "Lambda Twist: an
accurate fast robust perspective three point (P3P) solver", ECCV 2018),
written here for fixed-size, branch-free evaluation under ``vmap``:

1. With unit rays ``y_i`` and ``lambda_i`` the distance along them, the three
   distance equations are quadrics ``Lambda^T M_ij Lambda = a_ij`` with
   ``a_ij = d_ij^2``. The homogeneous pencil ``D1 = a23 M12 - a12 M23``,
   ``D2 = a23 M13 - a13 M23`` contains every solution.
2. A root ``gamma`` of the cubic ``det(D1 + gamma D2) = 0`` makes
   ``D0 = D1 + gamma D2`` a degenerate conic: a pair of planes through the
   origin, found from the two non-zero eigenpairs of ``D0``.
3. On each plane one more quadric of the pencil gives two directions; the
   scale comes from the sum of the three distance equations.

Unlike the original, all real cubic roots are computed and the one whose ``D0``
is most clearly indefinite (a real pair of planes) is used; this covers the
0-, 2- and 4-solution cases uniformly. The output has four candidate slots and
a mask. Candidates are not polished here: :mod:`jaxservo.depth` runs Newton on
equations (17)-(19) from each of them.

The arithmetic is written on scalars (3-vectors as tuples), so that under
``vmap`` every operation is element-wise over the batch: no small matrix
products, gathers or scatters, which vectorise poorly on CPU.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxservo._checks import check_shape

Array = jax.Array


# 3-vectors are tuples of scalars; symmetric 3x3 matrices are tuples of rows.
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _add(a, b, s=1.0):
    return tuple(x + s * y for x, y in zip(a, b, strict=True))


def _scale(a, s):
    return tuple(x * s for x in a)


def _select(c, a, b):
    """``a`` where ``c`` else ``b``, for tuples (nested) of scalars."""
    if isinstance(a, tuple):
        return tuple(_select(c, x, y) for x, y in zip(a, b, strict=True))
    return jnp.where(c, a, b)


def _det(M):
    return _dot(M[0], _cross(M[1], M[2]))


def _quad(M, x, y):
    """``x^T M y``."""
    return _dot(x, (_dot(M[0], y), _dot(M[1], y), _dot(M[2], y)))


def _normalized(a, tiny):
    n = jnp.sqrt(_dot(a, a))
    return _scale(a, 1.0 / jnp.maximum(n, tiny)), n


def _cubic_real_roots(c3, c2, c1, c0):
    """Real roots of ``c3 g^3 + c2 g^2 + c1 g + c0`` (|c3| >= |c0|): 3-tuple, masks."""
    c3s = jnp.where(c3 != 0, c3, 1.0)
    p2, p1, p0 = c2 / c3s, c1 / c3s, c0 / c3s
    shift = p2 / 3
    p = p1 - p2 * p2 / 3
    q = 2 * p2**3 / 27 - p2 * p1 / 3 + p0
    disc = q * q / 4 + p**3 / 27  # < 0: three real roots
    three = disc < 0
    p_neg = jnp.where(three, p, -1.0)
    rad = 2 * jnp.sqrt(-p_neg / 3)
    phi = jnp.arccos(jnp.clip(3 * q / (p_neg * rad), -1.0, 1.0)) / 3
    sq = jnp.sqrt(jnp.where(three, 0.0, disc))
    t_one = jnp.cbrt(-q / 2 + sq) + jnp.cbrt(-q / 2 - sq)
    cphi = jnp.cos(phi)
    sphi = jnp.sqrt(jnp.maximum(1.0 - cphi * cphi, 0.0))  # phi in [0, pi / 3]
    # cos(phi - 2 pi k / 3) by angle addition, k = 0, 1, 2.
    cosines = (cphi, -0.5 * cphi + 0.8660254037844386 * sphi, -0.5 * cphi - 0.8660254037844386 * sphi)
    roots, masks = [], []
    for k in range(3):
        t = jnp.where(three, rad * cosines[k], t_one)
        g = t - shift
        for _ in range(2):  # Newton polish on the monic cubic
            f = ((g + p2) * g + p1) * g + p0
            df = (3 * g + 2 * p2) * g + p1
            g = g - jnp.where(df != 0, f / jnp.where(df != 0, df, 1.0), 0.0)
        ok = (three | (k == 0)) & jnp.isfinite(g) & (c3 != 0)
        roots.append(jnp.where(ok, g, 0.0))
        masks.append(ok)
    return roots, masks


def _null_vector(M, tiny):
    """Unit vector spanning the null space of a rank-2 3x3 ``M``: its largest row cross product."""
    c = (_cross(M[0], M[1]), _cross(M[0], M[2]), _cross(M[1], M[2]))
    n2 = [_dot(v, v) for v in c]
    best, bn = c[0], n2[0]
    for v, n in zip(c[1:], n2[1:], strict=True):
        take = n > bn
        best, bn = _select(take, v, best), jnp.where(take, n, bn)
    return _scale(best, 1.0 / jnp.maximum(jnp.sqrt(bn), tiny))


def _eig_known_zero(D, tiny):
    """The two non-zero eigenpairs of a symmetric rank-2 3x3 ``D``."""
    tr = D[0][0] + D[1][1] + D[2][2]
    minors = (
        D[0][0] * D[1][1] - D[0][1] ** 2 + D[0][0] * D[2][2] - D[0][2] ** 2 + D[1][1] * D[2][2] - D[1][2] ** 2
    )
    h = jnp.sqrt(jnp.maximum(tr * tr / 4 - minors, 0.0))
    out = []
    for s in (tr / 2 + h, tr / 2 - h):
        shifted = tuple(tuple(D[i][j] - (s if i == j else 0.0) for j in range(3)) for i in range(3))
        out.append((s, _null_vector(shifted, tiny)))
    return out


def _sym_eig2(k00, k01, k11, tiny):
    """Eigenpairs of [[k00, k01], [k01, k11]]: (kappa0 >= kappa1), unit vectors u0, u1
    (u0 from the better-conditioned row of ``K - kappa0 I``, u1 its perpendicular)."""
    mean = 0.5 * (k00 + k11)
    h = jnp.sqrt(0.25 * (k00 - k11) ** 2 + k01 * k01)
    k0 = mean + h
    va = (k01, k0 - k00)
    vb = (k0 - k11, k01)
    na, nb = va[0] ** 2 + va[1] ** 2, vb[0] ** 2 + vb[1] ** 2
    v = _select(na >= nb, va, vb)
    n = jnp.sqrt(jnp.maximum(na, nb))
    degenerate = n <= tiny  # K is a multiple of the identity: any basis
    inv = 1.0 / jnp.where(degenerate, 1.0, n)
    one, zero = jnp.ones_like(k00), jnp.zeros_like(k00)
    u0 = (jnp.where(degenerate, one, v[0] * inv), jnp.where(degenerate, zero, v[1] * inv))
    return (k0, mean - h), u0, (-u0[1], u0[0])


def p3p_candidates(m: Array, d: Array) -> tuple[Array, Array]:
    """Closed-form candidate depths of equations (17)-(19).

    Args:
      m: (3, 3) rays ``m_i = (X_i, Y_i, 1)`` (rows; any non-zero scale), camera frame.
      d: (3,) distances ``(d12, d13, d23)`` [m].

    Returns:
      ``z`` (4, 3): candidate scales ``z_i`` with ``p_i = z_i m_i`` (the depths
      along the optical axis when ``m_z = 1``), finite everywhere; ``mask`` (4,):
      the slot's values are finite and positive. Not polished and not checked:
      where the system has fewer real roots, some slots are only approximate
      (e.g. the nearest real point when rounding made a root pair complex), so
      polish and test the residual (:func:`jaxservo.depth.newton_triplet`).
    """
    check_shape("p3p_candidates", "m", m, (3, 3))
    check_shape("p3p_candidates", "d", d, (3,))
    rows = [tuple(m[i, k] for k in range(3)) for i in range(3)]
    cands, oks = p3p_candidates_scalar(rows, [d[0], d[1], d[2]])
    return jnp.stack([jnp.stack(zc) for zc in cands]), jnp.stack(oks)


def p3p_candidates_scalar(rows, d):
    """:func:`p3p_candidates` on scalars: ``rows`` 3 tuples of 3 ray components,
    ``d`` 3 distances. Returns a list of 4 candidate depth 3-tuples and a list
    of 4 masks; every value is a scalar, so that under ``vmap`` all arithmetic
    is element-wise over the batch."""
    tiny = jnp.finfo(jnp.result_type(rows[0][0])).tiny
    ys, norms = zip(*(_normalized(r, tiny) for r in rows), strict=True)
    b12, b13, b23 = _dot(ys[0], ys[1]), _dot(ys[0], ys[2]), _dot(ys[1], ys[2])
    scale = jnp.maximum(jnp.maximum(jnp.abs(d[0]), jnp.abs(d[1])), jnp.abs(d[2]))
    inv = 1.0 / jnp.where(scale > 0, scale, 1.0)
    a12, a13, a23 = (d[0] * inv) ** 2, (d[1] * inv) ** 2, (d[2] * inv) ** 2
    zero = jnp.zeros_like(a12)
    D1 = ((a23, -a23 * b12, zero), (-a23 * b12, a23 - a12, a12 * b23), (zero, a12 * b23, -a12))
    D2 = ((a23, zero, -a23 * b13), (zero, -a13, a13 * b23), (-a23 * b13, a13 * b23, a23 - a13))
    # Solve det(A + g B) = 0 with |det B| >= |det A|, so the leading coefficient is the larger.
    swap = jnp.abs(_det(D1)) > jnp.abs(_det(D2))
    A, B = _select(swap, D2, D1), _select(swap, D1, D2)
    # Symmetric: rows are columns, so the mixed determinants take rows.
    c3, c0 = _det(B), _det(A)
    c1 = _det((B[0], A[1], A[2])) + _det((A[0], B[1], A[2])) + _det((A[0], A[1], B[2]))
    c2 = _det((A[0], B[1], B[2])) + _det((B[0], A[1], B[2])) + _det((B[0], B[1], A[2]))
    gammas, gmasks = _cubic_real_roots(c3, c2, c1, c0)

    # D0 = A + g B has eigenvalues (s1, s2, 0) with s1 s2 = the sum of its principal
    # 2x2 minors and s1 + s2 = its trace: score how clearly it is indefinite.
    best = None
    for g, ok in zip(gammas, gmasks, strict=True):
        D0 = tuple(_add(A[i], B[i], g) for i in range(3))
        tr = D0[0][0] + D0[1][1] + D0[2][2]
        minors = (D0[0][0] * D0[1][1] - D0[0][1] ** 2 + D0[0][0] * D0[2][2] - D0[0][2] ** 2) + (
            D0[1][1] * D0[2][2] - D0[1][2] ** 2
        )
        score = -minors / (tr * tr - 2 * minors + tiny)
        score = jnp.where(ok & jnp.isfinite(score), score, -jnp.inf)
        cur = (score, g, D0)
        best = cur if best is None else _select(score > best[0], cur, best)
    _, gamma, D0 = best
    (s1, e1), (s2, e2) = _eig_known_zero(D0, tiny)

    r1, r2 = jnp.sqrt(jnp.abs(s1)), jnp.sqrt(jnp.abs(s2))
    normals = (_add(_scale(e1, r1), e2, r2), _add(_scale(e1, r1), e2, -r2))
    Q = _select(jnp.abs(gamma) >= 1, A, B)  # a quadric of the pencil not proportional to D0
    Msum = ((2.0, -b12, -b13), (-b12, 2.0, -b23), (-b13, -b23, 2.0))
    asum = a12 + a13 + a23

    cands = []
    for n in normals:
        an = [jnp.abs(x) for x in n]
        # p = n x e_k for the axis k where |n_k| is smallest.
        px = (zero, n[2], -n[1])
        py = (-n[2], zero, n[0])
        pz = (n[1], -n[0], zero)
        use_x = (an[0] <= an[1]) & (an[0] <= an[2])
        use_y = ~use_x & (an[1] <= an[2])
        p = _select(use_x, px, _select(use_y, py, pz))
        p, _ = _normalized(p, tiny)
        q, _ = _normalized(_cross(n, p), tiny)
        (k0, k1), u0, u1 = _sym_eig2(_quad(Q, p, p), _quad(Q, p, q), _quad(Q, q, q), tiny)
        w0, w1 = jnp.sqrt(jnp.abs(k1)), jnp.sqrt(jnp.abs(k0))
        for sgn in (1.0, -1.0):
            alpha = w0 * u0[0] + sgn * w1 * u1[0]
            beta = w0 * u0[1] + sgn * w1 * u1[1]
            r = _add(_scale(p, alpha), q, beta)
            c = jnp.sqrt(asum / jnp.maximum(_quad(Msum, r, r), tiny))
            c = jnp.where(r[0] + r[1] + r[2] >= 0, c, -c) * scale
            cands.append(tuple(c * r[i] / jnp.maximum(norms[i], tiny) for i in range(3)))

    any_root = gmasks[0] | gmasks[1] | gmasks[2]
    oks = []
    for zc in cands:
        ok = any_root
        for v in zc:
            ok = ok & jnp.isfinite(v) & (v > 0)
        oks.append(ok)
    return [tuple(jnp.where(jnp.isfinite(v), v, 0.0) for v in zc) for zc in cands], oks
