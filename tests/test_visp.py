"""ViSP's ``tutorial-ibvs-4pts.cpp`` translated line for line (docs/visp.md):
its printed features, an independent NumPy transcription of its loop
(``vpServo`` CURRENT, ``vpMatrix::pseudoInverse``, ``vpRobot::saturateVelocities``,
``vpExponentialMap::direct`` by ``scipy.linalg.expm``), and its 150 iterations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import jaxservo as js

#: The second tier (pyproject.toml): see the README's test commands.
pytestmark = pytest.mark.tier2

#: vpHomogeneousMatrix(tx, ty, tz, tux, tuy, tuz): a translation [m] and a
#: rotation vector theta u [rad].
CDMO = ((0.0, 0.0, 0.75), (0.0, 0.0, 0.0))
CMO = ((0.15, -0.1, 1.0), tuple(np.radians((10.0, -10.0, 50.0))))
#: point[i].setWorldCoordinates(...), in ViSP's order round the square.
OP = ((-0.1, -0.1, 0.0), (0.1, -0.1, 0.0), (0.1, 0.1, 0.0), (-0.1, 0.1, 0.0))
#: The features ``(x, y, Z)`` the tutorial's first iteration prints
#: (``vpFeaturePoint::print``, 6 significant digits), in ViSP's order.
VISP_INITIAL_XYZ = (
    (0.1693, -0.244827, 0.969685),
    (0.286181, -0.0874326, 1.01422),
    (0.131836, 0.036305, 1.03031),
    (0.00989196, -0.11293, 0.985785),
)
VISP_DESIRED_XY = ((-0.133333, -0.133333), (0.133333, -0.133333), (0.133333, 0.133333), (-0.133333, 0.133333))
#: ViSP's point i is the rollout's vertex LABEL[i] (label order 1, 2, 4, 3 round the face).
LABEL = (0, 1, 3, 2)
LAMBDA, DT, ITERATIONS = 0.5, 0.04, 150


def _homogeneous(t, tu) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = scipy.linalg.expm(np.cross(np.eye(3), np.asarray(tu)))  # exp([tu]x)
    T[:3, 3] = t
    return T


def _tutorial_settings():
    """``js.VISP`` with no stopping rule: the tutorial runs 150 iterations."""
    return js.VISP._replace(vision=js.VISP.vision._replace(threshold=0.0))


@pytest.fixture(scope="module")
def tutorial():
    target, ep = js.visp_episode(_homogeneous(*CMO), _homogeneous(*CDMO), OP, LAMBDA)
    f = jax.jit(
        lambda e: js.rollout_camera(
            None, target, e, jax.random.key(0), steps=ITERATIONS, settings=_tutorial_settings()
        )
    )
    return ep, jax.tree.map(np.asarray, f(ep)), f


def _visp_loop(cMo: np.ndarray, cdMo: np.ndarray, oP: np.ndarray):
    """The tutorial's loop in NumPy: features of ``cMo``, ``L`` at the current
    ``(x, y, Z)``, ``v = -lambda pinv(L) e`` (singular values below 1e-6 of the
    largest dropped), saturated to 1 m/s and 90 deg/s, ``wMc = wMc expm(v dt)``."""
    P = np.c_[oP, np.ones(4)]
    p_d = (cdMo @ P.T).T[:, :3]
    s_star = (p_d[:, :2] / p_d[:, 2:]).reshape(-1)
    wMc, wMo = np.eye(4), cMo.copy()
    twists = []
    for _ in range(ITERATIONS):
        p = (np.linalg.inv(wMc) @ wMo @ P.T).T[:, :3]
        x, y, Z = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2], p[:, 2]
        L = np.zeros((8, 6))
        L[0::2] = np.c_[-1 / Z, 0 * Z, x / Z, x * y, -(1 + x * x), y]
        L[1::2] = np.c_[0 * Z, -1 / Z, y / Z, 1 + y * y, -x * y, -x]
        e = np.c_[x, y].reshape(-1) - s_star
        v = -LAMBDA * np.linalg.pinv(L, rcond=1e-6) @ e
        v = v / max(1.0, np.max(np.abs(v) / np.r_[[1.0] * 3, [np.pi / 2] * 3]))
        twists.append(v)
        xi = np.zeros((4, 4))
        xi[:3, :3] = np.cross(np.eye(3), v[3:])
        xi[:3, 3] = v[:3]
        wMc = wMc @ scipy.linalg.expm(xi * DT)
    return np.asarray(twists), wMc


def test_features_are_the_ones_visp_prints(tutorial):
    ep, r, _ = tutorial
    h = r.history
    for i, (x, y, Z) in enumerate(VISP_INITIAL_XYZ):
        np.testing.assert_allclose(h.uv[0, LABEL[i]], (x, y), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(h.z_true[0, LABEL[i]], Z, rtol=1e-5)
        np.testing.assert_allclose(np.asarray(ep.uv_star)[LABEL[i]], VISP_DESIRED_XY[i], atol=1e-6)
    np.testing.assert_allclose(ep.z_star, 0.75, rtol=1e-12)


def test_every_iteration_matches_the_visp_loop(tutorial):
    """150 iterations, all active (no stop), each twist that of the transcription
    to 1e-10 (float64), the final camera pose to 1e-10 m and rad."""
    _, r, _ = tutorial
    v_visp, wMc = _visp_loop(_homogeneous(*CMO), _homogeneous(*CDMO), np.asarray(OP))
    h = r.history
    assert h.v_c.shape == (ITERATIONS, 6) and bool(h.active.all()) and not bool(r.converged)
    np.testing.assert_allclose(h.v_c, v_visp, atol=1e-10)
    T_w_c = js.Pose(h.R_w_c[-1], h.t_w_c[-1]) @ js.Pose.exp(jnp.asarray(h.v_c[-1]) * DT)
    np.testing.assert_allclose(T_w_c.as_matrix(), wMc, atol=1e-10)


def test_the_error_decays_at_the_gain_rate(tutorial):
    """Closed form: near the goal, with L at the true current depths, the error
    contracts by (1 - lambda dt) per iteration (first order), so |e|^2 by its
    square; over the 150 iterations (6 s) |e|^2 falls by about (1 - lambda dt)^298,
    within a factor of 2 (the start is far from the goal, where L changes)."""
    _, r, _ = tutorial
    err = r.history.feature_error
    ratio = err[101:150] / err[100:149]
    np.testing.assert_allclose(ratio, (1 - LAMBDA * DT) ** 2, rtol=2e-3)
    overall = err[-1] / err[0]
    assert 0.5 < overall / (1 - LAMBDA * DT) ** (2 * (ITERATIONS - 1)) < 2.0


def test_other_forms_run_in_the_same_program(tutorial):
    """The form is a traced value: the ``constant`` form (the first frame's
    ``L(s(0), Z(0))``, held) and ViSP's DESIRED run through the same compiled
    rollout. Each twist is ``-lambda pinv(L) e`` with that matrix (closed form,
    NumPy), and the first ``constant`` twist is the ``current`` one."""
    ep, r, f = tutorial
    h0 = r.history
    xy0, z0 = h0.uv[0], h0.z_true[0]
    xs = np.asarray(ep.uv_star)

    def L(xy, z):
        x, y = xy[:, 0], xy[:, 1]
        out = np.zeros((8, 6))
        out[0::2] = np.c_[-1 / z, 0 * z, x / z, x * y, -(1 + x * x), y]
        out[1::2] = np.c_[0 * z, -1 / z, y / z, 1 + y * y, -x * y, -x]
        return out

    for form, matrix in (("constant", L(xy0, z0)), ("desired", L(xs, np.asarray(ep.z_star)))):
        h = jax.tree.map(np.asarray, f(ep._replace(interaction=js.ibvs.form_index(form)))).history
        for k in (0, 40, 149):
            e = (h.uv[k] - xs).reshape(-1)
            v = -LAMBDA * np.linalg.pinv(matrix, rcond=1e-6) @ e
            v = v / max(1.0, np.max(np.abs(v) / np.r_[[1.0] * 3, [np.pi / 2] * 3]))
            np.testing.assert_allclose(h.v_c[k], v, atol=1e-10)
        if form == "constant":
            np.testing.assert_allclose(h.v_c[0], h0.v_c[0], atol=1e-12)
    assert f._cache_size() == 1
