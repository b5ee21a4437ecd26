"""Scans that trace once under ``vmap`` and differentiation (private).

``lax.scan``'s batching rule finds which carries are batched by a fixpoint: it
re-traces the body each time it discovers a carry that becomes batched. Its
linearization does the same for the carries whose tangents are nonzero. A
rollout vmapped over episodes, or differentiated with respect to its gains,
starts many carries unbatched and with zero tangents (zeros, flags, the fields
of ``mjx.Data`` that do not depend on the episode), so its body (and a scan
nested inside) was traced several times over; measured on the arm's rollout of
``jaxservo run``: 9.3 s of tracing, 6.6 s with every carry batched from the
start (and no broadcast inside the loop). :func:`tie` makes a carry batched,
and its floating-point leaves differentiable, whenever a reference is.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _first(x: jax.Array) -> jax.Array:
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        x = jax.random.key_data(x)
    return jnp.ravel(x)[0] if jnp.size(x) else jnp.zeros((), x.dtype)


def tie(tree, *refs):
    """``tree`` unchanged in value, each leaf batched under ``vmap`` whenever any
    leaf of ``refs`` (the episode, its key) is, and each floating-point leaf with
    a (zero) tangent whenever a floating-point ref has one.

    Each leaf becomes ``select(p, x, x + z)``: ``p`` is always true but traced
    from the refs' first entries (broadcast to the leaf's shape, so that empty
    leaves are batched too), ``z = 0 * (f where finite, else 0)`` for ``f`` the
    sum of their floating-point first entries. The select returns ``x`` itself
    (its sign of zero, NaN and inf included); the other branch carries the
    dependence. Two element-wise operations per leaf, outside the loop."""
    firsts = [_first(r) for r in jax.tree.leaves(refs) if isinstance(r, jax.Array)]
    p = jnp.ones((), bool)
    f = jnp.zeros((), jnp.float32)
    for v in firsts:
        p = p & ((v == v) | (v != v))
        if jnp.issubdtype(v.dtype, jnp.inexact):
            f = f + jnp.where(jnp.isfinite(v), v, 0)
    z = 0 * f

    def one(x):
        x = jnp.asarray(x)
        other = x + z.astype(x.dtype) if jnp.issubdtype(x.dtype, jnp.inexact) else x
        return jax.lax.select(jnp.broadcast_to(p, x.shape), x, other)

    return jax.tree.map(one, tree)
