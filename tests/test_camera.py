import cv2
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxservo import camera as cm

TOL64 = 1e-12
TOL32 = 1e-5


def _points(rng, n=50):
    return np.c_[rng.normal(size=(n, 2)) * 0.1, rng.uniform(0.2, 1.0, n)]


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_project_normalize_roundtrip(dtype):
    cam = cm.flea3(dtype)
    p = jnp.asarray(_points(np.random.default_rng(0)), dtype)
    uv = cm.project(cam, p)
    assert uv.dtype == dtype and uv.shape == (50, 2)
    m = cm.ray(cam, uv)
    tol = TOL64 if dtype == jnp.float64 else TOL32
    np.testing.assert_allclose(m * p[:, 2:3], p, rtol=tol, atol=tol)
    np.testing.assert_allclose(cm.denormalize(cam, cm.normalize(cam, uv)), uv, rtol=tol)


def test_project_matches_opencv():
    cam = cm.flea3()
    p = _points(np.random.default_rng(1))
    uv_cv, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), np.asarray(cam.K), None)
    np.testing.assert_allclose(cm.project(cam, jnp.asarray(p)), uv_cv[:, 0], rtol=0, atol=1e-9)


def test_flea3_preset():
    cam = cm.flea3()
    assert (cam.width, cam.height) == (1280, 1024)
    np.testing.assert_allclose(cam.fx, 12e-3 / 5.3e-6)
    assert float(cam.fx) == float(cam.fy)
    assert (float(cam.cx), float(cam.cy)) == (639.5, 511.5)


def test_quantize_rounds_with_straight_through_gradient():
    uv = jnp.array([[1.2, 2.7], [-0.4, 3.5]])
    np.testing.assert_array_equal(cm.quantize(uv), jnp.round(uv))
    w = jnp.array([[1.0, 2.0], [3.0, 4.0]])
    g = jax.grad(lambda x: jnp.sum(cm.quantize(x) * w))(uv)
    np.testing.assert_array_equal(g, w)


def test_pixel_noise_is_deterministic_and_scaled():
    uv = jnp.zeros((100_000, 2))
    key = jax.random.PRNGKey(3)
    a = cm.pixel_noise(key, uv, 0.7)
    np.testing.assert_array_equal(a, cm.pixel_noise(key, uv, 0.7))
    assert abs(float(jnp.std(a)) - 0.7) < 0.01
    assert abs(float(jnp.mean(a))) < 0.01


def test_in_view_mask():
    cam = cm.flea3()
    p = jnp.array(
        [
            [0.0, 0.0, 0.5],  # centre
            [0.0, 0.0, -0.5],  # behind
            [1.0, 0.0, 0.5],  # far right, outside
            [0.0, 0.0, 1e-5],  # too close
        ]
    )
    np.testing.assert_array_equal(cm.in_view(cam, p), [True, False, False, False])
    # Exactly at the image border (pixel-centre convention, border at -0.5).
    edge = jnp.array([[(-0.5 - 639.5) / float(cam.fx), 0.0, 1.0]])
    assert bool(cm.in_view(cam, edge)[0])
    assert not bool(cm.in_view(cam, edge, margin=1.0)[0])
    assert np.all(np.isfinite(cm.project(cam, p)))


def test_camera_is_a_pytree_with_static_size():
    cam = cm.flea3()
    leaves, treedef = jax.tree_util.tree_flatten(cam)
    assert len(leaves) == 4
    batch = jax.tree_util.tree_map(lambda x: jnp.stack([x, 2 * x]), cam)
    uv = jax.vmap(lambda c: cm.project(c, jnp.array([0.1, 0.0, 1.0])))(batch)
    assert uv.shape == (2, 2)
    g = jax.grad(lambda c: cm.project(c, jnp.array([0.1, 0.0, 1.0]))[0])(cam)
    np.testing.assert_allclose(g.fx, 0.1)
    np.testing.assert_allclose(g.cx, 1.0)
    assert jax.tree_util.tree_unflatten(treedef, leaves).width == 1280


_MJCF = """
<mujoco>
  <worldbody>
    <body name="b" pos="0.1 -0.2 0.5" euler="20 -30 45">
      <camera name="cam" pos="0 0 0" euler="10 5 -15"/>
    </body>
  </worldbody>
</mujoco>
"""


def test_mujoco_camera_frame_conversion():
    model = mujoco.MjModel.from_xml_string(_MJCF)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    pos = data.cam_xpos[0]
    R_w_mj = data.cam_xmat[0].reshape(3, 3)
    # A point 1 m along MuJoCo's viewing direction (-z) and slightly "up" (+y).
    p_w = pos + R_w_mj @ np.array([0.0, 0.1, -1.0])
    p_mj = R_w_mj.T @ (p_w - pos)
    p_c = np.asarray(cm.mujoco_to_camera(jnp.asarray(p_mj)))
    np.testing.assert_allclose(p_c, [0.0, -0.1, 1.0], atol=1e-12)  # in front, and up is -y
    R_w_c = np.asarray(cm.rotation_mujoco_to_camera(jnp.asarray(R_w_mj)))
    np.testing.assert_allclose(R_w_c.T @ (p_w - pos), p_c, atol=1e-12)
    assert np.isclose(np.linalg.det(R_w_c), 1.0)
    np.testing.assert_allclose(cm.camera_to_mujoco(jnp.asarray(p_c)), p_mj, atol=1e-12)
    # Twists: converting a twist then moving a point equals moving then converting.
    rng = np.random.default_rng(0)
    v_mj = rng.normal(size=6)
    q_mj = rng.normal(size=3)
    vel_mj = v_mj[:3] + np.cross(v_mj[3:], q_mj)
    v_c = np.asarray(cm.twist_mujoco_to_camera(jnp.asarray(v_mj)))
    q_c = np.asarray(cm.mujoco_to_camera(jnp.asarray(q_mj)))
    np.testing.assert_allclose(
        v_c[:3] + np.cross(v_c[3:], q_c), cm.mujoco_to_camera(jnp.asarray(vel_mj)), atol=1e-12
    )
