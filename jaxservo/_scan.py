"""Scans that trace once under ``vmap`` (private).

``lax.scan``'s batching rule finds which carries are batched by a fixpoint: it
re-traces the body each time it discovers a carry that becomes batched. A
rollout vmapped over episodes starts many carries unbatched (zeros, flags, the
fields of ``mjx.Data`` that do not depend on the episode), so its body (and a
scan nested inside) was traced several times over; measured on the arm's
rollout of ``jaxservo run``: 9.3 s of tracing, 6.6 s with every carry batched
from the start (and 1.67 s -> 1.08 s of run time, with no broadcast inside the
loop). :func:`tie` marks a carry batched whenever a reference value is.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _first(x: jax.Array) -> jax.Array:
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        x = jax.random.key_data(x)
    return jnp.ravel(x)[0] if jnp.size(x) else jnp.zeros((), bool)


def tie(tree, *refs):
    """``tree`` unchanged in value, each leaf batched under ``vmap`` whenever any
    leaf of ``refs`` (the episode, its key) is: ``select(p, x, x)`` with ``p`` made
    of the refs' first entries (broadcast to the leaf's shape, so that empty
    leaves are batched too). XLA simplifies a select of two equal operands away,
    so it costs nothing at run time and cannot turn a value into NaN."""
    p = jnp.ones((), bool)
    for r in jax.tree.leaves(refs):
        if not isinstance(r, jax.Array):  # Python and NumPy values are never batched
            continue
        f = _first(r)
        p = p & (f == f)
    return jax.tree.map(lambda x: jax.lax.select(jnp.broadcast_to(p, jnp.shape(x)), x, x), tree)
