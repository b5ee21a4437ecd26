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
        A = _swap_rows(A, rows, k, p)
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


def _swap_rows(A: Array, rows: Array, k: int, p: Array) -> Array:
    row_k, row_p = A[k], A[p]
    return jnp.where((rows == k)[:, None], row_p[None, :], jnp.where((rows == p)[:, None], row_k[None, :], A))


def det_small(A: Array) -> Array:
    """Determinant of a small (n, n) ``A`` by Gaussian elimination with partial
    pivoting, unrolled (no LAPACK call under ``vmap``)."""
    n = A.shape[-1]
    rows = jnp.arange(n)
    det = jnp.ones((), A.dtype)
    for k in range(n):
        p = jnp.argmax(jnp.abs(A[k:, k])) + k
        A = _swap_rows(A, rows, k, p)
        pivot = A[k, k]
        det = det * jnp.where(p != k, -pivot, pivot)
        if k + 1 < n:
            f = A[k + 1 :, k] / jnp.where(pivot == 0, 1.0, pivot)
            A = A.at[k + 1 :].add(-f[:, None] * A[k][None, :])
    return det


def safe_norm(x: Array, axis: int = -1, keepdims: bool = False) -> Array:
    """Euclidean norm with a finite gradient at zero."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)
