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


def svd_small(A: Array, *, sweeps: int | None = None) -> tuple[Array, Array, Array]:
    """Thin SVD of a small (m, n) ``A``, m >= n, by one-sided (Hestenes) Jacobi.

    Returns ``(U (m, n), s (n,), V (n, n))`` with ``A = U diag(s) V^T``; ``s`` is
    not sorted. Pure element-wise arithmetic (cyclic sweeps over the column pairs,
    ``lax.scan`` over ``sweeps``), so it needs no LAPACK call: jaxlib's batched
    ``gesdd`` kernel deadlocks when two devices of one host call it at once (it
    waits on the intra-op thread pool that both devices' executors occupy).
    ``sweeps`` defaults to 6 (float64) or 5 (float32): Jacobi converges
    quadratically; on random (8, 6) matrices, rank-deficient ones included, one
    sweep fewer already reached machine precision.
    Columns with ``s = 0`` get a zero ``U`` column.
    """
    m, n = A.shape
    if m < n:
        raise ValueError(f"svd_small needs rows >= columns, got {A.shape}")
    dtype = A.dtype
    if sweeps is None:
        sweeps = 6 if dtype == jnp.float64 else 5
    tiny = jnp.finfo(dtype).tiny
    pairs = [(p, q) for p in range(n - 1) for q in range(p + 1, n)]

    def rotate(carry, _):
        U, V = carry
        for p, q in pairs:
            up, uq = U[:, p], U[:, q]
            alpha, beta, gamma = jnp.sum(up * up), jnp.sum(uq * uq), jnp.sum(up * uq)
            d = beta - alpha
            # t = tan of the rotation that zeroes gamma, the smaller root; no
            # division by gamma, and guarded where d = gamma = 0 (nothing to do).
            r2 = d * d + 4.0 * gamma * gamma
            live = r2 > tiny
            r = jnp.sqrt(jnp.where(live, r2, 1.0))
            sgn = jnp.where(d >= 0, 1.0, -1.0).astype(dtype)
            den = jnp.abs(d) + r
            t = jnp.where(live, 2.0 * gamma * sgn / jnp.where(live, den, 1.0), 0.0)
            c = 1.0 / jnp.sqrt(1.0 + t * t)
            s = c * t
            U = U.at[:, p].set(c * up - s * uq).at[:, q].set(s * up + c * uq)
            vp, vq = V[:, p], V[:, q]
            V = V.at[:, p].set(c * vp - s * vq).at[:, q].set(s * vp + c * vq)
        return (U, V), None

    (W, V), _ = jax.lax.scan(rotate, (A, jnp.eye(n, dtype=dtype)), None, length=sweeps)
    s2 = jnp.sum(W * W, axis=0)
    pos = s2 > 0
    s = jnp.sqrt(jnp.where(pos, s2, 1.0))
    U = jnp.where(pos[None, :], W / s[None, :], 0.0)
    return U, jnp.where(pos, s, 0.0), V
