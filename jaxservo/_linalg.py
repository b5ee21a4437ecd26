"""Small fixed-size linear algebra, unrolled into element-wise ops.

Batched LAPACK calls are slow under ``vmap`` on CPU (and were seen to hang at
large batch), so the solvers here work on (n, n) matrices with a static small
``n`` and lower to plain element-wise arithmetic that vectorises across a batch.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from jaxservo._scan import tie

Array = jax.Array


def solve_small(A: Array, b: Array, *, rtol: float | None = None, loop: bool = False) -> tuple[Array, Array]:
    """Solve ``A x = b`` for a small (n, n) ``A`` by Gaussian elimination with
    partial pivoting. Returns ``(x, ok)``; where a pivot falls below ``rtol``
    times the largest entry of ``A`` (singular or non-finite), ``ok`` is False
    and ``x`` is zero. Linear in ``b``, so it can be transposed (reverse mode).

    Unrolled by default (the fastest at large batch); ``loop=True`` runs one
    elimination step and one back-substitution step in a ``fori_loop`` each:
    the same pivots and eliminations in a program about n times smaller (the
    arm's 6 x 6 systems, whose unrolled form was about 2 s of ``jaxservo run``'s
    compile); the back substitution's sums may round differently (1 ulp).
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
    if loop:
        return _solve_loop(A, b, rows, ok, rtol * scale)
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


def _column(X: Array, j) -> Array:
    """Column ``j`` of ``X`` (``j`` may be traced)."""
    return jax.lax.dynamic_index_in_dim(X, j, axis=1, keepdims=False)


def _put_column(X: Array, j, x: Array) -> Array:
    """``X`` with column ``j`` set to ``x`` (``j`` may be traced)."""
    return jax.lax.dynamic_update_index_in_dim(X, x, j, axis=1)


def _pivot_row(A: Array, rows: Array, k) -> tuple[Array, Array]:
    """The row ``p >= k`` of the largest ``|A[p, k]|`` (the first of equals) and
    ``A`` with rows ``k`` and ``p`` swapped; ``k`` may be traced."""
    p = jnp.argmax(jnp.where(rows >= k, jnp.abs(_column(A, k)), -1.0))
    return p, _swap_rows(A, rows, k, p)


def _eliminate_below(A: Array, rows: Array, k, divisor: Array) -> tuple[Array, Array]:
    """One elimination step of the looped forms: the factors ``f`` of the rows
    below ``k`` (``A[i, k] / divisor``, zero elsewhere) and ``A`` with ``f``
    times row ``k`` subtracted from them."""
    f = jnp.where(rows > k, _column(A, k) / divisor, 0.0)
    return A + (-f[:, None] * A[k][None, :]), f


def _solve_loop(A: Array, b: Array, rows: Array, ok: Array, tol: Array) -> tuple[Array, Array]:
    """:func:`solve_small`'s ``loop=True`` form on the sanitized ``A``."""
    n = A.shape[-1]

    def eliminate(k, c):
        A, b, pivots, ok = c
        p, A = _pivot_row(A, rows, k)
        b_k, b_p = b[k], b[p]
        b = jnp.where(rows == k, b_p, jnp.where(rows == p, b_k, b))
        pivot = A[k, k]
        ok_k = jnp.abs(pivot) > tol
        pivot = jnp.where(ok_k, pivot, 1.0)
        A, f = _eliminate_below(A, rows, k, pivot)
        b = b + (-f * b[k])
        return A, b, pivots.at[k].set(pivot), ok & ok_k

    A, b, pivots, ok = jax.lax.fori_loop(0, n, eliminate, (A, b, jnp.ones_like(b), ok))

    def substitute(i, x):
        k = n - 1 - i
        s = b[k] - jnp.sum(jnp.where(rows > k, A[k] * x, 0.0))
        return x.at[k].set(s / pivots[k])

    x = jax.lax.fori_loop(0, n, substitute, jnp.zeros_like(b))
    return jnp.where(ok, x, jnp.zeros_like(x)), ok


def _swap_rows(A: Array, rows: Array, k: int, p: Array) -> Array:
    row_k, row_p = A[k], A[p]
    return jnp.where((rows == k)[:, None], row_p[None, :], jnp.where((rows == p)[:, None], row_k[None, :], A))


def det_small(A: Array, *, loop: bool = False) -> Array:
    """Determinant of a small (n, n) ``A`` by Gaussian elimination with partial
    pivoting, unrolled (no LAPACK call under ``vmap``); ``loop=True``: the same
    steps in a ``fori_loop`` (one copy in the program, see :func:`solve_small`)."""
    n = A.shape[-1]
    rows = jnp.arange(n)
    det = jnp.ones((), A.dtype)
    if loop:

        def step(k, c):
            A, det = c
            p, A = _pivot_row(A, rows, k)
            pivot = A[k, k]
            det = det * jnp.where(p != k, -pivot, pivot)
            return _eliminate_below(A, rows, k, jnp.where(pivot == 0, 1.0, pivot))[0], det

        return jax.lax.fori_loop(0, n, step, (A, det))[1]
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
    pairs = jnp.asarray([(p, q) for p in range(n - 1) for q in range(p + 1, n)], jnp.int32)

    def rotate(carry, pq):
        # One rotation per column pair, a scan over the pairs (one copy of the
        # arithmetic in the program, not n (n - 1) / 2).
        U, V = carry
        p, q = pq[0], pq[1]
        up, uq = _column(U, p), _column(U, q)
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
        U = _put_column(_put_column(U, p, c * up - s * uq), q, s * up + c * uq)
        vp, vq = _column(V, p), _column(V, q)
        V = _put_column(_put_column(V, p, c * vp - s * vq), q, s * vp + c * vq)
        return (U, V), None

    def sweep(carry, _):
        return jax.lax.scan(rotate, carry, pairs)

    V0 = tie(jnp.eye(n, dtype=dtype), A)  # batched with A under vmap (jaxservo._scan)
    (W, V), _ = jax.lax.scan(sweep, (A, V0), None, length=sweeps)
    s2 = jnp.sum(W * W, axis=0)
    pos = s2 > 0
    s = jnp.sqrt(jnp.where(pos, s2, 1.0))
    U = jnp.where(pos[None, :], W / s[None, :], 0.0)
    return U, jnp.where(pos, s, 0.0), V


def pinv_small(A: Array, *, rcond: float) -> Array:
    """Pseudo-inverse (n, m) of a small (m, n) ``A``, m >= n, by :func:`svd_small`;
    singular values below ``rcond`` times the largest are dropped."""
    U, s, V = svd_small(A)
    keep = s > rcond * jnp.max(s)
    inv = jnp.where(keep, 1.0 / jnp.where(keep, s, 1.0), 0.0)
    return (V * inv[None, :]) @ U.T


def _householder(cols: list, rhs: list) -> tuple[list, list]:
    """Householder QR of the columns ``cols`` (n lists of m scalars), applied to the
    right-hand sides ``rhs`` (lists of m scalars). Returns ``(R, Q^T rhs)``: ``R``
    as n rows of n scalars (zeros below the diagonal), each rhs transformed."""
    m, n = len(cols[0]), len(cols)
    cols = [list(c) for c in cols]
    rhs = [list(r) for r in rhs]
    for k in range(n):
        x = cols[k][k:]
        nx = jnp.sqrt(sum(t * t for t in x))
        sgn = jnp.where(x[0] >= 0, 1.0, -1.0).astype(nx.dtype)
        v = [x[0] + sgn * nx] + x[1:]
        vv = sum(t * t for t in v)
        beta = jnp.where(vv > 0, 2.0 / jnp.where(vv > 0, vv, 1.0), 0.0)
        for c in cols[k + 1 :] + rhs:
            s = beta * sum(a * b for a, b in zip(v, c[k:], strict=True))
            c[k:] = [b - s * a for a, b in zip(v, c[k:], strict=True)]
        cols[k][k:] = [-sgn * nx] + [jnp.zeros_like(nx)] * (m - k - 1)
    R = [[cols[j][i] for j in range(n)] for i in range(n)]
    return R, rhs


def _upper_inverse(R: list) -> list:
    """Inverse of an upper-triangular (n, n) ``R`` (rows of scalars), as rows."""
    n = len(R)
    inv = [[None] * n for _ in range(n)]
    for j in range(n):
        for i in range(j, -1, -1):
            s = (1.0 if i == j else 0.0) - sum(R[i][k] * inv[k][j] for k in range(i + 1, j + 1))
            inv[i][j] = s / R[i][i]
        for i in range(j + 1, n):
            inv[i][j] = jnp.zeros_like(R[0][0])
    return inv


def _pinv_qr(A: Array, rhs: list) -> tuple[list, Array]:
    """Least squares through Householder QR: ``R^-1 (Q^T b)[:n]`` for each ``b`` of
    ``rhs``, and a certificate () that ``A`` has full column rank with every
    singular value above ``rcond`` times the largest (see :func:`pinv_solve`):
    returns ``(solutions, bound)`` with ``bound = |A|_F |R^-1|_F >= cond(A)``."""
    m, n = A.shape
    cols = [[A[i, j] for i in range(m)] for j in range(n)]
    R, qtb = _householder(cols, rhs)
    Ri = _upper_inverse(R)
    sols = [[sum(Ri[i][k] * b[k] for k in range(i, n)) for i in range(n)] for b in qtb]
    bound = jnp.sqrt(jnp.sum(A * A)) * jnp.sqrt(sum(Ri[i][j] ** 2 for i in range(n) for j in range(i, n)))
    return sols, bound


def _pinv_matrix(A: Array, rcond: float) -> Array:
    """The thresholded pseudo-inverse (n, m) of ``A``: by QR where the
    certificate holds, else by :func:`pinv_small` (see :func:`pinv_solve`)."""
    m, n = A.shape
    eye = [[jnp.asarray(1.0 if i == j else 0.0, A.dtype) for i in range(m)] for j in range(m)]
    sols, bound = _pinv_qr(A, eye)
    P = jnp.stack([jnp.stack(s) for s in sols], axis=1)
    return where_needed(bound * rcond < 1.0, P, lambda a: pinv_small(a, rcond=rcond), A)


def where_needed(ok: Array, fast: Array, slow, *operands: Array) -> Array:
    """``fast`` where ``ok``, else ``slow(*operands)``, run inside a ``while_loop``
    of at most one trip: under ``vmap`` it is computed only when some element
    of the batch needs it (a batched ``cond`` or ``where`` computes it for every
    element, every time). The operands are zeroed where ``ok`` (PRNG keys
    through their key data), which also keeps XLA from hoisting ``slow`` out
    of the loop as loop-invariant."""

    def zero_where(done, a):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            data = jax.random.key_data(a)
            zeroed = jnp.where(done, jnp.zeros_like(data), data)
            return jax.random.wrap_key_data(zeroed, impl=jax.random.key_impl(a))
        return jnp.where(done, jnp.zeros_like(a), a)

    def body(c):
        done, out = c
        return jnp.ones_like(done), jnp.where(done, out, slow(*(zero_where(done, a) for a in operands)))

    return jax.lax.while_loop(lambda c: ~c[0], body, (ok, fast))[1]


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def _pinv_solve(A: Array, b: Array, rcond: float) -> Array:
    (x,), bound = _pinv_qr(A, [[b[i] for i in range(A.shape[0])]])
    return where_needed(bound * rcond < 1.0, jnp.stack(x), lambda a, c: pinv_small(a, rcond=rcond) @ c, A, b)


@_pinv_solve.defjvp
def _pinv_solve_jvp(rcond, primals, tangents):
    A, b = primals
    dA, db = tangents
    P = _pinv_matrix(A, rcond)
    x = P @ b
    r = b - A @ x
    N = jnp.eye(A.shape[1], dtype=A.dtype) - P @ A
    # d(P) b at constant rank (Golub and Pereyra 1973), plus P db.
    dx = P @ (db - dA @ x) + P @ (P.T @ (dA.T @ r)) + N @ (dA.T @ (P.T @ x))
    return x, dx


def pinv_solve(A: Array, b: Array, *, rcond: float) -> Array:
    """``pinv(A) b`` (n,) for a small (m, n) ``A`` (m >= n) and ``b`` (m,), with the
    pseudo-inverse's singular values below ``rcond`` times the largest dropped:
    the same result as :func:`pinv_small` ``(A) @ b``, computed in ~1/10 of the work.

    Householder QR solves the least-squares problem (backward stable, like the
    SVD) wherever it certifies that no singular value is dropped:
    ``|A|_F |R^-1|_F rcond < 1`` bounds ``cond(A) = s_max / s_min`` from above
    (by at most a factor ``n``). Elsewhere (rank-deficient or nearly so, or not
    finite) it falls back to the SVD (:func:`where_needed`: under ``vmap``, only
    when some element needs it). Derivatives are those of the pseudo-inverse at
    constant rank (custom JVP; reverse mode transposes it).
    """
    m, n = A.shape
    if m < n:
        raise ValueError(f"pinv_solve needs rows >= columns, got {A.shape}")
    return _pinv_solve(A, b, rcond)
