"""Depths of a marker board's points from their pixels (jaxservo.depth_from_plane,
issue 18): n >= 4 coplanar points, the planar pose by IPPE from a DLT homography,
refined by Gauss-Newton on the pixel reprojection error.

Oracles: OpenCV's ``solvePnPGeneric(SOLVEPNP_IPPE)`` (both poses of the planar
ambiguity) each refined by ``solvePnPRefineLM`` to convergence, the cheaper
kept (the pose a lab would compute); the exact depths of exact pixels; central
finite differences of the depths for the implicit-function gradient.

Tolerances (the 2 x 2 board of 10 mm markers, 16 points, 2.5 cm, at 0.2-0.7 m,
tilts up to ~60 deg; measured on 200 poses while writing the solver):
  EXACT_TOL_64 / _32  relative depth error on exact pixels. Measured float64:
                      4e-16; float32: 3e-6.
  OPENCV_TOL          relative depth difference from OpenCV's refined pose on
                      pixels with 0.5 px noise. Measured with 10 steps: max
                      8e-9 (median 1.6e-11); the solvers stop at different
                      points of a flat valley.
  GRAD_TOL            relative error of jax.jacfwd against Richardson-extrapolated
                      central differences (steps 1 px and 0.5 px of a pixel, 2 and
                      1 px of fx). The solved depths carry the solver's own
                      convergence error, up to ~1e-11 relative (5e-12 m at 0.5 m),
                      which a difference at step h divides by h: at h = 1e-3 px
                      that alone is ~2e-5 of the derivative (|dz/du| ~ 3e-5 m/px),
                      above this bound on some CPUs. At these steps the noise
                      floor is ~1e-6 and the O(h^4) truncation ~1e-7 (measured on
                      an AMD EPYC: at most 8e-7 over 5 pixels and fx).
"""

from __future__ import annotations

import dataclasses

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

import jaxservo as js
from jaxservo.depth import PLANE_ITERATIONS, depth_from_plane
from jaxservo.distortion import LensConfig
from jaxservo.geometry import PlanarPoints
from jaxservo.vision import BoardTargetConfig

EXACT_TOL_64 = 1e-11
EXACT_TOL_32 = 5e-5
OPENCV_TOL = 1e-7
GRAD_TOL = 1e-5
NOISE_PX = 0.5

P_O = BoardTargetConfig().points()
N = len(P_O)
CAM = js.flea3()
K = np.array([[CAM.fx, 0.0, CAM.cx], [0.0, CAM.fy, CAM.cy], [0.0, 0.0, 1.0]])


def _poses(n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        R = cv2.Rodrigues(rng.normal(size=3) * 0.4)[0]
        t = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), rng.uniform(0.2, 0.7)])
        out.append((R, t))
    return out


def _pixels(R, t, camera=CAM):
    return np.asarray(js.project(camera, jnp.asarray(P_O @ R.T + t)))


@pytest.fixture(scope="module")
def solve64():
    return jax.jit(jax.vmap(lambda uv: depth_from_plane(CAM, uv, PlanarPoints(jnp.asarray(P_O)))))


def _opencv_depths(uv):
    _, rvecs, tvecs, _ = cv2.solvePnPGeneric(P_O, uv, K, None, flags=cv2.SOLVEPNP_IPPE)
    best = None
    for r, t in zip(rvecs, tvecs, strict=True):
        r, t = cv2.solvePnPRefineLM(P_O, uv, K, None, r.copy(), t.copy(), criteria=(3, 1000, 1e-16))
        err = cv2.projectPoints(P_O, r, t, K, None)[0].reshape(-1, 2) - uv
        cost = float(np.sum(err * err))
        if best is None or cost < best[0]:
            best = (cost, (P_O @ cv2.Rodrigues(r)[0].T + t.ravel())[:, 2])
    return best[1]


def test_exact_pixels_give_exact_depths(solve64):
    poses = _poses(32)
    uv = np.stack([_pixels(R, t) for R, t in poses])
    z_true = np.stack([(P_O @ R.T + t)[:, 2] for R, t in poses])
    res = solve64(jnp.asarray(uv))
    assert bool(jnp.all(res.valid))
    assert np.abs(np.asarray(res.z) / z_true - 1).max() < EXACT_TOL_64
    assert np.asarray(res.residual).max() < 1e-12


@pytest.mark.tier2
def test_noisy_pixels_match_opencvs_refined_pose(solve64):
    rng = np.random.default_rng(1)
    poses = _poses(64, seed=2)
    uv = np.stack([_pixels(R, t) + rng.normal(size=(N, 2)) * NOISE_PX for R, t in poses])
    res = solve64(jnp.asarray(uv))
    assert bool(jnp.all(res.valid))
    z_cv = np.stack([_opencv_depths(u) for u in uv])
    assert np.abs(np.asarray(res.z) / z_cv - 1).max() < OPENCV_TOL
    assert res.iterations.tolist() == [PLANE_ITERATIONS] * len(poses)


@pytest.mark.tier2
def test_float32_keeps_its_dtype_and_accuracy():
    cam32 = js.flea3(jnp.float32)
    poses = _poses(8, seed=3)
    uv = np.stack([_pixels(R, t) for R, t in poses]).astype(np.float32)
    z_true = np.stack([(P_O @ R.T + t)[:, 2] for R, t in poses])
    f = jax.jit(jax.vmap(lambda u: depth_from_plane(cam32, u, PlanarPoints(jnp.asarray(P_O, jnp.float32)))))
    res = f(jnp.asarray(uv))
    assert res.z.dtype == jnp.float32 and bool(jnp.all(res.valid))
    assert np.abs(np.asarray(res.z, np.float64) / z_true - 1).max() < EXACT_TOL_32


@pytest.mark.tier2
def test_through_a_lens():
    """Pixels of a distorted camera are undistorted first: exact depths again."""
    cam = dataclasses.replace(CAM, distortion=LensConfig(k1=-0.3, k2=0.12, p1=0.001, p2=-0.0005).distortion())
    R, t = _poses(1, seed=4)[0]
    res = depth_from_plane(cam, jnp.asarray(_pixels(R, t, cam)), PlanarPoints(jnp.asarray(P_O)))
    assert bool(res.valid)
    assert np.abs(np.asarray(res.z) / (P_O @ R.T + t)[:, 2] - 1).max() < 1e-9


@pytest.mark.tier2
def test_gradient_matches_finite_differences():
    """The implicit-function gradient at the optimum (noisy pixels: a non-zero
    residual) against Richardson-extrapolated central differences of the solved
    depths, ``(4 D(h / 2) - D(h)) / 3`` (steps large enough that the solver's
    convergence error stays under the tolerance: see GRAD_TOL)."""
    R, t = _poses(1, seed=5)[0]
    uv0 = _pixels(R, t) + np.random.default_rng(6).normal(size=(N, 2)) * NOISE_PX
    plane = PlanarPoints(jnp.asarray(P_O))

    def z_of(uv, fx):
        cam = js.Camera(fx, CAM.fy, CAM.cx, CAM.cy, CAM.width, CAM.height)
        return depth_from_plane(cam, uv, plane).z

    z_f = jax.jit(z_of)
    J_uv, J_fx = jax.jit(jax.jacfwd(z_of, argnums=(0, 1)))(jnp.asarray(uv0), jnp.asarray(CAM.fx))

    def central(f, h):
        return (np.asarray(f(h)) - np.asarray(f(-h))) / (2 * h)

    def richardson(f, h):
        return (4 * central(f, h / 2) - central(f, h)) / 3

    for i, j in ((0, 0), (5, 1), (15, 0)):
        e = np.zeros_like(uv0)
        e[i, j] = 1.0
        fd = richardson(lambda s: z_f(jnp.asarray(uv0 + s * e), CAM.fx), 1.0)
        assert np.abs(np.asarray(J_uv)[:, i, j] - fd).max() < GRAD_TOL * np.abs(fd).max()
    fd = richardson(lambda s: z_f(jnp.asarray(uv0), CAM.fx + s), 2.0)
    assert np.abs(np.asarray(J_fx) - fd).max() < GRAD_TOL * np.abs(fd).max()


@pytest.mark.tier2
def test_visible_mask_drops_points(solve64):
    """A marker missing: the other 12 points give OpenCV's pose of those 12, and
    the hidden marker's depths are the model's in that pose."""
    R, t = _poses(1, seed=7)[0]
    uv = _pixels(R, t) + np.random.default_rng(8).normal(size=(N, 2)) * NOISE_PX
    keep = np.arange(N) >= 4
    uv_bad = uv.copy()
    uv_bad[~keep] = np.nan
    res = depth_from_plane(
        CAM, jnp.asarray(uv_bad), PlanarPoints(jnp.asarray(P_O)), visible=jnp.asarray(keep)
    )
    assert bool(res.valid) and np.all(np.isfinite(np.asarray(res.z)))
    _, rvecs, tvecs, _ = cv2.solvePnPGeneric(P_O[keep], uv[keep], K, None, flags=cv2.SOLVEPNP_IPPE)
    best = None
    for r, tt in zip(rvecs, tvecs, strict=True):
        r, tt = cv2.solvePnPRefineLM(
            P_O[keep], uv[keep], K, None, r.copy(), tt.copy(), criteria=(3, 1000, 1e-16)
        )
        err = cv2.projectPoints(P_O[keep], r, tt, K, None)[0].reshape(-1, 2) - uv[keep]
        if best is None or np.sum(err * err) < best[0]:
            best = (np.sum(err * err), (P_O @ cv2.Rodrigues(r)[0].T + tt.ravel())[:, 2])
    assert np.abs(np.asarray(res.z) / best[1] - 1).max() < OPENCV_TOL


def test_fewer_than_four_points_is_a_shape_error():
    with pytest.raises(ValueError, match="at least 4"):
        depth_from_plane(CAM, jnp.zeros((3, 2)), PlanarPoints(jnp.zeros((3, 3))))
    with pytest.raises(ValueError, match="plane.p_o"):
        depth_from_plane(CAM, jnp.zeros((16, 2)), PlanarPoints(jnp.zeros((12, 3))))


_BAD = st.sampled_from(
    ["nan_pixel", "inf_pixel", "far_pixel", "collinear", "behind", "few_visible", "not_planar", "bad_fx"]
)


@pytest.mark.tier2
@settings(max_examples=24, deadline=None, phases=[Phase.explicit, Phase.reuse, Phase.generate])
@given(kind=_BAD, index=st.integers(0, N - 1), seed=st.integers(0, 2**16))
def test_bad_input_is_invalid_and_finite(solve_bad, kind, index, seed):
    """Every kind of bad input gives valid = False with finite depths (one
    compiled program: the camera, the pixels, the model and the mask are all
    arguments)."""
    R, t = _poses(1, seed=seed)[0]
    uv, p_o, vis, fx = _pixels(R, t).copy(), P_O.copy(), np.ones(N, bool), CAM.fx
    if kind == "nan_pixel":
        uv[index, index % 2] = np.nan
    elif kind == "inf_pixel":
        uv[index, 0] = np.inf
    elif kind == "far_pixel":
        uv[index, 1] = 1e9
    elif kind == "collinear":
        p_o[:, 1] = 0.0
        uv = np.asarray(js.project(CAM, jnp.asarray(p_o @ R.T + t)))
    elif kind == "behind":
        uv = np.asarray(js.project(CAM, jnp.asarray(P_O @ R.T + t * np.array([1, 1, -1]))))
    elif kind == "few_visible":
        vis[:] = False
        vis[[index, (index + 1) % N, (index + 2) % N]] = True
    elif kind == "not_planar":
        p_o[index, 2] = 0.005
    elif kind == "bad_fx":
        fx = -abs(fx) if seed % 2 else np.nan
    res = solve_bad(jnp.asarray(uv), jnp.asarray(p_o), jnp.asarray(vis), jnp.asarray(fx))
    assert not bool(res.valid), kind
    assert np.all(np.isfinite(np.asarray(res.z))) and np.all(np.isfinite(np.asarray(res.p_c)))


@pytest.fixture(scope="module")
def solve_bad():
    def f(uv, p_o, vis, fx):
        cam = js.Camera(fx, CAM.fy, CAM.cx, CAM.cy, CAM.width, CAM.height)
        return depth_from_plane(cam, uv, PlanarPoints(p_o), visible=vis)

    return jax.jit(f)
