"""A batch over the CPU's cores: one compiled program called on equal chunks of
the batch, one thread per chunk (docs/scale.md, "Cores").

XLA's CPU client runs one call of a batched rollout on about one core, and runs
calls made from different Python threads at the same time (a call waits with
the GIL released). Measured on 2 cores (AMD EPYC), the free camera's rollout at
batch 2 x 2048: 1.85 s for one chunk alone, 2.31 s for two chunks in two
threads. A chunk is the program's batch: every chunk runs the same executable
(compiled once, for the chunk's shape), each episode with the same program as
in any other chunk, so an episode's numbers do not depend on which chunk it is
in. They can differ in the last bits from those of a program compiled for
another batch size (XLA vectorizes over the batch).

The callers are the entry points' batches (``jaxservo run``'s rules, the
tuning gradient); the library's functions stay one program each, batched by
the caller.
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Callable, Sequence

import jax
import numpy as np

from jaxservo._export import _raw, _wrapped


def cores() -> int:
    """The CPU cores this process may run on (``os.sched_getaffinity``)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def n_chunks(n: int, workers: int | None = None) -> int:
    """How many chunks a batch of ``n`` is cut into: one per core (``workers``,
    default :func:`cores`), at most ``n``, at least 1."""
    return max(1, min(n, cores() if workers is None else workers))


def split(tree, k: int) -> list:
    """``tree``'s leaves (batch axis leading, all of one length ``n``) cut into
    ``k`` chunks of ``ceil(n / k)`` rows each, as host arrays; the last chunk is
    padded by repeating the last row (:func:`join` drops it). PRNG key arrays
    are cut as their key data and wrapped again."""
    leaves, treedef = jax.tree.flatten(tree)
    sizes = {np.shape(x)[0] if np.ndim(x) else None for x in leaves}
    if len(sizes) != 1 or None in sizes:
        raise ValueError(
            f"split: every leaf needs the same leading batch axis, got lengths {sorted(map(str, sizes))}"
        )
    (n,) = sizes
    if n == 0:
        raise ValueError("split: an empty batch")
    size = math.ceil(n / k)
    rows = np.minimum(np.arange(k * size), n - 1).reshape(k, size)
    raw, impls = _raw(leaves)
    host = [np.asarray(x) for x in raw]
    return [jax.tree.unflatten(treedef, _wrapped([h[r] for h in host], impls)) for r in rows]


def join(chunks: Sequence, n: int):
    """The chunks' trees (host arrays, batch axis leading) concatenated and cut
    to the first ``n`` rows: the inverse of :func:`split`."""
    return jax.tree.map(lambda *xs: np.concatenate(xs, axis=0)[:n], *chunks)


def map_chunks(compile: Callable, batch, *, workers: int | None = None):
    """``call(chunk)`` on each chunk of ``batch`` (:func:`split` into
    :func:`n_chunks` chunks), at once, one thread each; the results (host
    arrays, batch axis leading) joined into one batch (:func:`join`).

    ``compile(chunk) -> call`` is called once, on the first chunk, before any
    thread starts: it returns the compiled program (every chunk has its shape),
    so no two threads trace or compile. Every leaf of ``call``'s result must
    have the batch axis leading. An exception in a chunk is raised here."""
    n = jax.tree.leaves(batch)[0].shape[0]
    chunks = split(batch, n_chunks(n, workers))
    call = compile(chunks[0])
    if len(chunks) == 1:
        return join([jax.device_get(call(chunks[0]))], n)
    outs: list = [None] * len(chunks)
    errors: list = [None] * len(chunks)

    def run(i):
        try:
            outs[i] = jax.device_get(call(chunks[i]))
        except BaseException as e:  # noqa: BLE001 (raised below, in the caller's thread)
            errors[i] = e

    # Daemon threads: a Ctrl-C in the caller's join does not keep the process
    # alive until the chunks' calls end.
    threads = [
        threading.Thread(target=run, args=(i,), name=f"jaxservo-chunk-{i}", daemon=True)
        for i in range(len(chunks))
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for e in errors:
        if e is not None:
            raise e
    return join(outs, n)
