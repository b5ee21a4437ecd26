"""P3P candidates against OpenCV's solvers (independent oracle): the polished
candidate set of depth_from_triplet, and the closed form before polishing."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxservo as js
from jaxservo.baselines import opencv_p3p

from ._problems import project, random_triplets, triplet_solver

REL_MATCH = 1e-6  # two float64 roots are the same root


@pytest.mark.parametrize("flag", ["P3P", "AP3P"])
def test_candidate_set_equals_opencv(flag):
    P, d = random_triplets(seed=11, n=300)
    uv = project(P)
    r = triplet_solver(jnp.float64)(jnp.asarray(uv), jnp.asarray(d))
    C, V = np.asarray(r.candidates), np.asarray(r.candidate_valid)
    K = np.asarray(js.flea3().K)
    n_roots = 0
    for i in range(len(P)):
        cv = opencv_p3p(P[i], uv[i], K, flag)
        cv = cv[np.all(cv > 0, axis=1)]
        ours = C[i][V[i]]
        n_roots += len(ours)
        assert len(ours) == len(cv), (i, ours, cv)
        for s in cv:
            assert np.any(np.max(np.abs(ours / s - 1), axis=1) < REL_MATCH), (i, s, ours)
        # The true configuration is always one of the candidates.
        assert np.any(np.max(np.abs(ours / P[i, :, 2] - 1), axis=1) < 1e-9)
    assert n_roots > len(P)  # ambiguity is real: more roots than problems


def test_closed_form_is_accurate_before_polishing():
    P, d = random_triplets(seed=12, n=200)
    m = P / P[:, :, 2:3]
    import jax

    z, ok = jax.jit(jax.vmap(js.p3p_candidates))(jnp.asarray(m), jnp.asarray(d))
    err = np.abs(np.asarray(z) / P[:, None, :, 2] - 1).max(axis=-1)
    best = np.where(np.asarray(ok), err, np.inf).min(axis=1)
    assert np.median(best) < 1e-10
    assert np.all(best < 1e-6)
