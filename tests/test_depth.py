"""The depth solvers: the paper's claims, oracles, bad input, gradients, batching, float32."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

import jaxservo as js

from ._problems import face_solver, project, random_squares, triplet_solver, two_triplet_solver

TABLES = {  # paper Tables I-III / IV-VI: camera-frame points (x, y, z) [m]
    "I": [(0.8, 0.4, 0.1), (-0.3, -0.5, 0.2), (0.5, -0.2, 0.4)],
    "II": [(0.3, 0.08, 0.8), (0.4, -0.1, 0.7), (-0.2, 0.3, 0.6)],
    "III": [(0.03, 0.04, 0.5), (0.04, -0.1, 0.6), (0.0, 0.0, 0.3)],
}
EXACT64 = 1e-12  # float64 relative depth error from exact pixels ("zero error")
PAPER_INTEGER_BOUND = 0.02  # the paper: error below 2 % with integer pixels


def _table(name):
    P = np.asarray(TABLES[name])
    d = np.linalg.norm(P[[0, 0, 1]] - P[[1, 2, 2]], axis=-1)
    return P, d


@pytest.mark.parametrize("name", list(TABLES))
def test_tables_real_pixels_zero_error(name):
    P, d = _table(name)
    uv = project(P[None])
    r = triplet_solver(jnp.float64, with_prior=True)(
        jnp.asarray(uv), jnp.asarray(d[None]), jnp.asarray(P[None, :, 2])
    )
    assert bool(r.valid[0])
    np.testing.assert_allclose(r.z[0], P[:, 2], rtol=EXACT64)


@pytest.mark.parametrize("name", list(TABLES))
def test_tables_integer_pixels_below_two_percent(name):
    P, d = _table(name)
    uv = np.round(project(P[None]))
    r = triplet_solver(jnp.float64)(jnp.asarray(uv), jnp.asarray(d[None]))
    cands = np.asarray(r.candidates[0])[np.asarray(r.candidate_valid[0])]
    err = np.abs(cands / P[:, 2] - 1).max(axis=1)
    assert err.min() < PAPER_INTEGER_BOUND


def test_newton_from_naive_start_lands_on_a_negative_root_table_one():
    P, d = _table("I")
    uv = project(P[None])
    r = triplet_solver(jnp.float64, method="newton")(jnp.asarray(uv), jnp.asarray(d[None]))
    z = np.asarray(r.candidates[0, 0])
    assert np.any(z < 0)  # the paper's iteration from z0 = 0.5 converges to a root behind the camera
    g = np.linalg.norm(
        z[[0, 0, 1], None] * (P / P[:, 2:3])[[0, 0, 1]] - z[[1, 2, 2], None] * (P / P[:, 2:3])[[1, 2, 2]],
        axis=-1,
    )
    np.testing.assert_allclose(g, d, rtol=1e-9)  # ...and it is a genuine root of (17)-(19)
    assert not bool(r.valid[0])
    # The closed-form start finds the true root among its candidates.
    rc = triplet_solver(jnp.float64)(jnp.asarray(uv), jnp.asarray(d[None]))
    cands = np.asarray(rc.candidates[0])[np.asarray(rc.candidate_valid[0])]
    assert np.abs(cands / P[:, 2] - 1).max(axis=1).min() < EXACT64


def test_newton_from_nearby_start_converges():
    P, d = _table("II")
    cam = js.flea3()
    m = js.ray(cam, jnp.asarray(project(P[None])[0]))
    z, conv, _, used = js.newton_triplet(jnp.asarray(P[:, 2] * 1.1), m, jnp.asarray(d), 20)
    assert bool(conv) and 0 < int(used) <= 8
    np.testing.assert_allclose(z, P[:, 2], rtol=EXACT64)


def test_prior_selects_the_tracked_root():
    P, d = _table("II")
    uv = jnp.asarray(project(P[None]))
    r = triplet_solver(jnp.float64)(uv, jnp.asarray(d[None]))
    cands = np.asarray(r.candidates[0])[np.asarray(r.candidate_valid[0])]
    assert len(cands) >= 2
    for c in cands:
        rp = triplet_solver(jnp.float64, with_prior=True)(
            uv, jnp.asarray(d[None]), jnp.asarray(c[None] * 1.01)
        )
        np.testing.assert_allclose(rp.z[0], c, rtol=1e-12)


@pytest.mark.tier2
@pytest.mark.parametrize("dtype,tol_median,tol_max", [(jnp.float64, 1e-13, 1e-10), (jnp.float32, 1e-6, 5e-3)])
def test_face_exact_pixels(dtype, tol_median, tol_max):
    P = random_squares(seed=21, n=400)
    uv = jnp.asarray(project(P), dtype)
    for f in (face_solver(dtype), face_solver(dtype, "paper")):
        r = f(uv, jnp.full(len(P), 0.02, dtype))
        assert r.z.dtype == dtype
        assert bool(jnp.all(r.valid))
        err = np.abs(np.asarray(r.z, np.float64) / P[..., 2] - 1)
        assert np.median(err) < tol_median
        assert err.max() < tol_max


@pytest.mark.tier2
@pytest.mark.parametrize("depth_range", [(0.24, 0.29), (0.59, 0.64)])
def test_face_rounded_pixels_match_rounding_prediction(depth_range):
    """docs/model.md section 3: sigma_Z / Z ~ 0.41 Z / (f L) from rounding alone."""
    P = random_squares(seed=22, n=1500, depth_range=depth_range, max_tilt=0.5)
    uv = jnp.asarray(np.round(project(P)))
    r = face_solver(jnp.float64)(uv, jnp.full(len(P), 0.02))
    assert float(jnp.mean(r.valid)) > 0.99
    err = (np.asarray(r.z) / P[..., 2] - 1)[np.asarray(r.valid)]
    rms = np.sqrt(np.mean(err**2))
    pred = 0.41 * np.mean(depth_range) / (float(js.flea3().fx) * 0.02)
    assert 0.5 * pred < rms < 1.3 * pred
    assert np.all(np.isfinite(np.asarray(r.z)))


@pytest.mark.tier2
def test_two_triplet_difference_rounded_and_exact():
    P = random_squares(seed=23, n=800, depth_range=(0.34, 0.39), max_tilt=0.5)
    uv = project(P)
    exact = two_triplet_solver(jnp.float64)(jnp.asarray(uv), jnp.full(len(P), 0.02))
    assert float(jnp.max(exact.relative_difference)) < 1e-9
    rounded = two_triplet_solver(jnp.float64)(jnp.asarray(np.round(uv)), jnp.full(len(P), 0.02))
    rel = np.asarray(rounded.relative_difference)
    assert 1e-4 < np.median(rel) < 0.0122  # non-zero, and typically inside the paper's 1.22 %
    # Each triplet on its own picks the true root (errors of rounding size, not of a wrong root).
    z = P[..., 2]
    assert np.abs(np.asarray(rounded.z_123) / z[:, :3] - 1).max() < 0.05
    assert np.abs(np.asarray(rounded.z_124) / z[:, [0, 1, 3]] - 1).max() < 0.05


# ---------------------------------------------------------------------------
# Bad input: valid = False, finite values, finite gradients.

_UV = np.array([[600.0, 480.0], [700.0, 490.0], [610.0, 580.0], [710.0, 590.0]])
_BAD_TRIPLETS = {
    "nan": (_UV[:3].copy().astype(float), [0.02, 0.02, 0.0283]),
    "inf": (_UV[:3].copy(), [0.02, 0.02, 0.0283]),
    "coincident": (_UV[[0, 0, 2]], [0.02, 0.02, 0.0283]),
    # A proper triangle seen along coplanar rays: only the ray test can reject it.
    "collinear": (np.array([[600.0, 480.0], [650.0, 480.0], [700.0, 480.0]]), [0.02, 0.02, 0.0283]),
    "zero_distance": (_UV[:3], [0.0, 0.02, 0.0283]),
    "negative_distance": (_UV[:3], [-0.02, 0.02, 0.0283]),
    "not_a_triangle": (_UV[:3], [0.02, 0.02, 0.05]),
    "nan_distance": (_UV[:3], [np.nan, 0.02, 0.0283]),
}
_BAD_TRIPLETS["nan"][0][1, 0] = np.nan
_BAD_TRIPLETS["inf"][0][2, 1] = np.inf


@pytest.mark.parametrize("case", list(_BAD_TRIPLETS))
def test_bad_triplet_input(case):
    uv, d = (jnp.asarray(x, jnp.float64) for x in _BAD_TRIPLETS[case])
    cam = js.flea3()
    r = js.depth_from_triplet(cam, uv, d)
    assert not bool(r.valid)
    for leaf in jax.tree_util.tree_leaves(r):
        if jnp.issubdtype(leaf.dtype, jnp.floating) and leaf is not r.residual:
            assert bool(jnp.all(jnp.isfinite(leaf))), case
    g_uv, g_d = jax.grad(lambda u, dd: jnp.sum(js.depth_from_triplet(cam, u, dd).z), argnums=(0, 1))(uv, d)
    assert bool(jnp.all(jnp.isfinite(g_uv))) and bool(jnp.all(jnp.isfinite(g_d)))


@pytest.mark.tier2
@pytest.mark.parametrize("case", ["nan", "coincident", "behind_camera", "negative_side", "zero_side"])
def test_bad_face_input(case):
    cam = js.flea3()
    uv = jnp.asarray(_UV)
    side = 0.02
    visible = None
    if case == "nan":
        uv = uv.at[3, 0].set(jnp.nan)
    elif case == "coincident":
        uv = uv.at[1].set(uv[0])
    elif case == "behind_camera":
        # Points behind the camera project to finite pixels; in_view flags them.
        p_c = jnp.asarray([[0.0, 0.0, -0.3], [0.02, 0.0, -0.3], [0.0, 0.02, -0.3], [0.02, 0.02, -0.3]])
        uv = js.project(cam, p_c)
        visible = js.in_view(cam, p_c)
    elif case == "negative_side":
        side = -1.0
    elif case == "zero_side":
        side = 0.0
    for method in ("refine", "paper"):
        r = js.depth_from_face(cam, uv, js.square(side), visible=visible, method=method)
        assert not bool(r.valid)
        assert bool(jnp.all(jnp.isfinite(r.z))) and bool(jnp.all(jnp.isfinite(r.p_c)))

        def total(u, s, k):
            c = js.Camera(k[0], k[1], k[2], k[3])
            return jnp.sum(js.depth_from_face(c, u, js.square(s), visible=visible, method=method).z)

        grads = jax.grad(total, argnums=(0, 1, 2))(uv, jnp.asarray(side), cam.K[[0, 1, 0, 1], [0, 1, 2, 2]])
        for g in grads:
            assert bool(jnp.all(jnp.isfinite(g))), (case, method)


@pytest.mark.parametrize("prior", [np.inf, np.nan])
def test_non_finite_prior_still_picks_a_good_root(prior):
    P, d = _table("II")
    uv = jnp.asarray(project(P[None])[0])
    r = js.depth_from_triplet(js.flea3(), uv, jnp.asarray(d), z_prior=jnp.full(3, prior))
    good = np.asarray(r.candidates)[np.asarray(r.candidate_valid)]
    assert bool(r.valid)
    assert np.any(np.all(np.isclose(good, np.asarray(r.z), rtol=1e-12), axis=1))


@pytest.mark.tier2
def test_float32_in_stays_float32_under_x64():
    """Python-float sides and float64 distances do not promote a float32 problem."""
    cam = js.flea3(jnp.float32)
    P = random_squares(seed=24, n=1)[0]
    uv = jnp.asarray(project(P[None])[0], jnp.float32)
    tri = js.depth_from_triplet(cam, uv[:3], np.asarray(js.square(0.02).distances(), np.float64))
    assert tri.z.dtype == jnp.float32 and bool(tri.valid)
    for method in ("refine", "paper"):
        face = js.depth_from_face(cam, uv, js.square(0.02), method=method)
        assert face.z.dtype == jnp.float32 and bool(face.valid)
        np.testing.assert_allclose(face.z, P[:, 2], rtol=5e-3)


def test_no_real_root_agrees_with_opencv():
    """Random rays with random (proper) triangles: where OpenCV finds no solution
    in front of the camera, jaxservo reports invalid, and vice versa."""
    from jaxservo.baselines import opencv_p3p

    rng = np.random.default_rng(5)
    n = 400
    uv = np.c_[rng.uniform(0, 1279, (n, 3, 1)), rng.uniform(0, 1023, (n, 3, 1))]
    sides = rng.uniform(0.01, 0.2, (n, 3))
    r = triplet_solver(jnp.float64)(jnp.asarray(uv), jnp.asarray(sides))
    K = np.asarray(js.flea3().K)
    none_cv = 0
    for i in range(n):
        a, b, c = sides[i]
        # An object triangle with those sides: d12 = a, d13 = b, d23 = c.
        x = (a * a + b * b - c * c) / (2 * a)
        y2 = b * b - x * x
        if y2 <= 1e-9:
            continue
        obj = np.array([[0, 0, 0], [a, 0, 0], [x, np.sqrt(y2), 0]])
        cv = opencv_p3p(obj, uv[i], K)
        has_cv = bool(np.any(np.all(cv > 0, axis=1))) if len(cv) else False
        none_cv += not has_cv
        assert bool(r.valid[i]) == has_cv, i
    assert none_cv >= 3  # the no-root case really occurs in this sample (6 with this seed)


# ---------------------------------------------------------------------------
# Gradients through the solution (implicit function theorem) vs finite differences.


def _central_fd(f, x, h):
    """Central differences of ``f`` at ``x`` (1-D) with one step per component."""
    x = np.asarray(x, np.float64)
    h = np.broadcast_to(np.asarray(h, np.float64), x.shape)
    out = []
    for i in range(x.shape[0]):
        e = np.zeros_like(x)
        e[i] = h[i]
        out.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h[i]))
    return np.stack(out, axis=-1)


GRAD_RTOL = 1e-6


def _check_grad(f, blocks, *, reverse=False):
    """Forward mode against central differences, block by block (each block's
    tolerance GRAD_RTOL of its largest difference quotient); with ``reverse``,
    also reverse mode (the transpose of the custom JVP) against forward mode. ``blocks``: (name, value, step) in the order of ``f``'s packed
    1-D argument. One function of all the inputs: three compiles, not three per input."""
    x = jnp.concatenate([jnp.ravel(jnp.asarray(v, jnp.float64)) for _, v, _ in blocks])
    sizes = [int(np.size(v)) for _, v, _ in blocks]
    h = np.concatenate([np.full(n, step) for n, (_, _, step) in zip(sizes, blocks, strict=True)])
    fd = _central_fd(jax.jit(f), x, h)
    jf = np.asarray(jax.jit(jax.jacfwd(f))(x))
    jr = np.asarray(jax.jit(jax.jacrev(f))(x)) if reverse else None
    for (name, _, _), a, b in zip(blocks, np.cumsum([0, *sizes[:-1]]), np.cumsum(sizes), strict=True):
        scale = np.abs(fd[..., a:b]).max()
        assert scale > 0, name
        np.testing.assert_allclose(jf[..., a:b], fd[..., a:b], atol=GRAD_RTOL * scale, err_msg=name)
        if reverse:
            np.testing.assert_allclose(jr[..., a:b], jf[..., a:b], atol=1e-12 * scale, err_msg=name)


@pytest.mark.tier2
def test_triplet_gradients():
    """The depths' derivatives in the pixels, the object's distances and the
    intrinsics (fx, fy, cx, cy) at once."""
    cam = js.flea3()
    P, d = _table("III")
    uv = jnp.asarray(project(P[None])[0])
    zp = jnp.asarray(P[:, 2])
    k = jnp.stack([cam.fx, cam.fy, cam.cx, cam.cy])

    def f(x):
        c = js.Camera(x[9], x[10], x[11], x[12])
        return js.depth_from_triplet(c, x[:6].reshape(3, 2), x[6:9], z_prior=zp).z

    _check_grad(f, [("uv", uv, 1e-4), ("distances", d, 1e-7), ("intrinsics", k, 1e-3)], reverse=True)


@pytest.mark.tier2
@pytest.mark.parametrize(
    "rounded,seed",
    [pytest.param(False, 31, marks=pytest.mark.slow), (True, 32)],  # the default run keeps one (test time)
)
def test_face_gradients(rounded, seed):
    """The derivative of the returned estimate, where the refinement is stationary
    (see test_face_refinement_is_stationary for how often it is), in the pixels,
    the rectangle's sides and the focal length at once."""
    cam = js.flea3()
    P = random_squares(seed=seed, n=1, depth_range=(0.3, 0.4), max_tilt=0.6)[0]
    uv = project(P[None])[0]
    uv = jnp.asarray(np.round(uv) if rounded else uv)

    def f(x):
        c = js.Camera(x[10], x[10], cam.cx, cam.cy)
        return js.depth_from_face(c, x[:8].reshape(4, 2), js.Rectangle(x[8], x[9])).z

    # This pose is strongly non-linear (a 1e-2 px step changes the slope by 10 %): small steps.
    blocks = [
        ("uv", uv, 1e-6),
        ("sides", jnp.array([0.02, 0.02]), 1e-10),
        ("focal", jnp.array([cam.fx]), 1e-5),
    ]
    _check_grad(f, blocks, reverse=rounded)


@pytest.mark.tier2
def test_face_refinement_is_stationary():
    """With rounded pixels the least-squares face problem keeps a residual, and in
    the narrow valleys of nearly fronto-parallel views a fixed budget of steps
    does not always reach its minimum; the implicit derivative is exact only at a
    stationary point. Measure how often the default refinement (2 descent steps,
    3 Newton steps) gets there: 591 of these 600 faces (98.5 %; 97.8 % of the
    20,000 faces of experiments/bench_face.py, against 99.3 % for the 20
    Levenberg-Marquardt steps it replaced)."""
    from jaxservo.depth import face_gradient

    cam = js.flea3()
    P = random_squares(seed=33, n=600, depth_range=(0.2, 0.7), max_tilt=0.8)
    uv = jnp.asarray(np.round(project(P)))
    r = face_solver(jnp.float64)(uv, jnp.full(len(P), 0.02))
    m = jax.vmap(lambda u: js.ray(cam, u))(uv)
    g = jax.vmap(lambda z, mm: face_gradient(z, (mm, js.square().pair_distances())))(r.z, m)
    stationary = np.abs(np.asarray(g)).max(axis=1) < 1e-12
    assert stationary.mean() > 0.97


# The face refinement against an independent minimizer of the same cost.
FACE_ORACLE_RTOL64 = 1e-9  # float64: the same stationary point (measured: median 2e-16, max 4e-14)
FACE_ORACLE_RTOL32 = 1e-5  # float32 against the float64 oracle (measured: max 1.3e-6)
FACE_ORACLE_ITERATIONS = 12  # descent steps: enough for each of these problems to converge
FACE_ORACLE_OTHER_MINIMUM = 0.02  # at most this share may settle in another, no worse, minimum


def _six_distance_oracle(z0, m, d):
    """scipy.optimize.least_squares (Levenberg-Marquardt) on the six distance
    residuals ``|z_i m_i - z_j m_j| - d_ij`` from ``z0``, then Newton steps in NumPy
    on its gradient (its tolerances stop a few 1e-12 short of stationary)."""
    from scipy.optimize import least_squares

    from jaxservo.geometry import FACE_PAIRS

    I, J = (np.array(ix) for ix in zip(*FACE_PAIRS, strict=True))

    def residuals(z):
        return np.linalg.norm(z[I, None] * m[I] - z[J, None] * m[J], axis=1) - d

    def jacobian(z):
        u = z[I, None] * m[I] - z[J, None] * m[J]
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        jac = np.zeros((6, 4))
        jac[np.arange(6), I] = np.sum(u * m[I], axis=1)
        jac[np.arange(6), J] = -np.sum(u * m[J], axis=1)
        return jac

    def gradient_and_hessian(z):
        jac, r = jacobian(z), residuals(z)
        hess = jac.T @ jac
        for k, (i, j) in enumerate(FACE_PAIRS):  # + r_k times the Hessian of |D_k|
            diff = z[i] * m[i] - z[j] * m[j]
            n = np.linalg.norm(diff)
            u = diff / n
            A = np.stack([m[i], -m[j]], axis=1)
            hess[np.ix_([i, j], [i, j])] += r[k] / n * A.T @ (np.eye(3) - np.outer(u, u)) @ A
        return jac.T @ r, hess

    z = least_squares(residuals, z0, jac=jacobian, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15).x
    for _ in range(3):
        g, hess = gradient_and_hessian(z)
        z_new = z - np.linalg.solve(hess, g)
        if np.abs(gradient_and_hessian(z_new)[0]).max() < np.abs(g).max():
            z = z_new
    return z, 0.5 * np.sum(residuals(z) ** 2), np.abs(gradient_and_hessian(z)[0]).max()


@pytest.mark.tier2
def test_face_refinement_matches_least_squares_oracle():
    """refine_face and an independent minimizer (scipy's Levenberg-Marquardt, then
    NumPy Newton steps) of the same six-distance cost, from the same start (the
    paper's two-triplet estimate), on rounded pixels: the same depths, in float64
    and float32. Where a face has two local minima (the two-fold ambiguity of a
    nearly fronto-parallel square) the two may settle in different ones; then
    refine_face's must be stationary and no worse."""
    P = random_squares(seed=51, n=260)[:200]
    uv = jnp.asarray(np.round(project(P)))
    cam = js.flea3()
    m = np.asarray(jax.vmap(lambda u: js.ray(cam, u))(uv))
    d = np.asarray(js.square().pair_distances())
    z0 = np.asarray(face_solver(jnp.float64, "paper")(uv, jnp.full(len(P), 0.02)).z)
    oracle = [_six_distance_oracle(z0[k], m[k], d) for k in range(len(P))]
    z_ref = np.stack([o[0] for o in oracle])
    cost_ref = np.array([o[1] for o in oracle])
    assert max(o[2] for o in oracle) < 1e-12  # the oracle is at a stationary point

    def refine(dtype):
        f = jax.vmap(lambda z, mm: js.refine_face(z, mm, jnp.asarray(d, dtype), FACE_ORACLE_ITERATIONS)[0])
        return np.asarray(jax.jit(f)(jnp.asarray(z0, dtype), jnp.asarray(m, dtype)), np.float64)

    z = refine(jnp.float64)
    same = np.abs(z / z_ref - 1).max(axis=1) < FACE_ORACLE_RTOL64
    other = [_six_distance_oracle(z[k], m[k], d) for k in np.flatnonzero(~same)]  # Newton from there
    for k, (z_k, cost_k, _) in zip(np.flatnonzero(~same), other, strict=True):
        np.testing.assert_allclose(z_k, z[k], rtol=FACE_ORACLE_RTOL64)  # refine_face's is stationary
        assert cost_k <= cost_ref[k] * (1 + 1e-9), k
    assert (~same).mean() <= FACE_ORACLE_OTHER_MINIMUM
    z32 = refine(jnp.float32)
    assert np.abs(z32[same] / z_ref[same] - 1).max() < FACE_ORACLE_RTOL32


# ---------------------------------------------------------------------------
# Batch shapes: vmapped solves equal per-problem solves (property test).

_P_BATCH = random_squares(seed=41, n=64)
_UV_BATCH = np.round(project(_P_BATCH))


@pytest.mark.tier2
@settings(max_examples=2, deadline=None, phases=[Phase.explicit, Phase.reuse, Phase.generate])
@given(shape=st.lists(st.integers(1, 3), min_size=0, max_size=2), offset=st.integers(0, 40))
def test_batch_shapes(shape, offset):
    cam = js.flea3()
    n = int(np.prod(shape)) if shape else 1
    uv = jnp.asarray(_UV_BATCH[offset : offset + n]).reshape(tuple(shape) + (4, 2))
    f = lambda u: js.depth_from_face(cam, u, js.square())
    for _ in shape:
        f = jax.vmap(f)
    r = jax.jit(f)(uv)
    assert r.z.shape == tuple(shape) + (4,)
    assert r.p_c.shape == tuple(shape) + (4, 3)
    assert r.valid.shape == tuple(shape)
    flat = face_solver(jnp.float64)(uv.reshape(-1, 4, 2), jnp.full(n, 0.02))
    # Batched and single programs fuse differently; ill-conditioned poses amplify the ulps.
    np.testing.assert_allclose(np.asarray(r.z).reshape(-1, 4), flat.z, rtol=1e-9)
    np.testing.assert_array_equal(np.asarray(r.valid).reshape(-1), flat.valid)


@pytest.mark.tier2
def test_largest_shipped_batch_runs():
    """The benchmark's largest batch (1e6 triplets) compiles and runs, without hanging."""
    P = random_squares(seed=42, n=1000)
    uv = np.tile(project(P)[:, :3], (1000, 1, 1))
    d = np.tile(np.asarray(js.square().distances()), (len(uv), 1))
    r = triplet_solver(jnp.float32)(jnp.asarray(uv, jnp.float32), jnp.asarray(d, jnp.float32))
    assert r.z.shape == (1_000_000, 3)
    assert float(jnp.mean(r.valid)) == 1.0
    assert bool(jnp.all(jnp.isfinite(r.z)))
