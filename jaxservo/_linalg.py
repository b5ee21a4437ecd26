"""Small fixed-size linear algebra, unrolled into element-wise ops.

Batched LAPACK calls are slow under ``vmap`` on CPU (and were seen to hang at
large batch), so the solvers here work on (n, n) matrices with a static small
``n`` and lower to plain element-wise arithmetic that vectorises across a batch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array


def solve_small(A: Array, b: Array, *, rtol: float | None = None) -> tuple[Array, Array]:
    """Solve ``A x = b`` for a small (n, n) ``A`` by Gaussian elimination with
    partial pivoting. Returns ``(x, ok)``; where a pivot falls below ``rtol``
    times the largest entry of ``A`` (singular or non-finite), ``ok`` is False
    and ``x`` is zero. Linear in ``b``, so it can be transposed (reverse mode).
    """
    n = A.shape[-1]
    dtype = A.dtype
    if rtol is None:
        rtol = 16 * jnp.finfo(dtype).eps
    finite = jnp.all(jnp.isfinite(A))
    A = jnp.where(finite, A, jnp.eye(n, dtype=dtype))
    scale = jnp.max(jnp.abs(A))
    ok = finite & (scale > 0)
    rows = jnp.arange(n)
    pivots = []
    for k in range(n):
        p = jnp.argmax(jnp.abs(A[k:, k])) + k
        row_k, row_p = A[k], A[p]
        A = jnp.where(
            (rows == k)[:, None], row_p[None, :], jnp.where((rows == p)[:, None], row_k[None, :], A)
        )
        b_k, b_p = b[k], b[p]
        b = jnp.where(rows == k, b_p, jnp.where(rows == p, b_k, b))
        pivot = A[k, k]
        ok_k = jnp.abs(pivot) > rtol * scale
        ok = ok & ok_k
        pivot = jnp.where(ok_k, pivot, 1.0)
        pivots.append(pivot)
        if k + 1 < n:
            f = A[k + 1 :, k] / pivot
            A = A.at[k + 1 :].add(-f[:, None] * A[k][None, :])
            b = b.at[k + 1 :].add(-f * b[k])
    x = [None] * n
    for k in reversed(range(n)):
        s = b[k]
        for j in range(k + 1, n):
            s = s - A[k, j] * x[j]
        x[k] = s / pivots[k]
    x = jnp.stack(x)
    return jnp.where(ok, x, jnp.zeros_like(x)), ok


def det3(A: Array) -> Array:
    """Determinant of a (3, 3) matrix, as the triple product of its columns."""
    return jnp.dot(A[:, 0], jnp.cross(A[:, 1], A[:, 2]))


def safe_norm(x: Array, axis: int = -1, keepdims: bool = False) -> Array:
    """Euclidean norm with a finite gradient at zero."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def sym_eig2(K: Array) -> tuple[Array, Array]:
    """Eigen-decomposition of a symmetric (2, 2) matrix: ``(kappa (2,), U (2, 2))``
    with ``K = U diag(kappa) U^T``, eigenvectors in the columns, ``kappa[0] >= kappa[1]``."""
    p, q, r = K[0, 0], K[1, 1], 0.5 * (K[0, 1] + K[1, 0])
    mean = 0.5 * (p + q)
    h = jnp.sqrt(0.25 * (p - q) ** 2 + r * r)
    theta = 0.5 * jnp.arctan2(2 * r, p - q)
    c, s = jnp.cos(theta), jnp.sin(theta)
    U = jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])
    return jnp.stack([mean + h, mean - h]), U


def null_vector3(A: Array) -> Array:
    """A unit vector spanning the null space of a rank-2 (3, 3) matrix: the
    largest cross product of two of its rows."""
    c = jnp.stack([jnp.cross(A[0], A[1]), jnp.cross(A[0], A[2]), jnp.cross(A[1], A[2])])
    n2 = jnp.sum(c * c, axis=-1)
    best = c[jnp.argmax(n2)]
    nrm = jnp.sqrt(jnp.max(n2))
    return best / jnp.where(nrm > 0, nrm, 1.0)
