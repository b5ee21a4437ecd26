"""Settling defined by a dwell time (:func:`jaxservo.vision_law.settling`): an
error settled when it stayed inside its band for at least ``dwell_s`` up to the
end of the horizon, so a longer horizon does not change the settling time, an
error that only enters the band in the last frames is not settled (but is
``in_band_at_end``), and the jitted and vmapped function agrees with a plain
loop in float32 and float64."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxservo import RunConfig, Settling
from jaxservo import config as cfgmod
from jaxservo.vision_law import settling

#: One compiled function for all the tests (band, frame period and dwell
#: traced); a new length or dtype compiles it again, so lengths stay short.
_SETTLE = jax.jit(settling)
_SETTLE_BATCH = jax.jit(jax.vmap(settling))

FEW = settings(max_examples=50, deadline=None)
DTYPES = st.sampled_from([np.float32, np.float64])
BANDS = st.floats(0.1, 5.0)
DTS = st.sampled_from([0.001, 1 / 30, 0.04, 0.1, 1 / 3])
#: Dwells in frames: whole numbers of frames (the ceil's edge) and fractions.
DWELL_FRAMES = st.one_of(st.integers(0, 8).map(float), st.floats(0.0, 8.0))
#: Errors as multiples of the band: inside, on its edge (inside), outside.
FACTORS = st.sampled_from([0.0, 0.3, 0.99, 1.0, 1.01, 2.0, 50.0])


def oracle(err: np.ndarray, band: float, dt: float, dwell_s: float):
    """The definition, as a plain loop (comparisons in the error's dtype)."""
    b = err.dtype.type(band)
    last_out = 0
    for i, e in enumerate(err):
        if e > b:
            last_out = i + 1
    need = max(1, math.ceil(dwell_s / dt - 1e-9))
    settled = len(err) - last_out >= need
    t = float(err.dtype.type(last_out) * err.dtype.type(dt)) if settled else math.inf
    return settled, t, bool(err[-1] <= b)


def _check(st_: Settling, err, band, dt, dwell_s):
    settled, t, end = oracle(err, band, dt, dwell_s)
    assert bool(st_.settled) == settled
    assert bool(st_.in_band_at_end) == end
    assert st_.time.dtype == err.dtype and st_.settled.shape == st_.time.shape == ()
    if settled:
        np.testing.assert_allclose(float(st_.time), t, rtol=1e-6)
    else:
        assert float(st_.time) == math.inf


@FEW
@given(
    prefix=st.lists(FACTORS, max_size=8),
    extra=st.integers(0, 10),
    band=BANDS,
    dt=DTS,
    dwell_frames=DWELL_FRAMES,
    dtype=DTYPES,
)
def test_more_in_band_frames_leave_the_settling_time(prefix, extra, band, dt, dwell_frames, dtype):
    """(a) Horizon independence: a settled error stays settled, at the same
    time, whatever number of in-band frames follow."""
    dwell_s = dwell_frames * dt
    need = max(1, math.ceil(dwell_s / dt - 1e-9))
    base = np.asarray([f * band for f in prefix] + [0.5 * band] * need, dtype)
    first = _SETTLE(base, band, dt, dwell_s)
    assert bool(first.settled) and bool(first.in_band_at_end)
    longer = np.concatenate([base, np.full(extra, 0.2 * band, dtype)])
    again = _SETTLE(longer, band, dt, dwell_s)
    assert bool(again.settled) and float(again.time) == float(first.time)


@FEW
@given(
    prefix=st.lists(FACTORS, max_size=6),
    short=st.integers(1, 7),
    band=BANDS,
    dt=DTS,
    dwell_frames=st.integers(2, 8),
    dtype=DTYPES,
)
def test_an_in_band_tail_shorter_than_the_dwell_is_not_settled(prefix, short, band, dt, dwell_frames, dtype):
    """(b) In the band at the end, but for fewer frames than the dwell: not
    settled (too late to tell), time inf, ``in_band_at_end``."""
    short = min(short, dwell_frames - 1)
    err = np.asarray([f * band for f in prefix] + [2.0 * band] + [0.5 * band] * short, dtype)
    r = _SETTLE(err, band, dt, dwell_frames * dt)
    assert not bool(r.settled) and bool(r.in_band_at_end) and float(r.time) == math.inf


@FEW
@given(
    factors=st.lists(FACTORS, min_size=1, max_size=16),
    band=BANDS,
    dt=DTS,
    dwell_frames=DWELL_FRAMES,
    dtype=DTYPES,
)
def test_agrees_with_a_loop(factors, band, dt, dwell_frames, dtype):
    """(c, d) The definition on random sequences, bands, periods and dwells, in
    float32 and float64, jitted (traced arguments) and not (static ones)."""
    err = np.asarray(factors, np.float64) * band
    err = err.astype(dtype)
    dwell_s = dwell_frames * dt
    _check(_SETTLE(err, band, dt, dwell_s), err, band, dt, dwell_s)
    _check(settling(jnp.asarray(err), band, dt, dwell_s), err, band, dt, dwell_s)


@settings(max_examples=20, deadline=None)
@given(
    rows=st.lists(
        st.tuples(st.lists(FACTORS, min_size=12, max_size=12), BANDS, DTS, DWELL_FRAMES),
        min_size=1,
        max_size=6,
    ),
    dtype=DTYPES,
)
def test_vmap_matches_per_item(rows, dtype):
    """(e) jit + vmap over a batch of errors, bands, periods and dwells: the
    same as one at a time."""
    err = np.asarray([[f * b for f in fs] for fs, b, _, _ in rows], dtype)
    band = np.asarray([b for _, b, _, _ in rows])
    dt = np.asarray([d for _, _, d, _ in rows])
    dwell = np.asarray([k * d for _, _, d, k in rows])
    batch = _SETTLE_BATCH(err, band, dt, dwell)
    for i in range(len(rows)):
        one = _SETTLE(err[i], float(band[i]), float(dt[i]), float(dwell[i]))
        assert bool(batch.settled[i]) == bool(one.settled)
        assert bool(batch.in_band_at_end[i]) == bool(one.in_band_at_end)
        assert float(batch.time[i]) == float(one.time)
        _check(jax.tree.map(lambda x, i=i: x[i], batch), err[i], band[i], dt[i], dwell[i])


def test_examples():
    """Entering the band on the last frame is not settled; a zero dwell still
    needs the last frame inside; the 1e-9 keeps 0.3 s at 0.1 s frames 3 frames."""
    err = np.asarray([5.0, 3.0, 0.5, 2.0, 0.9, 0.2, 0.1])
    r = settling(err, 1.0, 0.1, 0.3)
    assert bool(r.settled) and float(r.time) == pytest.approx(0.4)
    r = settling(err, 1.0, 0.1, 0.4)
    assert not bool(r.settled) and bool(r.in_band_at_end) and float(r.time) == math.inf
    last = np.asarray([5.0, 3.0, 2.0, 0.5])
    r = settling(last, 1.0, 0.1, 0.0)
    assert bool(r.settled) and float(r.time) == pytest.approx(0.3)  # one frame: a zero dwell
    r = settling(last, 1.0, 0.1, 0.5)
    assert not bool(r.settled) and bool(r.in_band_at_end)
    r = settling(np.asarray([0.5, 2.0]), 1.0, 0.1, 0.0)
    assert not bool(r.settled) and not bool(r.in_band_at_end)
    assert bool(settling(np.zeros(3), 1.0, 0.1, 0.3).settled)  # inside from the start: t = 0
    assert float(settling(np.zeros(3), 1.0, 0.1, 0.3).time) == 0.0
    assert not bool(settling(np.zeros(3), 1.0, 0.1, 0.31).settled)


def test_run_config_dwell():
    with pytest.raises(cfgmod.ConfigError) as e:
        RunConfig(settle_dwell_s=-1.0).check()
    assert e.value.field == "settle_dwell_s" and "'settle_dwell_s'" in str(e.value)
    RunConfig(settle_dwell_s=0.0).check()
    assert RunConfig(settle_dwell_s=0.25).vision().settle_dwell_s == 0.25
    assert RunConfig().settle_dwell_s == 0.5 == RunConfig().vision().settle_dwell_s
