"""``VisionSettings.depth_sources``: a batch that declares the depth sources its
episodes use runs the depth solver only for ``estimated``.

Oracle: the same frame of the law with the sources undeclared (the solver runs
every frame): the twist, the feature error and the law's state are the same for
every episode that does not use the estimate; only the estimate's own records
differ (``z_est`` is then ``z_star``, ``z_valid`` False)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxservo as js
from jaxservo import ibvs
from jaxservo.vision_law import VisionSettings, measure, vision_start, vision_step
from tests.test_vision_start import CAM, FACE, LAW, _episodes

#: float64: the two programs run the same operations on what they share; only
#: XLA's fusion of them can differ (a few ulps of a twist of order 0.1).
TOL = 1e-12


def _frames(law):
    """Two frames of the law (vmapped over episodes): the first frame's output,
    then the second's from the state the first left."""

    def two(ep, key):
        T0 = js.Pose(ep.R_w_c, ep.t_w_c)
        p_w = js.Pose(ep.R_w_o, ep.t_w_o) @ FACE.vertices().astype(ep.t_w_c.dtype)
        m = measure(CAM, p_w, T0, ep, key)
        out0, s = vision_step(ep, law, vision_start(ep, law, m.uv, m.z_true), m.uv, m.z_true, 1 / 30)
        uv1 = m.uv + jnp.array([[1.0, -1.0]], m.uv.dtype)  # a second image, one pixel off
        out1, s = vision_step(ep, law, s, uv1, m.z_true, 1 / 30)
        return out0, out1, s

    return jax.jit(jax.vmap(two))


@pytest.mark.tier2  # two compiles of the law (34 s cold)
def test_undeclared_sources_run_no_solver_and_change_no_twist():
    batch = _episodes(jnp.float64)
    used = np.asarray(batch.depth_source) != ibvs.source_index("estimated")
    batch = jax.tree.map(lambda x: x[used], batch)
    keys = jax.random.split(jax.random.key(0), int(used.sum()))
    full = _frames(LAW)(batch, keys)
    lean = _frames(LAW._replace(depth_sources=("true", "constant")))(batch, keys)
    assert float(jnp.min(jnp.max(jnp.abs(full[1].v_c), axis=1))) > 1e-4  # twists are compared
    for a, b in zip(full[:2], lean[:2], strict=True):  # the first is 0 (the continuity term)
        np.testing.assert_allclose(b.v_c, a.v_c, rtol=0, atol=TOL)
        np.testing.assert_allclose(b.feature_error, a.feature_error, rtol=TOL)
        np.testing.assert_array_equal(b.z_true, a.z_true)
        assert bool(jnp.all(a.z_valid)) and not bool(jnp.any(b.z_valid))
        np.testing.assert_array_equal(b.z_est, batch.z_star)
    for x, y in zip(jax.tree.leaves(full[2]), jax.tree.leaves(lean[2]), strict=True):
        np.testing.assert_allclose(y, x, rtol=0, atol=TOL)


@pytest.mark.tier2
def test_declared_estimate_is_the_undeclared_law():
    """With ``estimated`` declared the law is the undeclared one, records included."""
    batch = _episodes(jnp.float64)
    keys = jax.random.split(jax.random.key(1), batch.depth_source.shape[0])
    full = _frames(LAW)(batch, keys)
    lean = _frames(LAW._replace(depth_sources=ibvs.DEPTH_SOURCES))(batch, keys)
    for x, y in zip(jax.tree.leaves(full), jax.tree.leaves(lean), strict=True):
        np.testing.assert_allclose(y, x, rtol=0, atol=TOL)


@settings(max_examples=50, deadline=None)
@given(
    st.one_of(
        st.lists(st.text(max_size=10), min_size=1, max_size=3).map(tuple),
        st.lists(st.sampled_from(ibvs.DEPTH_SOURCES), max_size=3),  # a list, not a tuple
        st.sampled_from(ibvs.DEPTH_SOURCES),  # a bare name
    )
)
def test_bad_depth_sources_are_refused(sources):
    law = VisionSettings(depth_sources=sources)
    ok = isinstance(sources, tuple) and all(s in ibvs.DEPTH_SOURCES for s in sources)
    if ok:
        assert law.estimates_depths() == ("estimated" in sources)
    else:
        with pytest.raises(ValueError, match="depth_sources"):
            law.estimates_depths()
