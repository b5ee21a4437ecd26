"""Brown-Conrady lens distortion (jaxservo.distortion, the camera model), against
OpenCV as the oracle: projection, undistortion and its convergence flag,
implicit-function gradients, batches of lenses, the pinhole's unchanged program,
depth from a distorted image and the vision law's feature error.
"""

import dataclasses

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxservo as js
from jaxservo import camera as cm
from jaxservo import distortion as dm
from jaxservo.vision_law import feature_error

from ._problems import random_squares

#: Lenses in OpenCV's order (k1, k2, p1, p2, k3, k4, k5, k6).
LENSES = {
    "mild": js.Distortion(-0.08, 0.015, 2e-4, -3e-4, 0.0),
    # Strong barrel: the image corners of the FLEA3 move by 38 px.
    "strong": js.Distortion(-0.4, 0.2, 1e-3, -1e-3, -0.05),
    "rational": js.Distortion(0.3, -0.1, 5e-4, 8e-4, 0.01, 0.5, -0.05, 0.02),
}
#: x (1 - 0.4 r^2) folds over at r = (1 / 1.2)^(1/2) = 0.913, the image of the
#: fold is r_d = 0.913 (1 - 0.4 / 1.2) = 0.609: no distorted point beyond has a
#: preimage.
FOLDING = js.Distortion(-0.4, 0.0, 0.0, 0.0)
FOLD_IMAGE_RADIUS = np.sqrt(1 / 1.2) * (1 - 0.4 / 1.2)

PX64 = 1e-9  # float64 pixel agreement [px] (the brief's oracle tolerance)
#: cv2.undistortPointsIter(200 iterations, eps 1e-16) against undistort_pixels, in
#: normalized coordinates: measured at most 1.7e-16 (about 1 ulp of 0.3) over a
#: 65 x 53 grid of the image for each lens; cv2.undistortPoints (5 fixed-point
#: iterations) is 2.7e-7 off at the strong lens's image corners.
CV2_ITER_TOL = 1e-14
#: float32: round trip project(undistort_pixels(uv)) - uv [px], measured at most
#: 1.2e-4 px (2 ulps of a 1000 px coordinate), and undistort_pixels against the
#: float64 result in normalized coordinates, measured at most 7.2e-8 (2.5 ulps
#: of 0.3), both on the same grid.
PX32 = 5e-4
XY32 = 4e-7
GRAD_RTOL = 1e-7  # float64 gradients against central differences and the inverse Jacobian

SHAPES = [(7,), (3, 5), (2, 2, 3)]

project = jax.jit(cm.project)
undistort_pixels = jax.jit(cm.undistort_pixels)
undistort = jax.jit(dm.undistort)
distort = jax.jit(dm.distort)
normalize = jax.jit(cm.normalize)
denormalize = jax.jit(cm.denormalize)
ray = jax.jit(cm.ray)


def _camera(lens, dtype=jnp.float64):
    return dataclasses.replace(js.flea3(dtype), distortion=lens).astype(dtype)


def _K_dist(cam):
    return np.asarray(cam.K, np.float64), np.asarray(cam.dist_coeffs, np.float64)


def _corners(cam):
    w, h = cam.width - 0.5, cam.height - 0.5
    return np.array([[-0.5, -0.5], [w, -0.5], [-0.5, h], [w, h]])


def _image_pixels(cam, rng, shape):
    """Pixels of ``shape + (2,)`` uniform over the whole image, the four corners first."""
    n = int(np.prod(shape))
    uv = np.c_[rng.uniform(-0.5, cam.width - 0.5, n), rng.uniform(-0.5, cam.height - 0.5, n)]
    uv[: min(4, n)] = _corners(cam)[: min(4, n)]
    return uv.reshape(*shape, 2)


def _cv2_rays(cam, uv):
    """OpenCV's undistortion of pixels (..., 2), iterated to convergence."""
    K, dist = _K_dist(cam)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-16)
    xy = cv2.undistortPointsIter(uv.reshape(-1, 1, 2), K, dist, None, None, criteria=crit)
    return xy.reshape(uv.shape)


# ---------------------------------------------------------------------------
# The coefficients.


def test_distortion_opencv_order_and_pytree():
    d = js.Distortion.from_opencv([0.1, 0.2, 0.3, 0.4])
    np.testing.assert_array_equal(d.to_opencv(), [0.1, 0.2, 0.3, 0.4, 0, 0, 0, 0])
    d5 = js.Distortion.from_opencv(np.array([[0.1, 0.2, 0.3, 0.4, 0.5]]))
    assert (d5.p1, d5.p2, d5.k3) == (0.3, 0.4, 0.5)
    c8 = np.arange(1.0, 9.0)
    d8 = js.Distortion.from_opencv(c8)
    np.testing.assert_array_equal(d8.to_opencv(), c8)
    assert (d8.k4, d8.k5, d8.k6) == (6.0, 7.0, 8.0)
    np.testing.assert_array_equal(js.Distortion.from_opencv(jnp.asarray(c8)).to_opencv(), c8)
    with pytest.raises(ValueError, match="4, 5 or 8"):
        js.Distortion.from_opencv(np.zeros(6))
    assert len(jax.tree_util.tree_leaves(d8)) == 8
    assert d8.astype(jnp.float32).k6.dtype == jnp.float32
    cam = _camera(LENSES["rational"])
    np.testing.assert_array_equal(cam.dist_coeffs, LENSES["rational"].to_opencv())
    assert len(jax.tree_util.tree_leaves(cam)) == 12
    cam32 = cam.astype(jnp.float32)
    assert cam32.distortion.k1.dtype == jnp.float32 and cam32.dist_coeffs.dtype == jnp.float32
    np.testing.assert_array_equal(js.flea3().dist_coeffs, np.zeros(8))
    assert len(jax.tree_util.tree_leaves(js.flea3())) == 4


# ---------------------------------------------------------------------------
# Projection and undistortion against OpenCV.


@settings(max_examples=12, deadline=None)
@given(lens=st.sampled_from(list(LENSES)), shape=st.sampled_from(SHAPES), seed=st.integers(0, 2**31))
def test_project_matches_opencv(lens, shape, seed):
    cam = _camera(LENSES[lens])
    rng = np.random.default_rng(seed)
    # Points whose images cover the whole image, corners included (rays from
    # OpenCV's own undistortion), at random depths, and random points in view.
    rays = np.concatenate([_cv2_rays(cam, _image_pixels(cam, rng, shape)), np.ones((*shape, 1))], -1)
    p = rays * rng.uniform(0.1, 3.0, (*shape, 1))
    p_rand = np.concatenate([rng.uniform(-0.3, 0.3, (*shape, 2)), np.ones((*shape, 1))], -1)
    K, dist = _K_dist(cam)
    for q in (p, p_rand):
        uv_cv, _ = cv2.projectPoints(q.reshape(-1, 3), np.zeros(3), np.zeros(3), K, dist)
        uv = project(cam, jnp.asarray(q))
        assert uv.shape == (*shape, 2)
        np.testing.assert_allclose(uv, uv_cv.reshape(*shape, 2), rtol=0, atol=PX64)
    # denormalize applies the distortion too.
    np.testing.assert_allclose(
        denormalize(cam, jnp.asarray(p[..., :2] / p[..., 2:])),
        project(cam, jnp.asarray(p)),
        rtol=0,
        atol=PX64,
    )


@settings(max_examples=12, deadline=None)
@given(lens=st.sampled_from(list(LENSES)), shape=st.sampled_from(SHAPES), seed=st.integers(0, 2**31))
def test_undistort_pixels_round_trip_and_opencv(lens, shape, seed):
    cam = _camera(LENSES[lens])
    uv = _image_pixels(cam, np.random.default_rng(seed), shape)
    xy, ok = undistort_pixels(cam, jnp.asarray(uv))
    assert xy.shape == (*shape, 2) and ok.shape == shape and bool(jnp.all(ok))
    m = jnp.concatenate([xy, jnp.ones_like(xy[..., :1])], axis=-1)
    np.testing.assert_allclose(project(cam, m), uv, rtol=0, atol=PX64)
    np.testing.assert_allclose(xy, _cv2_rays(cam, uv), rtol=0, atol=CV2_ITER_TOL)
    if shape == SHAPES[0]:  # (one shape: fewer compiles)
        np.testing.assert_array_equal(normalize(cam, jnp.asarray(uv)), xy)
        np.testing.assert_array_equal(ray(cam, jnp.asarray(uv)), m)


def test_plain_cv2_undistort_points_stops_short():
    """Why the oracle is undistortPointsIter: undistortPoints runs 5 iterations."""
    cam = _camera(LENSES["strong"])
    uv = _corners(cam)
    K, dist = _K_dist(cam)
    xy = np.asarray(undistort_pixels(cam, jnp.asarray(uv))[0])
    short = cv2.undistortPoints(uv[:, None], K, dist)[:, 0]
    assert np.abs(short - xy).max() > 1e3 * CV2_ITER_TOL
    np.testing.assert_allclose(xy, _cv2_rays(cam, uv), rtol=0, atol=CV2_ITER_TOL)


@pytest.mark.parametrize("lens", list(LENSES))
def test_undistort_float32(lens):
    cam64, cam32 = _camera(LENSES[lens]), _camera(LENSES[lens], jnp.float32)
    uv = _image_pixels(cam64, np.random.default_rng(7), (3, 5))
    xy, ok = undistort_pixels(cam32, jnp.asarray(uv, jnp.float32))
    assert xy.dtype == jnp.float32 and bool(jnp.all(ok))
    m = jnp.concatenate([xy, jnp.ones_like(xy[..., :1])], axis=-1)
    uv_back = project(cam32, m)
    assert uv_back.dtype == jnp.float32
    np.testing.assert_allclose(uv_back, uv, rtol=0, atol=PX32)
    np.testing.assert_allclose(xy, undistort_pixels(cam64, jnp.asarray(uv))[0], rtol=0, atol=XY32)


def test_in_view_sees_the_distorted_image():
    """Barrel distortion pulls points the pinhole sees outside the image into it."""
    cam = _camera(LENSES["strong"])
    rays = np.concatenate([_cv2_rays(cam, _corners(cam)) * 0.999, np.ones((4, 1))], -1)
    np.testing.assert_array_equal(cm.in_view(cam, jnp.asarray(rays)), True)
    np.testing.assert_array_equal(cm.in_view(js.flea3(), jnp.asarray(rays)), False)


# ---------------------------------------------------------------------------
# The convergence flag.


def test_converged_false_beyond_the_fold_and_for_bad_input():
    ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    dirs = np.stack([np.cos(ang), np.sin(ang)], -1)
    radii = np.array([0.1, 0.3, 0.5, 0.58, 0.62, 0.7, 1.0, 3.0, 1e3])
    xy_d = jnp.asarray(radii[:, None, None] * dirs[None])
    xy, ok = undistort(FOLDING, xy_d)
    assert bool(jnp.all(jnp.isfinite(xy)))
    inside = radii < FOLD_IMAGE_RADIUS
    np.testing.assert_array_equal(ok, np.broadcast_to(inside[:, None], ok.shape))
    # Where it converged it found the preimage on the unfolded branch (r < 0.913).
    r = np.linalg.norm(np.asarray(xy), axis=-1)
    assert np.all(r[inside] < np.sqrt(1 / 1.2))
    np.testing.assert_allclose(distort(FOLDING, xy)[inside], xy_d[inside], rtol=0, atol=1e-15)
    # Non-finite pixels, and non-finite coefficients.
    bad = jnp.array([[np.nan, 0.1], [0.1, np.inf], [-np.inf, np.nan]])
    xy, ok = undistort(LENSES["strong"], bad)
    assert not bool(jnp.any(ok)) and bool(jnp.all(jnp.isfinite(xy)))
    nan_lens = dataclasses.replace(LENSES["strong"], k2=jnp.nan)
    xy, ok = undistort(nan_lens, jnp.array([[0.1, 0.1]]))
    assert not bool(jnp.any(ok)) and bool(jnp.all(jnp.isfinite(xy)))
    # A pinhole never fails to undistort.
    assert bool(jnp.all(undistort_pixels(js.flea3(), jnp.zeros((3, 2)))[1]))


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_converged_across_the_image(dtype):
    u = np.linspace(-0.5, 1279.5, 33)
    v = np.linspace(-0.5, 1023.5, 27)
    uv = jnp.asarray(np.stack(np.meshgrid(u, v), -1), dtype)
    for lens in LENSES.values():
        assert bool(jnp.all(undistort_pixels(_camera(lens, dtype), uv)[1]))


# ---------------------------------------------------------------------------
# Gradients: the implicit function theorem.


def _central(f, x, h):
    x = np.asarray(x, np.float64)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e.flat[i] = h
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h))
    return np.stack(cols, axis=-1)


_und = lambda d, z: dm.undistort(d, z)[0]  # noqa: E731
_und_c = lambda c, z: _und(js.Distortion.from_opencv(c), z)  # noqa: E731
_distort_c = lambda c, xy: dm.distort(js.Distortion.from_opencv(c), xy)  # noqa: E731
und_c = jax.jit(_und_c)
JAC_XY = [jax.jit(jax.jacfwd(_und, argnums=1)), jax.jit(jax.jacrev(_und, argnums=1))]
JAC_C = [jax.jit(jax.jacfwd(_und_c)), jax.jit(jax.jacrev(_und_c))]
JAC_DISTORT = jax.jit(jax.jacfwd(_distort_c, argnums=(0, 1)))


@pytest.mark.parametrize("lens", list(LENSES))
def test_gradients_are_the_implicit_function_theorem(lens):
    c = jnp.asarray(LENSES[lens].to_opencv())
    dist = js.Distortion.from_opencv(c)
    xy_d = jnp.array([0.21, -0.17])
    xy = und_c(c, xy_d)
    D_c, D_xy = (np.asarray(t) for t in JAC_DISTORT(c, xy))
    J_inv = np.linalg.inv(D_xy)  # the inverse function theorem
    fd = _central(lambda z: und_c(c, jnp.asarray(z)), xy_d, 1e-6)
    for jac in JAC_XY:
        J = jac(dist, xy_d)
        np.testing.assert_allclose(J, J_inv, rtol=GRAD_RTOL, atol=0)
        np.testing.assert_allclose(J, fd, rtol=GRAD_RTOL, atol=0)
    # The coefficients: d xy / d k = -J^-1 d distort / d k.
    fd = _central(lambda cc: und_c(jnp.asarray(cc), xy_d), c, 1e-6)
    for jac in JAC_C:
        Jc = np.asarray(jac(c, xy_d))
        scale = np.abs(Jc).max()
        np.testing.assert_allclose(Jc, -J_inv @ D_c, rtol=0, atol=GRAD_RTOL * scale)
        np.testing.assert_allclose(Jc, fd, rtol=0, atol=GRAD_RTOL * scale)


def test_gradient_is_zero_and_finite_where_not_converged():
    c = jnp.asarray(FOLDING.to_opencv())
    for z in (jnp.array([0.7, 0.1]), jnp.array([np.nan, 0.1])):
        for jac in JAC_XY:
            np.testing.assert_array_equal(jac(js.Distortion.from_opencv(c), z), 0.0)
        for jac in JAC_C:
            np.testing.assert_array_equal(jac(c, z), 0.0)


# ---------------------------------------------------------------------------
# Batches of lenses, and the pinhole's unchanged program.


def test_vmap_over_cameras_with_different_lenses():
    rng = np.random.default_rng(3)
    n = 6
    coeffs = np.c_[
        rng.uniform(-0.4, 0.1, n),
        rng.uniform(-0.05, 0.2, n),
        rng.uniform(-1e-3, 1e-3, (n, 2)),
        rng.uniform(-0.05, 0.05, n),
    ]
    cams = [_camera(js.Distortion.from_opencv(c)) for c in coeffs]
    batch = jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *cams)
    uv = jnp.asarray(_image_pixels(cams[0], rng, (n, 5)))
    xy, ok = jax.jit(jax.vmap(cm.undistort_pixels))(batch, uv)
    assert bool(jnp.all(ok))
    m = jnp.concatenate([xy, jnp.ones_like(xy[..., :1])], axis=-1)
    uv_back = jax.jit(jax.vmap(cm.project))(batch, m)
    np.testing.assert_allclose(uv_back, uv, rtol=0, atol=PX64)
    for i, cam in enumerate(cams):
        np.testing.assert_allclose(xy[i], _cv2_rays(cam, np.asarray(uv[i])), rtol=0, atol=CV2_ITER_TOL)


def _pinhole_formulas():
    """The camera functions as they were before distortion (the same names, so the
    lowered modules can be compared as text)."""

    def project(camera, p_c):
        z = p_c[..., 2]
        z_safe = jnp.where(z > 1e-9, z, 1e-9)
        u = camera.fx * p_c[..., 0] / z_safe + camera.cx
        v = camera.fy * p_c[..., 1] / z_safe + camera.cy
        return jnp.stack([u, v], axis=-1)

    def normalize(camera, uv):
        x = (uv[..., 0] - camera.cx) / camera.fx
        y = (uv[..., 1] - camera.cy) / camera.fy
        return jnp.stack([x, y], axis=-1)

    def denormalize(camera, xy):
        u = camera.fx * xy[..., 0] + camera.cx
        v = camera.fy * xy[..., 1] + camera.cy
        return jnp.stack([u, v], axis=-1)

    def ray(camera, uv):
        xy = normalize(camera, uv)
        return jnp.concatenate([xy, jnp.ones_like(xy[..., :1])], axis=-1)

    return {"project": project, "normalize": normalize, "denormalize": denormalize, "ray": ray}


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_pinhole_is_the_program_without_distortion(dtype):
    cam = js.flea3(dtype)
    assert cam.distortion is None
    rng = np.random.default_rng(5)
    args = {
        "project": jnp.asarray(np.c_[rng.normal(size=(9, 2)) * 0.2, rng.uniform(0.2, 1, 9)], dtype),
        "normalize": jnp.asarray(_image_pixels(cam, rng, (9,)), dtype),
        "ray": jnp.asarray(_image_pixels(cam, rng, (9,)), dtype),
        "denormalize": jnp.asarray(rng.normal(size=(9, 2)) * 0.2, dtype),
    }
    for name, ref in _pinhole_formulas().items():
        new = getattr(cm, name)
        assert (
            jax.jit(new).lower(cam, args[name]).as_text() == jax.jit(ref).lower(cam, args[name]).as_text()
        ), name
        np.testing.assert_array_equal(new(cam, args[name]), ref(cam, args[name]))
    xy, ok = cm.undistort_pixels(cam, args["normalize"])
    np.testing.assert_array_equal(xy, _pinhole_formulas()["normalize"](cam, args["normalize"]))
    assert ok.shape == (9,) and bool(jnp.all(ok))


# ---------------------------------------------------------------------------
# Depth and the vision law on a distorted camera.


@pytest.mark.tier2
def test_depth_from_face_on_a_distorted_image():
    P = random_squares(11, 12)[:8]
    cam = _camera(LENSES["strong"])
    pinhole = _camera(js.Distortion(0.0, 0.0, 0.0, 0.0))  # the pinhole, in the same program
    uv = jax.vmap(cm.project, (None, 0))(cam, jnp.asarray(P))
    solve = jax.jit(jax.vmap(lambda c, u: js.depth_from_face(c, u, js.square()), (None, 0)))
    r = solve(cam, uv)
    assert bool(jnp.all(r.valid))
    np.testing.assert_allclose(r.z, P[..., 2], rtol=1e-9)
    wrong = solve(pinhole, uv)
    rel = np.abs(np.asarray(wrong.z) / P[..., 2] - 1).max(axis=-1)
    assert np.all(rel > 1e-4), rel
    # Pixels that no longer undistort (a lens folding over inside the image) invalidate it.
    folding = _camera(js.Distortion(-40.0, 0.0, 0.0, 0.0))
    assert not bool(jnp.any(solve(folding, uv).valid))


FEATURE_ERROR = jax.jit(feature_error)
FEATURE_ERROR_JAC = jax.jit(jax.jacfwd(feature_error, argnums=1))
NORMALIZE_JAC = jax.jit(jax.jacfwd(cm.normalize, argnums=1))


def test_feature_error_is_zero_for_equal_pixels_with_distortion():
    cam = _camera(LENSES["strong"])
    uv_star = jnp.asarray(_image_pixels(cam, np.random.default_rng(2), (4,)))
    np.testing.assert_array_equal(FEATURE_ERROR(cam, uv_star, uv_star), 0.0)
    uv = uv_star.at[1].add(jnp.array([3.0, -2.0]))
    e = np.asarray(FEATURE_ERROR(cam, uv, uv_star))
    np.testing.assert_array_equal(e.reshape(4, 2)[[0, 2, 3]], 0.0)
    want = (normalize(cam, uv) - normalize(cam, uv_star)).reshape(-1)
    np.testing.assert_allclose(e, want, rtol=0, atol=1e-15)
    assert np.abs(e).max() > 1e-4
    # At the goal the derivative is still d normalize / d uv (not cut by the zeroing).
    J = FEATURE_ERROR_JAC(cam, uv_star, uv_star).reshape(4, 2, 4, 2)
    np.testing.assert_allclose(J, NORMALIZE_JAC(cam, uv_star), rtol=1e-12, atol=0)
    # The pinhole keeps its exact pixel-difference form.
    pin = js.flea3()
    np.testing.assert_array_equal(FEATURE_ERROR(pin, uv, uv_star).reshape(4, 2), (uv - uv_star) / pin.fx)
