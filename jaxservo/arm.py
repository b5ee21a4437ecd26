"""The eye-in-hand 6-DOF arm (paper section IV-C): its MJCF model, camera pose,
camera Jacobian, inverse kinematics and the mapping of a camera twist to joint
velocities.

The shipped model (``assets/ur5e_eye_in_hand.xml``) is a UR5e-class arm with
the FLEA3 camera on its flange, the paper's 2 cm black square on a plate and an
optional cuboid. Frames: ``w`` world (= robot base), ``f`` flange (DH frame 6),
``c`` the camera in the paper's convention (z forward, x right, y down; the
MuJoCo camera is ``diag(1, -1, -1)`` of it), ``o`` the target object.

Functions take an :class:`Arm` (a pytree: the MJX model plus the few arrays the
servo needs) and an ``mjx.Data`` for one arm; batch them with ``jax.vmap``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
from importlib import resources
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# mujoco.mjx prints "Failed to import warp" on import when the optional Warp
# backend is absent (jaxservo uses the JAX backend); keep that out of our output.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

from jaxservo._checks import check_shape
from jaxservo._linalg import det_small, solve_small
from jaxservo._scan import tie
from jaxservo.camera import Camera, rotation_mujoco_to_camera
from jaxservo.geometry import Cuboid, square
from jaxservo.transforms import so3_exp, so3_log

Array = jax.Array

#: A configuration with the flange pointing down, in front of the base (rad).
HOME_Q = (3.1416, -1.9, 1.9, -1.571, -1.571, 0.0)
#: The shipped targets: body name -> its servoed face as a jaxservo model.
TARGET_BODIES = ("target", "cuboid")
#: The cuboid of the shipped model (sides along x, y, z [m]); its top face is face 1.
CUBOID = Cuboid(0.04, 0.03, 0.02)
CUBOID_TOP_FACE = 1


def mjx_scope():
    """Context for MJX calls: NumPy rank promotion allowed. MJX broadcasts ranks
    internally; jaxservo's own code (and its strict tests) may forbid it."""
    return jax.numpy_rank_promotion("allow")


def model_path() -> Path:
    """Path of the shipped MJCF, ``jaxservo/assets/ur5e_eye_in_hand.xml``."""
    return Path(str(resources.files("jaxservo") / "assets" / "ur5e_eye_in_hand.xml"))


def load_mj_model(
    path: str | Path | None = None, *, joint_limits: bool = False, timestep: float | None = None
) -> mujoco.MjModel:
    """The MuJoCo C model. ``joint_limits=False`` (default) disables the joint-limit
    constraint (``mjDSBL_LIMIT``): no constraint solver runs, the rollout stays
    differentiable, and episodes that leave the joint ranges are flagged instead.
    ``timestep`` [s] overrides the MJCF's 1 ms."""
    m = mujoco.MjModel.from_xml_path(str(path or model_path()))
    if timestep is not None:
        m.opt.timestep = timestep
    if not joint_limits:
        m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_LIMIT
    return m


@dataclasses.dataclass(frozen=True)
class Arm:
    """The arm as the servo sees it (a pytree; the integers are static).

    Attributes:
      mjx: the MJX model.
      q_min, q_max: (nv,) joint ranges [rad] (flagged, not enforced by default).
      tau_max: (nv,) motor torque limits [N m].
      R_f_c, t_f_c: the true hand-eye transform, camera (paper frame) in the flange.
      camera: the camera's intrinsics (the FLEA3 preset; fovy of the MJCF camera).
      R_w_o, t_w_o: (2, 3, 3), (2, 3) poses of the target frames of
        :data:`TARGET_BODIES` in the world.
      eye_site, flange_site, flange_body: MuJoCo ids.
      dt: the physics time step [s] (static: it sets the steps per camera frame).
      constrained: the model has constraint rows (joint limits enabled), so each
        step runs MuJoCo's constraint solver (not reverse-differentiable).
    """

    mjx: mjx.Model
    q_min: Array
    q_max: Array
    tau_max: Array
    R_f_c: Array
    t_f_c: Array
    camera: Camera
    R_w_o: Array
    t_w_o: Array
    eye_site: int
    flange_site: int
    flange_body: int
    dt: float
    constrained: bool

    @property
    def nv(self) -> int:
        return self.q_min.shape[0]


jax.tree_util.register_dataclass(
    Arm,
    data_fields=["mjx", "q_min", "q_max", "tau_max", "R_f_c", "t_f_c", "camera", "R_w_o", "t_w_o"],
    meta_fields=["eye_site", "flange_site", "flange_body", "dt", "constrained"],
)


def _cast_floats(tree, dtype):
    """Cast the floating leaves of an MJX pytree (NumPy or JAX) to ``dtype``."""

    def cast(x):
        if isinstance(x, np.ndarray | np.generic) and np.issubdtype(x.dtype, np.floating):
            return x.astype(dtype)
        if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating):
            if not isinstance(x, jax.core.Tracer) and not x.weak_type:
                # Concrete arrays (the model) without an eager XLA program per
                # shape: unchanged, or widened on the host (exact).
                if x.dtype == dtype:
                    return x
                if jnp.dtype(dtype).itemsize > x.dtype.itemsize:
                    return jax.device_put(np.asarray(x).astype(dtype), x.sharding)
            return x.astype(dtype)
        return x

    return jax.tree.map(cast, tree)


def _local_device():
    """This process's first device: MJX's default, ``jax.devices()[0]``, belongs
    to process 0 in a multi-process (``jax.distributed``) run."""
    return jax.local_devices()[0]


def make_data(arm: Arm) -> mjx.Data:
    """``mjx.make_data`` in the arm's float dtype."""
    with mjx_scope():
        return _cast_floats(mjx.make_data(arm.mjx, device=_local_device()), arm.q_min.dtype)


def make_arm(m: mujoco.MjModel, camera: Camera | None = None, dtype=None) -> Arm:
    """The :class:`Arm` of a MuJoCo model shaped like the shipped one (sites
    ``eye_site``, ``flange``, ``target``, ``cuboid``; one motor per joint).

    ``camera`` defaults to intrinsics computed from the MJCF camera ``eye``
    (its fovy and resolution, principal point at the image centre). ``dtype``:
    float32 or float64 (default: JAX's default float).
    """
    eye = m.site("eye_site").id
    flange = m.site("flange").id
    if camera is None:
        cam = m.camera("eye").id
        width, height = (int(x) for x in m.cam_resolution[cam])
        f = 0.5 * height / np.tan(np.deg2rad(float(m.cam_fovy[cam])) / 2)
        c = lambda x: np.float64(x)  # NumPy scalars: cast below without an XLA program
        camera = Camera(c(f), c(f), c((width - 1) / 2), c((height - 1) / 2), width=width, height=height)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    R_w_f = d.site_xmat[flange].reshape(3, 3)
    # rotation_mujoco_to_camera in NumPy (a sign flip of two columns: exact).
    R_w_c = d.site_xmat[eye].reshape(3, 3) * np.array([1.0, -1.0, -1.0])
    R_f_c = R_w_f.T @ R_w_c
    t_f_c = R_w_f.T @ (d.site_xpos[eye] - d.site_xpos[flange])
    R_w_o = np.stack([d.site_xmat[m.site(n).id].reshape(3, 3) for n in TARGET_BODIES])
    t_w_o = np.stack([d.site_xpos[m.site(n).id] for n in TARGET_BODIES])
    if m.nu != m.nv or np.any(m.actuator_trnid[:, 0] != np.arange(m.nv)):
        raise ValueError("make_arm expects one motor per joint, in joint order")
    dtype = jnp.dtype(dtype) if dtype is not None else jnp.dtype(jax.dtypes.canonicalize_dtype(np.float64))
    a = lambda x: jax.device_put(np.asarray(x, dtype))  # host arrays: no eager XLA program
    with mjx_scope():
        mx = _cast_floats(mjx.put_model(m, device=_local_device()), dtype)
    return Arm(
        mjx=mx,
        q_min=a(m.jnt_range[:, 0]),
        q_max=a(m.jnt_range[:, 1]),
        tau_max=a(m.actuator_ctrlrange[:, 1]),
        R_f_c=a(R_f_c),
        t_f_c=a(t_f_c),
        camera=camera.astype(dtype),
        R_w_o=a(R_w_o),
        t_w_o=a(t_w_o),
        eye_site=int(eye),
        flange_site=int(flange),
        flange_body=int(m.site_bodyid[flange]),
        dt=float(m.opt.timestep),
        constrained=_constraint_rows(mx) > 0,
    )


def _constraint_rows(mx: mjx.Model) -> int:
    """The number of constraint rows of ``mjx.make_data(mx)`` (its shapes only:
    no arrays made, no XLA program compiled)."""
    with mjx_scope():
        return int(jax.eval_shape(lambda: mjx.make_data(mx, device=_local_device()))._impl.efc_J.shape[0])


def target_face(target: str):
    """The servoed face of a shipped target: ``"square"`` (the paper's 2 cm square)
    or ``"cuboid"`` (the top face of :data:`CUBOID`). Returns (index into
    ``Arm.R_w_o``, vertices (4, 3) in the target frame, their Rectangle)."""
    if target == "square":
        face = square(0.02)
        return 0, face.vertices(), face
    if target == "cuboid":
        return 1, CUBOID.face_vertices(CUBOID_TOP_FACE), CUBOID.face(CUBOID_TOP_FACE)
    raise ValueError(f"target must be 'square' or 'cuboid', got {target!r}")


# --------------------------------------------------------------------------- kinematics


def kinematics(arm: Arm, d: mjx.Data) -> mjx.Data:
    """Site poses and the quantities :func:`camera_jacobian` needs, for ``d.qpos``."""
    with mjx_scope():
        return mjx.com_pos(arm.mjx, mjx.kinematics(arm.mjx, d))


def flange_pose(arm: Arm, d: mjx.Data) -> tuple[Array, Array]:
    """``(R_w_f (3, 3), t_w_f (3,))`` from site poses (after :func:`kinematics`)."""
    return d.site_xmat[arm.flange_site].reshape(3, 3), d.site_xpos[arm.flange_site]


def camera_pose(arm: Arm, d: mjx.Data) -> tuple[Array, Array]:
    """The true camera pose ``(R_w_c, t_w_c)`` (paper frame) from the ``eye`` site."""
    R_w_mj = d.site_xmat[arm.eye_site].reshape(3, 3)
    return rotation_mujoco_to_camera(R_w_mj), d.site_xpos[arm.eye_site]


def camera_jacobian(arm: Arm, d: mjx.Data, R_f_c: Array, t_f_c: Array) -> Array:
    """(6, nv) Jacobian ``J_c`` with ``v_c = J_c qdot``: the twist (linear, angular)
    of a camera at hand-eye transform ``(R_f_c, t_f_c)``, in that camera's frame.

    Pass the controller's (possibly wrong) hand-eye estimate to model a
    calibration error. Needs :func:`kinematics` of ``d``. ``R_f_c`` (3, 3),
    ``t_f_c`` (3,) [m].
    """
    check_shape("camera_jacobian", "R_f_c", R_f_c, (3, 3))
    check_shape("camera_jacobian", "t_f_c", t_f_c, (3,))
    R_w_f, t_w_f = flange_pose(arm, d)
    p_w = t_w_f + R_w_f @ t_f_c
    with mjx_scope():
        jacp, jacr = mjx.jac(arm.mjx, d, p_w, arm.flange_body)  # (nv, 3) each
    R_w_c = R_w_f @ R_f_c
    return jnp.concatenate([R_w_c.T @ jacp.T, R_w_c.T @ jacr.T], axis=0)


def manipulability(J: Array) -> Array:
    """Yoshikawa's measure ``sqrt(det(J J^T))`` of a (6, nv) Jacobian (``|det J|`` for
    nv = 6), by unrolled elimination (no batched LAPACK call under ``vmap``)."""
    check_shape("manipulability", "J", J, (6, None))
    if J.shape[0] == J.shape[1]:
        return jnp.abs(det_small(J, loop=True))
    return jnp.sqrt(jnp.maximum(det_small(J @ J.T, loop=True), 0.0))


def joint_velocity(J: Array, v: Array, *, w0: float, damping_max: float) -> tuple[Array, Array]:
    """``qdot = J^T (J J^T + lambda^2 I)^-1 v`` (6,), damped near singularities.

    The damping grows as Yoshikawa's manipulability ``w`` falls below ``w0``:
    ``lambda^2 = damping_max^2 (1 - w / w0)^2`` (Nakamura and Hanafusa), zero above.
    ``J`` (6, nv), ``v`` (6,). Returns ``(qdot (nv,), w ())``.
    """
    check_shape("joint_velocity", "J", J, (6, None))
    check_shape("joint_velocity", "v", v, (6,))
    w = manipulability(J)
    lam2 = jnp.where(w < w0, damping_max**2 * (1.0 - w / w0) ** 2, 0.0)
    A = J @ J.T + lam2 * jnp.eye(J.shape[0], dtype=J.dtype)
    y, _ = solve_small(A, v, loop=True)
    return J.T @ y, w


def camera_pose_at(arm: Arm, q: Array) -> tuple[Array, Array]:
    """The true camera pose ``(R_w_c, t_w_c)`` at joint angles ``q`` (nv,)."""
    d = kinematics(arm, make_data(arm).replace(qpos=q))
    return camera_pose(arm, d)


def solve_ik(
    arm: Arm, R_w_c: Array, t_w_c: Array, q_seed: Array, *, iterations: int = 50, tol: float | None = None
) -> tuple[Array, Array, Array]:
    """Joint angles that put the camera at ``(R_w_c, t_w_c)``: damped Gauss-Newton on
    the camera-frame pose error ``(R_c^T (t* - t), log(R_c^T R*))`` from ``q_seed``.

    Returns ``(q (nv,), ok, error)``: ``error`` is the final pose error's norm
    ([m] and [rad] together) and ``ok`` says it is below ``tol`` and ``q`` is
    within the joint ranges (default ``tol``: 1e-7 in float64, 1e-4 in float32).
    Fixed iteration count: jit- and vmap-able. ``R_w_c`` (3, 3), ``t_w_c`` (3,)
    [m], ``q_seed`` (nv,) [rad].
    """
    check_shape("solve_ik", "R_w_c", R_w_c, (3, 3))
    check_shape("solve_ik", "t_w_c", t_w_c, (3,))
    check_shape("solve_ik", "q_seed", q_seed, (arm.nv,))
    if tol is None:
        tol = 1e-7 if q_seed.dtype == jnp.float64 else 1e-4
    d0 = make_data(arm)

    def residual(q):
        d = kinematics(arm, d0.replace(qpos=q))
        R, t = camera_pose(arm, d)
        err = jnp.concatenate([R.T @ (t_w_c - t), so3_log(R.T @ R_w_c)])
        return err, d

    def body(carry, i):
        q, _ = carry
        err, d = residual(q)
        J = camera_jacobian(arm, d, arm.R_f_c, arm.t_f_c)
        # The pose error is expressed in the current camera frame, as J is.
        lam2 = 1e-6 + 1e-2 * jnp.sum(err * err)
        dq, _ = solve_small(J.T @ J + lam2 * jnp.eye(arm.nv, dtype=q.dtype), J.T @ err, loop=True)
        step = jnp.minimum(1.0, 0.5 / jnp.maximum(jnp.max(jnp.abs(dq)), 1e-12))
        # The last pass only evaluates the final error: one copy of the
        # kinematics in the program (its HLO is most of the setup's compile).
        return (jnp.where(i < iterations, q + step * dq, q), err), None

    err0 = tie(jnp.zeros(6, q_seed.dtype), q_seed)  # batched with the seed under vmap
    (q, err), _ = jax.lax.scan(body, (q_seed, err0), jnp.arange(iterations + 1))
    e = jnp.sqrt(jnp.sum(err * err))
    ok = (e < tol) & jnp.all(q >= arm.q_min) & jnp.all(q <= arm.q_max)
    return q, ok, e


def look_at(t_w_o: Array, R_w_o: Array, depth: Array, tilt: Array, roll: Array) -> tuple[Array, Array]:
    """A camera pose looking at the target frame's origin along its -z normal.

    ``depth`` [m] from the origin; ``tilt`` (2,) rotations [rad] of the viewing
    direction about the target's x and y axes; ``roll`` [rad] about the optical
    axis. Returns ``(R_w_c, t_w_c)``; zero tilt and roll give a fronto-parallel
    view with the camera's x along the target's x.
    """
    R_o_c0 = jnp.diag(jnp.asarray([1.0, -1.0, -1.0], t_w_o.dtype))
    zero = jnp.zeros_like(depth)
    R_tilt = so3_exp(jnp.stack([tilt[0], tilt[1], zero]))
    R_o_c = R_tilt @ R_o_c0 @ so3_exp(jnp.stack([zero, zero, roll]))
    t_o_c = -depth * R_o_c[:, 2]
    return R_w_o @ R_o_c, t_w_o + R_w_o @ t_o_c
