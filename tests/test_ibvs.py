"""IBVS law and the free-flying camera: closed-form facts and oracles."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxservo as js
from jaxservo import ibvs
from jaxservo.geometry import Target
from jaxservo.sim_camera import VISP, Episode, ServoSettings, rollout
from jaxservo.transforms import se3_exp, so3_exp, transform_points


def test_interaction_matrix_matches_jacfwd_of_projection():
    """ds/dt = L v for a static point seen by a camera moving with twist v."""
    rng = np.random.default_rng(0)
    p_c = jnp.asarray(np.c_[rng.normal(size=(4, 2)) * 0.1, rng.uniform(0.3, 1.0, 4)])

    def features(xi):
        R, t = se3_exp(xi)  # T_c(0)_c(1): the camera after moving by xi
        p_new = (p_c - t[None, :]) @ R  # the points in the moved camera frame
        return (p_new[:, :2] / p_new[:, 2:3]).reshape(-1)

    J = jax.jacfwd(features)(jnp.zeros(6))
    L = ibvs.interaction_matrix(p_c[:, :2] / p_c[:, 2:3], p_c[:, 2])
    np.testing.assert_allclose(L, J, atol=1e-12)


def test_se3_exp_against_matrix_exponential():
    import scipy.linalg

    xi = jnp.array([0.1, -0.2, 0.3, 0.4, -0.1, 0.25])
    R, t = se3_exp(xi)
    from jaxservo.transforms import skew

    M = np.zeros((4, 4))
    M[:3, :3] = np.asarray(skew(xi[3:]))
    M[:3, 3] = np.asarray(xi[:3])
    T = scipy.linalg.expm(M)
    np.testing.assert_allclose(R, T[:3, :3], atol=1e-12)
    np.testing.assert_allclose(t, T[:3, 3], atol=1e-12)
    R0, t0 = se3_exp(jnp.array([0.1, 0.2, 0.3, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(R0, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(t0, [0.1, 0.2, 0.3], atol=1e-15)


@pytest.mark.parametrize("damping", [0.0, 0.1])
def test_pinv_against_numpy(damping):
    rng = np.random.default_rng(1)
    L = rng.normal(size=(8, 6))
    P = ibvs.pinv(jnp.asarray(L), damping=damping)
    if damping == 0:
        np.testing.assert_allclose(P, np.linalg.pinv(L), atol=1e-12)
    else:
        np.testing.assert_allclose(P, np.linalg.solve(L.T @ L + damping**2 * np.eye(6), L.T), atol=1e-12)
    # Rank-deficient: the dropped direction gets no gain.
    L2 = L.copy()
    L2[:, 5] = L2[:, 4]
    np.testing.assert_allclose(ibvs.pinv(jnp.asarray(L2)), np.linalg.pinv(L2, rcond=1e-6), atol=1e-9)


@functools.cache
def _svd_jit():
    from jaxservo._linalg import svd_small

    return jax.jit(jax.vmap(svd_small))


@pytest.mark.parametrize("dtype,tol", [(np.float64, 1e-12), (np.float32, 2e-5)])
def test_jacobi_svd_against_numpy(dtype, tol):
    """One-sided Jacobi SVD (no LAPACK) on 64 random (8, 6) matrices with column
    scales over four decades, a quarter of them rank-deficient: it reconstructs
    A, V is orthogonal and the singular values are LAPACK's, to ``tol`` relative."""
    rng = np.random.default_rng(7)
    A = rng.normal(size=(64, 8, 6)) * rng.uniform(0.01, 100, size=(64, 1, 6))
    A[::4, :, 5] = 2.0 * A[::4, :, 0]
    U, s, V = (np.asarray(x, np.float64) for x in _svd_jit()(jnp.asarray(A, dtype)))
    scale = np.abs(A).max(axis=(1, 2))
    rec = np.einsum("bij,bj,bkj->bik", U, s, V) - A
    assert (np.abs(rec).max(axis=(1, 2)) / scale).max() < tol
    assert np.abs(np.einsum("bji,bjk->bik", V, V) - np.eye(6)).max() < tol * 10
    s_np = np.linalg.svd(A, compute_uv=False)
    np.testing.assert_allclose(np.sort(s, axis=1)[:, ::-1], s_np, atol=tol * s_np[:, :1].max())


@functools.cache
def _elimination_pair():
    """jit(vmap) of the unrolled and the looped elimination (solve and det)."""
    from jaxservo._linalg import det_small, solve_small

    def both(A, b):
        return [(*solve_small(A, b, loop=loop), det_small(A, loop=loop)) for loop in (False, True)]

    return jax.jit(jax.vmap(both))


@pytest.mark.parametrize("dtype,tol", [(np.float64, 1e-12), (np.float32, 2e-5)])
def test_looped_elimination_equals_the_unrolled_and_numpy(dtype, tol):
    """solve_small / det_small with ``loop=True`` (the arm's 6 x 6 systems) give
    the unrolled forms' pivoting decisions and results, and NumPy's, to ``tol``
    relative, on 64 random matrices with column scales over four decades, an
    eighth of them singular (ok False, x zero, det about zero)."""
    rng = np.random.default_rng(11)
    A = rng.normal(size=(64, 6, 6)) * rng.uniform(0.01, 100, size=(64, 1, 6))
    A[::8, :, 4] = 3.0 * A[::8, :, 1]
    b = rng.normal(size=(64, 6))
    (x0, ok0, d0), (x1, ok1, d1) = _elimination_pair()(jnp.asarray(A, dtype), jnp.asarray(b, dtype))
    np.testing.assert_array_equal(np.asarray(ok0), np.asarray(ok1))
    assert not np.asarray(ok1)[::8].any() and np.asarray(ok1)[1::8].all()
    assert not np.asarray(x1)[::8].any()
    x_np = np.linalg.solve(A[1::8], b[1::8, :, None])[..., 0]
    scale = np.abs(x_np).max(axis=1, keepdims=True) * np.linalg.cond(A[1::8])[:, None]
    for x in (x0, x1):
        assert (np.abs(np.asarray(x, np.float64)[1::8] - x_np) / scale).max() < tol
    d_np = np.linalg.det(A)
    d_scale = np.prod(np.linalg.norm(A, axis=1), axis=1)  # Hadamard's bound on |det|
    for d in (d0, d1):
        assert (np.abs(np.asarray(d, np.float64) - d_np) / d_scale).max() < tol


def test_looped_elimination_differentiates_in_closed_form():
    """Reverse mode through the loops (the tuning gradient's path through the
    arm's joint velocities), float64, 1e-10 relative: for ``x = A^-1 b`` and a
    random ``w``, ``d(w . x)/db = A^-T w`` and ``d(w . x)/dA = -(A^-T w) x^T``;
    ``d det(A) / dA = det(A) A^-T``."""
    from jaxservo._linalg import det_small, solve_small

    rng = np.random.default_rng(5)
    A, b, w = rng.normal(size=(6, 6)), rng.normal(size=6), rng.normal(size=6)
    f = jax.jit(
        lambda A, b: (
            jax.grad(lambda A, b: jnp.asarray(w) @ solve_small(A, b, loop=True)[0], argnums=(0, 1))(A, b),
            jax.grad(lambda A: det_small(A, loop=True))(A),
        )
    )
    g_A, g_b, g_det = (np.asarray(g) for g in jax.tree.leaves(f(jnp.asarray(A), jnp.asarray(b))))
    y = np.linalg.solve(A.T, w)
    x = np.linalg.solve(A, b)
    np.testing.assert_allclose(g_b, y, rtol=1e-10)
    np.testing.assert_allclose(g_A, -np.outer(y, x), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(g_det, np.linalg.det(A) * np.linalg.inv(A).T, rtol=1e-10, atol=1e-12)


@functools.cache
def _pinv_pair(dtype_name):
    """jit(vmap) of the fast thresholded solve and of the SVD it must equal."""
    from jaxservo._linalg import pinv_small, pinv_solve

    fast = jax.jit(jax.vmap(lambda A, b: pinv_solve(A, b, rcond=1e-6)))
    svd = jax.jit(jax.vmap(lambda A, b: pinv_small(A, rcond=1e-6) @ b))
    return fast, svd


def _pinv_batch(rng, n, dtype):
    """(n, 8, 6) matrices with column scales over four decades: full rank, a
    repeated column (rank 5), a column scaled to 1e-8 of the rest (dropped by
    the threshold), all-zero, and non-finite entries; and right-hand sides."""
    A = rng.normal(size=(n, 8, 6)) * rng.uniform(0.01, 100, size=(n, 1, 6))
    kind = rng.integers(0, 6, size=n)
    A[kind == 1, :, 5] = 3.0 * A[kind == 1, :, 2]
    A[kind == 2, :, 4] *= 1e-8 / np.abs(A[kind == 2]).max(axis=(1, 2))[:, None]
    A[kind == 3] = 0.0
    A[kind == 4, 3, 1] = np.nan
    return A.astype(dtype), rng.normal(size=(n, 8)).astype(dtype), kind


@pytest.mark.tier2
@pytest.mark.parametrize("dtype,tol", [(np.float64, 1e-11), (np.float32, 2e-4)])
def test_pinv_solve_equals_thresholded_svd(dtype, tol):
    """The QR fast path of the default pseudo-inverse gives the thresholded SVD's
    ``pinv(A) b`` wherever it certifies full rank, and falls back to the SVD
    itself elsewhere (rank-deficient, a singular value under the threshold,
    zero, NaN), in one batch: relative to ``|pinv(A) b|`` within ``tol``, and
    bit-identical where the SVD was used."""
    fast, svd = _pinv_pair(np.dtype(dtype).name)
    A, b, kind = _pinv_batch(np.random.default_rng(11), 96, dtype)
    x_fast, x_svd = np.asarray(fast(A, b), np.float64), np.asarray(svd(A, b), np.float64)
    fin = np.isfinite(x_svd).all(axis=1)
    assert np.array_equal(fin, np.isfinite(x_fast).all(axis=1))
    scale = np.maximum(np.abs(x_svd).max(axis=1), 1e-30)
    err = np.where(fin[:, None], np.abs(x_fast - x_svd), 0.0).max(axis=1) / scale
    assert err.max() < tol, (err.max(), kind[np.argmax(err)])
    # The repeated-column, tiny-column and zero matrices went through the SVD.
    np.testing.assert_array_equal(x_fast[np.isin(kind, (1, 2, 3))], x_svd[np.isin(kind, (1, 2, 3))])
    # Against NumPy's LAPACK pseudo-inverse on the finite matrices (float64 only).
    if dtype == np.float64:
        ok = np.isfinite(A).all(axis=(1, 2))
        ref = np.stack([np.linalg.pinv(a, rcond=1e-6) @ v for a, v in zip(A[ok], b[ok], strict=True)])
        np.testing.assert_allclose(x_fast[ok], ref, atol=1e-10 * np.abs(ref).max())


@pytest.mark.tier2
def test_pinv_solve_derivatives():
    """Forward and reverse derivatives of the fast solve (custom JVP, constant
    rank) equal jacfwd through the Jacobi SVD, full rank and rank-deficient,
    and central differences where the rank is full."""
    from jaxservo._linalg import pinv_small, pinv_solve

    A, b, kind = _pinv_batch(np.random.default_rng(12), 24, np.float64)
    keep = np.isin(kind, (0, 1))  # full rank, and a rank kept under perturbation
    A, b, kind = jnp.asarray(A[keep]), jnp.asarray(b[keep]), kind[keep]
    fast = lambda A, b: pinv_solve(A, b, rcond=1e-6)  # noqa: E731
    svd = lambda A, b: pinv_small(A, rcond=1e-6) @ b  # noqa: E731
    jf = jax.vmap(jax.jacfwd(fast, argnums=(0, 1)))(A, b)
    jr = jax.vmap(jax.jacrev(fast, argnums=(0, 1)))(A, b)
    js_ = jax.vmap(jax.jacfwd(svd, argnums=(0, 1)))(A, b)
    for f, r, s in zip(jf, jr, js_, strict=True):
        scale = float(jnp.max(jnp.abs(s)))
        np.testing.assert_allclose(f, s, atol=1e-9 * scale)
        np.testing.assert_allclose(r, f, atol=1e-12 * scale)
    # Central differences along a random direction, full-rank matrices.
    rng = np.random.default_rng(13)
    dA, db = jnp.asarray(rng.normal(size=A.shape)), jnp.asarray(rng.normal(size=b.shape))
    h = 1e-6
    fd = (jax.vmap(fast)(A + h * dA, b + h * db) - jax.vmap(fast)(A - h * dA, b - h * db)) / (2 * h)
    jv = jnp.einsum("nkij,nij->nk", jf[0], dA) + jnp.einsum("nki,ni->nk", jf[1], db)
    full = kind == 0
    np.testing.assert_allclose(jv[full], fd[full], rtol=1e-5, atol=1e-7 * float(jnp.max(jnp.abs(jv))))


@pytest.mark.tier2
def test_servo_loop_has_no_lapack_call():
    """The IBVS step lowers to plain arithmetic: jaxlib's batched LAPACK kernels
    deadlocked when two host devices called them at once (``gesdd`` in the old
    pseudo-inverse), and sharded studies rely on there being none."""
    cam, face = js.flea3(), js.square(0.02)

    def step(L, uv):
        return ibvs.pinv(L) @ jnp.ones(8), js.depth_from_face(cam, uv, face).z

    L, uv = jnp.ones((2, 8, 6)), jnp.ones((2, 4, 2))
    text = jax.jit(jax.vmap(step)).lower(L, uv).as_text()
    assert "lapack" not in text.lower() and "custom_call" not in text


@pytest.mark.tier2
def test_pinv_normal_equations_match_svd_on_full_rank():
    rng = np.random.default_rng(4)
    L, e = jnp.asarray(rng.normal(size=(8, 6))), jnp.asarray(rng.normal(size=8))
    np.testing.assert_allclose(
        ibvs.pinv_apply(L, e, method="normal"), np.linalg.pinv(np.asarray(L)) @ np.asarray(e), atol=1e-10
    )
    np.testing.assert_allclose(
        ibvs.pinv_apply(L, e, method="normal", damping=0.1), ibvs.pinv(L, damping=0.1) @ e, atol=1e-10
    )
    with pytest.raises(ValueError, match="method"):
        ibvs.pinv_apply(L, e, method="qr")


def test_adaptive_gain():
    g = ibvs.Gain(4.0, 0.4, 30.0)
    np.testing.assert_allclose(g(jnp.asarray(0.0)), 4.0)
    np.testing.assert_allclose(g(jnp.asarray(1e3)), 0.4)
    slope = jax.grad(g)(jnp.asarray(0.0))
    np.testing.assert_allclose(slope, -30.0)
    np.testing.assert_allclose(ibvs.constant_gain(0.5)(jnp.asarray(3.0)), 0.5)


def test_saturation_scales_uniformly():
    v = jnp.array([2.0, 0.5, 0.0, 0.0, 0.0, 0.1])
    s = ibvs.saturate(v)
    np.testing.assert_allclose(s, v / 2.0)
    w = jnp.array([0.1, 0.0, 0.0, 0.0, 3.0, 0.0])
    np.testing.assert_allclose(ibvs.saturate(w), w / (3.0 / (np.pi / 2)))
    small = jnp.array([0.1, 0.0, 0.0, 0.0, 0.2, 0.0])
    np.testing.assert_allclose(ibvs.saturate(small), small)


def test_depth_rules():
    xy = jnp.array([[0.1, 0.0], [0.0, 0.1], [-0.1, 0.0]])
    xs = jnp.array([[0.05, 0.0], [0.0, 0.05], [-0.05, 0.0]])
    zt, ze, zs = jnp.full(3, 0.5), jnp.full(3, 0.6), jnp.full(3, 0.4)
    L = ibvs.interaction_matrix
    expect = {
        "true": L(xy, zt),
        "current": L(xy, ze),
        "desired": L(xs, zs),
        "paper": L(xy, 0.5 * (zs + ze)),
        "mean": 0.5 * (L(xy, ze) + L(xs, zs)),
        "constant": L(xy, jnp.full(3, 0.7)),
    }
    for name, want in expect.items():
        got = ibvs.estimated_interaction(name, xy, xs, z_true=zt, z_est=ze, z_star=zs, z_const=0.7)
        np.testing.assert_allclose(got, want, atol=1e-15)
    with pytest.raises(ValueError, match="depth rule"):
        ibvs.rule_index("median")


def test_interaction_forms_and_depth_sources():
    """Every form at every source is the closed form; a traced (vmapped) index
    selects the same matrix; each legacy rule is its pair."""
    xy = jnp.array([[0.1, 0.0], [0.0, 0.1], [-0.1, 0.0]])
    xs = jnp.array([[0.05, 0.0], [0.0, 0.05], [-0.05, 0.0]])
    zt, ze, zs = jnp.full(3, 0.5), jnp.full(3, 0.6), jnp.full(3, 0.4)
    L = ibvs.interaction_matrix
    L_first = L(xy * 1.3, jnp.full(3, 0.9))
    depth = {"true": zt, "estimated": ze, "constant": jnp.full(3, 0.7)}
    for source, Z in depth.items():
        np.testing.assert_array_equal(ibvs.depths_of(source, z_true=zt, z_est=ze, z_const=0.7), Z)
        want = {
            "current": L(xy, Z),
            "desired": L(xs, zs),
            "mean": 0.5 * (L(xy, Z) + L(xs, zs)),
            "paper": L(xy, 0.5 * (zs + Z)),
            "constant": L_first,
        }
        for form, expect in want.items():
            got = ibvs.interaction_estimate(form, xy, xs, Z, zs, L_first)
            np.testing.assert_allclose(got, expect, atol=1e-15)
        traced = jax.vmap(lambda i: ibvs.interaction_estimate(i, xy, xs, Z, zs, L_first))(
            jnp.arange(len(ibvs.INTERACTION_FORMS))
        )
        for i, form in enumerate(ibvs.INTERACTION_FORMS):
            np.testing.assert_allclose(traced[i], want[form], atol=1e-15)
    for rule, (form, source) in ibvs.LEGACY_RULES.items():
        Z = depth[source]
        old = ibvs.estimated_interaction(rule, xy, xs, z_true=zt, z_est=ze, z_star=zs, z_const=0.7)
        np.testing.assert_array_equal(old, ibvs.interaction_estimate(form, xy, xs, Z, zs))
    with pytest.raises(ValueError, match="interaction"):
        ibvs.form_index("median")
    with pytest.raises(ValueError, match="depth_source"):
        ibvs.source_index("guess")


def test_legacy_rule_keyword_maps_to_its_pair():
    """``Episode(rule=...)`` (deprecated) warns and stores the pair's indices."""
    with pytest.warns(DeprecationWarning, match="rule"):
        old = _episode_fields(rule="constant")
    new = _episode_fields(interaction="current", depth_source="constant")
    assert int(old.interaction) == int(new.interaction) == 0
    assert int(old.depth_source) == int(new.depth_source) == ibvs.DEPTH_SOURCES.index("constant")
    with pytest.raises(ValueError, match="either"):
        with pytest.warns(DeprecationWarning):
            _episode_fields(rule="paper", interaction="paper")


def _episode_fields(**kw):
    z = jnp.zeros(3)
    return Episode(
        R_w_c=jnp.eye(3),
        t_w_c=z,
        R_w_o=jnp.eye(3),
        t_w_o=z,
        uv_star=jnp.zeros((4, 2)),
        z_star=jnp.ones(4),
        gain=ibvs.constant_gain(0.5),
        **kw,
    )


@pytest.mark.tier2
def test_continuity_term_starts_from_zero():
    L = jnp.asarray(np.random.default_rng(2).normal(size=(8, 6)))
    e = jnp.asarray(np.random.default_rng(3).normal(size=8)) * 0.01
    ctrl = ibvs.ibvs_controller(ibvs.constant_gain(0.5), continuity_rate=5.0)
    state = ctrl.init(L, e)
    v, state = ctrl.step(L, e, state, 0.01)
    np.testing.assert_allclose(v, 0.0, atol=1e-15)
    plain = ibvs.ibvs_controller(ibvs.constant_gain(0.5))
    v_plain, _ = plain.step(L, e, plain.init(L, e), 0.01)
    np.testing.assert_allclose(v_plain, -0.5 * np.linalg.pinv(np.asarray(L)) @ np.asarray(e), atol=1e-12)


# ---------------------------------------------------------------------------
# The free-flying camera.

CAM = js.flea3()
FACE = js.square(0.02)
DT = 0.01


def _settings(**kw) -> ServoSettings:
    """The free camera at 1 / DT (100 Hz), saturation at 1 m/s and 90 deg/s."""
    return ServoSettings(js.VisionSettings(rate=1 / DT, v_max=1.0, w_max=float(np.pi / 2), **kw))


def _episode(rule, *, rounding=False, noise=0.0, dx=0.01, rz=0.1, gain=0.5, z=0.35):
    """Target at the world origin; desired camera 0.35 m in front, fronto-parallel;
    ``rule`` a legacy name, given as its (interaction, depth_source) pair."""
    R_w_o, t_w_o = jnp.eye(3), jnp.zeros(3)
    # Desired camera: looking along world +z at the target from z = -0.35.
    R_w_cs, t_w_cs = jnp.eye(3), jnp.array([0.0, 0.0, -z])
    p_cs = transform_points(R_w_cs.T, -R_w_cs.T @ t_w_cs, FACE.vertices())
    R_w_c = so3_exp(jnp.array([0.0, 0.0, rz]))
    t_w_c = t_w_cs + jnp.array([dx, -dx, -0.02])
    return Episode(
        R_w_c=R_w_c,
        t_w_c=t_w_c,
        R_w_o=R_w_o,
        t_w_o=t_w_o,
        uv_star=js.project(CAM, p_cs),
        z_star=p_cs[:, 2],
        interaction=ibvs.rule_pair(rule)[0],
        depth_source=ibvs.rule_pair(rule)[1],
        gain=ibvs.constant_gain(gain),
        noise_px=jnp.asarray(noise),
        rounding=jnp.asarray(rounding),
        z_const=jnp.asarray(z),
    )


@functools.cache
def _batched(steps):
    return jax.jit(
        jax.vmap(lambda ep, k: rollout(CAM, FACE, ep, k, steps=steps, settings=_settings(threshold=1e-12)))
    )


def _run(episodes, steps=400):
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *episodes)
    keys = jax.random.split(jax.random.PRNGKey(0), len(episodes))
    return _batched(steps)(batch, keys)


def test_small_displacement_decays_at_the_gain_rate():
    gain = 0.5
    r = _run([_episode("true", dx=0.002, rz=0.01, gain=gain)])
    err = np.asarray(r.history.feature_error[0])
    # |e|^2 decays as exp(-2 lambda t) for exact L; per step (1 - lambda dt)^2 to first order.
    ratio = err[51:151] / err[50:150]
    np.testing.assert_allclose(ratio, np.exp(-2 * gain * DT), rtol=2e-3)


@pytest.mark.tier2
def test_estimated_depth_without_noise_matches_true_depth_and_rounding_is_bounded():
    eps = [_episode("true"), _episode("current"), _episode("current", rounding=True), _episode("paper")]
    r = _run(eps, steps=1500)
    h = r.history
    # Noise-free estimates are exact, so "current" runs as "true" does.
    np.testing.assert_allclose(h.t_w_c[1], h.t_w_c[0], atol=1e-9)
    # Fronto-parallel views are P3P double roots, where float64 keeps ~sqrt(eps).
    np.testing.assert_allclose(h.z_est[1], h.z_true[1], rtol=1e-7)
    err = np.asarray(h.feature_error)
    for i in (0, 1, 3):  # exp(-2 lambda t) over 15 s at lambda = 0.5: about 3e-7
        assert err[i, -1] < 1e-6 * err[i, 0]
    # Rounding: the error settles at the rounding level (half a pixel per coordinate).
    final = float(h.feature_error[2][-1])
    bound = 8 * (0.5 / float(CAM.fx)) ** 2  # 8 coordinates, each off by at most 0.5 px
    assert final <= bound
    assert np.all(np.isfinite(np.asarray(h.v_c)))


@pytest.mark.parametrize("rule", ["current", "paper", "desired", "mean"])
def test_rotation_by_pi_about_the_optical_axis(rule):
    """Chaumette's classic case. Centred square, current features s = -s*, so
    e = 2 s = -2 s*, all depths Z. Since L(s, Z) (0, 0, Z, 0, 0, 0) = s and L has
    full rank, pinv(L(s)) s = (0, 0, Z, 0, 0, 0):
    - current (and the paper's rule, whose depth is also Z): v = -2 lam Z e_z,
      a pure retreat along the optical axis, no rotation;
    - desired: v = +2 lam Z e_z, a pure advance;
    - mean: the v_z and w_z columns of (L(s) + L(s*)) / 2 cancel and L_hat^T e = 0,
      so v = 0: the camera does not move at all."""
    Z, lam = 0.35, 0.5
    p_star = FACE.vertices() + jnp.array([0.0, 0.0, Z])[None, :]
    xs = p_star[:, :2] / Z
    xy = -xs
    zz = jnp.full(4, Z)
    L_hat = ibvs.estimated_interaction(rule, xy, xs, z_true=zz, z_est=zz, z_star=zz, z_const=Z)
    e = (xy - xs).reshape(-1)
    ctrl = ibvs.ibvs_controller(ibvs.constant_gain(lam))
    v, _ = ctrl.step(L_hat, e, ctrl.init(L_hat, e), DT)
    expect = {
        "current": [0, 0, -2 * lam * Z, 0, 0, 0],
        "paper": [0, 0, -2 * lam * Z, 0, 0, 0],
        "desired": [0, 0, 2 * lam * Z, 0, 0, 0],
        "mean": [0, 0, 0, 0, 0, 0],
    }[rule]
    np.testing.assert_allclose(v, expect, atol=1e-10)  # rank-deficient for "mean": roundoff ~1e-11


@pytest.mark.tier2
def test_batch_over_rules_gains_and_noise():
    """One compiled rollout, vmapped over depth rules, gains and noise levels."""
    eps = [
        _episode("desired", gain=0.8),
        _episode("mean", gain=0.3),
        _episode("constant", noise=0.3),
        _episode("current", rounding=True, noise=0.2),
    ]
    r = _run(eps, steps=400)
    assert r.history.uv.shape == (4, 400, 4, 2)
    assert r.history.R_w_c.shape == (4, 400, 3, 3)
    err = np.asarray(r.history.feature_error)
    assert np.all(np.isfinite(err))
    assert np.all(err[:, -1] < err[:, 0])  # every setting reduces the error
    # Converged steps are masked: once inactive, the pose stays and the twist is zero.
    for i in range(4):
        act = np.asarray(r.history.active[i])
        if not act.all():
            k = int(np.argmin(act))
            assert int(r.converged_step[i]) == k
            np.testing.assert_array_equal(np.asarray(r.history.v_c[i, k:]), 0.0)


@pytest.mark.tier2
def test_visp_settings_one_step():
    """One ViSP-style iteration by hand: measure, v = -lam pinv(L) e, saturate,
    wMc <- wMc exp(v dt)."""
    ep = _episode("current", dx=0.05, rz=0.5, gain=20.0)  # a high gain: saturation is active
    r = rollout(CAM, FACE, ep, jax.random.PRNGKey(0), steps=2, settings=VISP)
    p_w = FACE.vertices()
    p_c = js.world_to_camera(js.Pose(ep.R_w_c, ep.t_w_c), p_w)
    xy, xs = p_c[:, :2] / p_c[:, 2:3], js.normalize(CAM, ep.uv_star)
    e = np.asarray((xy - xs).reshape(-1))
    L = np.asarray(ibvs.interaction_matrix(xy, p_c[:, 2]))
    v = -20.0 * np.linalg.pinv(L, rcond=1e-6) @ e
    limits = np.array([1.0] * 3 + [np.pi / 2] * 3)
    ratio = np.max(np.abs(v) / limits)
    assert ratio > 1.0  # this step is saturated
    v = v / ratio
    np.testing.assert_allclose(r.history.v_c[0], v, atol=1e-9)
    R, t = se3_exp(jnp.asarray(v) * 0.04)
    np.testing.assert_allclose(r.history.t_w_c[1], ep.t_w_c + ep.R_w_c @ t, atol=1e-12)
    np.testing.assert_allclose(r.history.R_w_c[1], ep.R_w_c @ R, atol=1e-12)


@pytest.mark.tier2
def test_cuboid_face_target():
    """Servo on the +z face of a cuboid: the same loop, vertices off the object origin."""
    cub = js.Cuboid(0.03, 0.02, 0.05)
    target = Target.of_cuboid(cub, 1)  # z = +c/2, outward +z
    # Object frame turned so the face looks at the camera (its normal along world -z).
    R_w_o = so3_exp(jnp.array([np.pi, 0.0, 0.0]))
    p_w = target.p_o @ R_w_o.T
    t_w_cs = jnp.array([0.0, 0.0, float(jnp.min(p_w[:, 2])) - 0.3])
    p_cs = p_w - t_w_cs[None, :]
    ep = _episode("current")._replace(
        R_w_o=R_w_o,
        t_w_o=jnp.zeros(3),
        uv_star=js.project(CAM, p_cs),
        z_star=p_cs[:, 2],
        t_w_c=t_w_cs + jnp.array([0.01, -0.01, -0.02]),
    )
    r = rollout(CAM, target, ep, jax.random.PRNGKey(0), steps=600, settings=_settings(threshold=1e-12))
    err = np.asarray(r.history.feature_error)
    # With 8 features for 6 DOF, L pinv(L) is a projector: the decay is not purely
    # exponential once L changes along the path; require a 300-fold reduction.
    assert err[-1] < 3e-3 * err[0]
    np.testing.assert_allclose(
        r.history.t_w_c[-1], t_w_cs, atol=2e-3
    )  # near the desired pose (2 cm off at start)
    np.testing.assert_allclose(r.history.z_est[0], r.history.z_true[0], rtol=1e-7)


@pytest.mark.tier2
def test_largest_shipped_batch_runs():
    """Batch 4096 (the benchmark's largest) with the default SVD pseudo-inverse:
    batched LAPACK calls were seen to hang at this size elsewhere."""
    ep = _episode("current", rounding=True)
    batch = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (4096,) + jnp.shape(x)), ep)
    keys = jax.random.split(jax.random.PRNGKey(1), 4096)
    f = jax.jit(
        jax.vmap(lambda e, k: rollout(CAM, FACE, e, k, steps=20, settings=_settings(threshold=1e-10)))
    )
    r = f(batch, keys)
    assert r.history.feature_error.shape == (4096, 20)
    assert bool(jnp.all(jnp.isfinite(r.history.v_c)))
    assert bool(jnp.all(r.history.feature_error[:, -1] < r.history.feature_error[:, 0]))


@pytest.mark.tier2
def test_continuity_term_in_the_rollout_starts_from_zero_under_noise():
    ep = _episode("current", rounding=True, noise=0.5)._replace(mu=jnp.asarray(4.0))
    r = rollout(CAM, FACE, ep, jax.random.PRNGKey(3), steps=3, settings=_settings(threshold=1e-10))
    np.testing.assert_allclose(r.history.v_c[0], 0.0, atol=1e-12)  # ulps; 0.5 px noise would give ~1e-3
    assert float(jnp.max(jnp.abs(r.history.v_c[1]))) > 0


def _twice_the_gain(gain, settings, mu):
    """A user-defined control law (docs/extending.md): the IBVS law at twice the gain."""
    doubled = ibvs.Gain(2 * gain.l0, 2 * gain.linf, 2 * gain.l0_slope)
    return ibvs.ibvs_controller(doubled, rcond=settings.rcond, v_max=settings.v_max, w_max=settings.w_max)


@pytest.mark.tier2
def test_settings_controller_hook_replaces_the_law():
    """ServoSettings.controller builds the law from the episode's gain: the IBVS law
    at twice the gain runs exactly as the default law with the gain doubled."""
    s = _settings(threshold=1e-12)
    one = lambda ep, settings: rollout(CAM, FACE, ep, jax.random.PRNGKey(0), steps=60, settings=settings)  # noqa: E731
    custom = one(_episode("true", gain=0.4), s._replace(vision=s.vision._replace(controller=_twice_the_gain)))
    doubled = one(_episode("true", gain=0.8), s)
    plain = one(_episode("true", gain=0.4), s)
    np.testing.assert_allclose(custom.history.t_w_c, doubled.history.t_w_c, rtol=0, atol=1e-14)
    assert np.abs(np.asarray(custom.history.t_w_c - plain.history.t_w_c)).max() > 1e-4


@pytest.mark.tier2
def test_continuity_rate_is_a_per_episode_value():
    """``mu`` is traced: one compiled rollout takes a batch of rates (and other
    values later) without recompiling; each starts at zero twist, and a faster
    rate leaves the continuity term sooner (a larger second twist)."""
    f = jax.jit(jax.vmap(lambda e, k: rollout(CAM, FACE, e, k, steps=3, settings=_settings(threshold=1e-10))))
    mus = jnp.asarray([1.0, 4.0, 16.0])
    eps = [_episode("current")._replace(mu=m) for m in mus]
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *eps)
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    r = f(batch, keys)
    np.testing.assert_allclose(r.history.v_c[:, 0], 0.0, atol=1e-12)
    second = np.linalg.norm(np.asarray(r.history.v_c[:, 1]), axis=-1)
    assert second[0] < second[1] < second[2]
    r2 = f(batch._replace(mu=mus * 2), keys)
    assert f._cache_size() == 1  # new values, the same executable
    assert not np.allclose(r2.history.v_c[:, 1], r.history.v_c[:, 1])


def _svd_law(gain, settings, mu):
    """The IBVS law with the pseudo-inverse taken by the Jacobi SVD itself (the
    default before the certified QR path): the oracle of the next test."""
    from jaxservo._linalg import pinv_small

    def step(L_hat, e, state, dt):
        u = pinv_small(L_hat, rcond=settings.rcond) @ e
        v = ibvs.saturate(-gain(jnp.max(jnp.abs(u))) * u, v_max=settings.v_max, w_max=settings.w_max)
        return v, state

    return ibvs.Controller(lambda L_hat, e: ibvs.ControllerState(jnp.zeros((), e.dtype), e[:6]), step)


@pytest.mark.tier2
def test_default_pseudo_inverse_gives_the_svd_trajectories():
    """The default law (QR where full rank is certified, the SVD elsewhere) and
    the law on the SVD alone give the same trajectories over 200 steps of 25 Hz
    from 16 poses with integer pixels and the paper's depth estimate, each
    interaction form: camera positions within 1e-9 m, twists within 1e-7 of their
    size (the rounding of pixels did not flip anywhere)."""
    s = ServoSettings(js.VisionSettings(rate=25.0, v_max=1.0, w_max=float(np.pi / 2)))
    svd = s._replace(vision=s.vision._replace(controller=_svd_law))
    rng = np.random.default_rng(5)
    eps = []
    for k in range(16):
        form = ibvs.INTERACTION_FORMS[k % 4]
        ep = _episode(
            "current", rounding=True, dx=float(rng.uniform(-0.03, 0.03)), rz=float(rng.uniform(-0.5, 0.5))
        )
        eps.append(
            ep._replace(interaction=ibvs.form_index(form), depth_source=ibvs.source_index("estimated"))
        )
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *eps)
    keys = jax.random.split(jax.random.PRNGKey(0), 16)
    run = lambda settings: (
        jax.jit(  # noqa: E731
            jax.vmap(lambda e, k: rollout(CAM, FACE, e, k, steps=200, settings=settings))
        )(batch, keys).history
    )
    a, b = run(s), run(svd)
    assert float(jnp.max(jnp.abs(a.t_w_c - b.t_w_c))) < 1e-9
    assert float(jnp.max(jnp.abs(a.v_c - b.v_c))) < 1e-7 * float(jnp.max(jnp.abs(b.v_c)))
    np.testing.assert_array_equal(a.uv, b.uv)
    assert float(jnp.max(jnp.abs(a.t_w_c[:, -1] - a.t_w_c[:, 0]))) > 0.01  # the camera moved
