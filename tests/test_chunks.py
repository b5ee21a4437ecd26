"""jaxservo._chunks: a batch cut into chunks, one per core, run at once.

Oracles: the unchunked call of the same function (the same values for every
row), NumPy slicing (split / join are exact), the threads the calls ran on."""

import threading

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings

from jaxservo import _chunks

DTYPES = (np.float64, np.float32, np.int32, np.bool_)


@st.composite
def batches(draw):
    n = draw(st.integers(1, 9))
    k = draw(st.integers(1, 12))
    leaves = {}
    for i in range(draw(st.integers(1, 3))):
        shape = (n,) + tuple(draw(st.lists(st.integers(0, 3), max_size=2)))
        dtype = draw(st.sampled_from(DTYPES))
        leaves[f"x{i}"] = np.arange(int(np.prod(shape)), dtype=np.float64).reshape(shape).astype(dtype)
    return n, k, leaves


@settings(max_examples=40, deadline=None)
@given(batches())
def test_split_then_join_is_the_batch(case):
    """Any batch length, chunk count, shape and dtype: ``ceil(n / k)`` rows a
    chunk (the last padded with the last row), and joining gives the batch back."""
    n, k, tree = case
    chunks = _chunks.split(tree, k)
    assert len(chunks) == k
    size = -(-n // k)
    for c in chunks:
        for name, x in c.items():
            assert x.shape == (size,) + tree[name].shape[1:] and x.dtype == tree[name].dtype
    rows = np.minimum(np.arange(k * size), n - 1)
    for name in tree:
        np.testing.assert_array_equal(np.concatenate([c[name] for c in chunks]), tree[name][rows])
    back = _chunks.join(chunks, n)
    for name in tree:
        np.testing.assert_array_equal(back[name], tree[name])


def test_keys_are_split_as_keys():
    keys = jax.random.split(jax.random.key(3), 5)
    chunks = _chunks.split({"k": keys}, 2)
    data = np.concatenate([np.asarray(jax.random.key_data(c["k"])) for c in chunks])
    np.testing.assert_array_equal(data[:5], np.asarray(jax.random.key_data(keys)))
    assert jax.dtypes.issubdtype(chunks[0]["k"].dtype, jax.dtypes.prng_key)


@settings(max_examples=20, deadline=None)
@given(st.lists(st.integers(0, 4), min_size=2, max_size=3))
def test_split_refuses_leaves_of_other_lengths(lengths):
    tree = [np.zeros((m, 2)) for m in lengths]
    if len(set(lengths)) == 1 and lengths[0] > 0:
        assert len(_chunks.split(tree, 2)) == 2
    else:
        with pytest.raises(ValueError, match="split"):
            _chunks.split(tree, 2)


def test_split_refuses_a_scalar_leaf():
    with pytest.raises(ValueError, match="leading batch axis"):
        _chunks.split({"a": np.zeros(3), "b": np.float64(1.0)}, 2)


def _f(batch):
    x, key = batch
    noise = jax.vmap(lambda k: jax.random.normal(k, (2,)))(key)
    return {"y": jnp.sin(x) * 3.0 + noise, "s": jnp.sum(x, axis=1)}


@pytest.mark.parametrize("n,workers", [(7, 2), (6, 3), (4, 1), (3, 8)])
def test_map_chunks_gives_the_unchunked_values(n, workers):
    """Every row equals the unchunked program's (float64, 1e-15: the chunk's
    program is compiled for another batch size), on one thread per chunk,
    compiled once before the threads start."""
    x = np.linspace(0.1, 2.0, 2 * n).reshape(n, 2)
    keys = jax.random.split(jax.random.key(0), n)
    want = jax.jit(_f)((x, keys))
    seen, compiles = set(), []

    def compile(chunk):
        compiles.append(threading.current_thread().name)
        c = jax.jit(_f).lower(chunk).compile()

        def call(b):
            seen.add(threading.current_thread().name)
            return c(b)

        return call

    got = _chunks.map_chunks(compile, (x, keys), workers=workers)
    k = min(n, workers)
    assert compiles == [threading.current_thread().name]  # once, here, before the threads
    assert len(seen) == k and (k == 1 or threading.current_thread().name not in seen)
    for name in ("y", "s"):
        assert got[name].shape == want[name].shape
        np.testing.assert_allclose(got[name], want[name], rtol=1e-15, atol=0)


def test_map_chunks_raises_a_chunks_exception():
    def compile(chunk):
        def call(b):
            if np.any(b[:, 0] > 2):
                raise FloatingPointError("chunk 2")
            return b

        return call

    with pytest.raises(FloatingPointError, match="chunk 2"):
        _chunks.map_chunks(compile, np.arange(8.0).reshape(4, 2), workers=2)


def test_n_chunks_is_bounded_by_the_batch_and_the_cores():
    assert _chunks.n_chunks(1) == 1
    assert _chunks.n_chunks(1000) == _chunks.cores()
    assert _chunks.n_chunks(5, workers=8) == 5
    assert _chunks.n_chunks(5, workers=0) == 1
