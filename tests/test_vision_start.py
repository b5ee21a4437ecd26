"""The simulators' first frame: ``vision_start`` then ``vision_step`` (one law
per frame, traced and compiled once) against ``vision_init`` then
``vision_step`` (the law's own first frame), and the carry ``tie`` that keeps
vmapped scans from re-tracing their bodies."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import jaxservo as js
from jaxservo import ibvs
from jaxservo._scan import tie
from jaxservo.sim_camera import Episode
from jaxservo.transforms import so3_exp, transform_points
from jaxservo.vision_law import VisionSettings, measure, vision_init, vision_start, vision_step

CAM = js.flea3()
FACE = js.square(0.02)
LAW = VisionSettings(rate=30.0, v_max=1.0, w_max=float(np.pi / 2))
#: float64: the two paths run the same operations; only XLA's fusion of them can
#: differ (a few ulps of a twist of order 0.1). float32: the same at its epsilon.
TOL = {jnp.float64: 1e-12, jnp.float32: 2e-5}


def _episodes(dtype):
    """Every (interaction, depth source) pair, with the continuity term, half of
    them with the one-frame latency; the camera 2 cm and 0.1 rad off its
    desired pose 0.35 m in front of the square."""
    pairs = [(f, s) for f in ibvs.INTERACTION_FORMS for s in ibvs.DEPTH_SOURCES]
    p_cs = transform_points(jnp.eye(3), jnp.array([0.0, 0.0, 0.35]), FACE.vertices())
    eps = []
    for i, (form, source) in enumerate(pairs):
        eps.append(
            Episode(
                R_w_c=so3_exp(jnp.array([0.02, -0.01, 0.1 + 0.01 * i])),
                t_w_c=jnp.array([0.01, -0.01, -0.37]),
                R_w_o=jnp.eye(3),
                t_w_o=jnp.zeros(3),
                uv_star=js.project(CAM, p_cs),
                z_star=p_cs[:, 2],
                interaction=form,
                depth_source=source,
                gain=ibvs.constant_gain(0.5),
                mu=jnp.asarray(4.0),
                noise_px=jnp.asarray(0.0),
                rounding=jnp.asarray(True),
                z_const=jnp.asarray(0.3),
                latency=jnp.asarray(i % 2 == 1),
                camera_model=CAM,
                face_model=FACE,
            )
        )
    batch = jax.tree.map(lambda *x: jnp.stack(x), *eps)
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, batch)


def _first_frame(start, ep, key):
    """The law's first frame on the episode's first image, from ``vision_start``
    or ``vision_init``: its output and the state it leaves (the controller's
    initial ``pinv(L_hat) e``, ``L_first``, the held image)."""
    T0 = js.Pose(ep.R_w_c, ep.t_w_c)
    p_w = js.Pose(ep.R_w_o, ep.t_w_o) @ FACE.vertices().astype(ep.t_w_c.dtype)
    m0 = measure(CAM, p_w, T0, ep, key)
    state = (vision_start if start else vision_init)(ep, LAW, m0.uv, m0.z_true)
    return vision_step(ep, LAW, state, m0.uv, m0.z_true, 1 / 30)


_paths = jax.jit(jax.vmap(lambda ep, k: (_first_frame(True, ep, k), _first_frame(False, ep, k))))


@pytest.mark.parametrize("dtype", [jnp.float64, pytest.param(jnp.float32, marks=pytest.mark.tier2)])
def test_first_frame_from_vision_start_equals_vision_init(dtype):
    eps = _episodes(dtype)
    n = eps.uv_star.shape[0]
    started, initialized = _paths(eps, jax.random.split(jax.random.key(0), n))
    assert bool(jnp.all(started[1].started)) and bool(jnp.all(initialized[1].started))
    # What the first frame initializes is not zero (the continuity term zeroes
    # the first twist itself): the comparison below could fail.
    assert float(jnp.min(jnp.max(jnp.abs(initialized[1].ctrl.v0), axis=-1))) > 1e-4
    assert float(jnp.min(jnp.max(jnp.abs(initialized[1].L_first), axis=(-2, -1)))) > 1e-2
    for a, b in zip(jax.tree.leaves(started), jax.tree.leaves(initialized), strict=True):
        assert a.dtype == b.dtype
        scale = max(1.0, float(jnp.max(jnp.abs(b.astype(jnp.float64)))))
        np.testing.assert_allclose(
            np.asarray(a, np.float64), np.asarray(b, np.float64), atol=TOL[dtype] * scale
        )


_dtypes = st.sampled_from([np.float64, np.float32, np.int32, np.bool_])


@settings(max_examples=25, deadline=None)
@given(
    x=_dtypes.flatmap(
        lambda dt: hnp.arrays(dt, hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=3))
    ),
    ref=hnp.arrays(
        np.float64, st.integers(1, 4), elements=st.sampled_from([0.0, 1.5, np.nan, np.inf, -np.inf])
    ),
)
def test_tie_keeps_values_and_batches_every_leaf(x, ref):
    """``tie`` changes no value (NaN and inf in the reference included) and, under
    ``vmap``, makes every leaf batched, empty ones too."""
    tree = {"x": jnp.asarray(x), "y": (jnp.asarray(x),)}
    out = tie(tree, jnp.asarray(ref))
    for leaf in jax.tree.leaves(out):
        np.testing.assert_array_equal(np.asarray(leaf), x)
        assert leaf.dtype == x.dtype
    batched = jax.vmap(lambda r: tie(tree, r))(jnp.asarray(ref)[:, None])
    for leaf in jax.tree.leaves(batched):
        assert leaf.shape == (ref.shape[0],) + x.shape
        np.testing.assert_array_equal(np.asarray(leaf), np.broadcast_to(x, leaf.shape))
