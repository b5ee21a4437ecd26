"""The eye-in-hand arm: model, kinematics, control and the MJX rollout, against
MuJoCo C, the UR5e's DH parameters, finite differences and closed-form facts."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from jaxservo import arm as A
from jaxservo import arm_c
from jaxservo.joint_control import PIGains, PIState, pi_torque
from jaxservo.sim_arm import ArmSettings
from jaxservo.transforms import so3_exp
from jaxservo.vision_law import VisionSettings, settling, vision_init, vision_step
from tests import _arm, _jobs

#: The second tier (pyproject.toml): see the README's test commands.
pytestmark = pytest.mark.tier2

# UR5e DH parameters (Universal Robots): the oracle for the MJCF's kinematics.
DH_A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
DH_D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
DH_ALPHA = (np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0)
#: MJX against MuJoCo C over one second (float64): the physics is the same.
MJX_C_TOL_RAD = 1e-9


def dh_flange(q):
    T = np.eye(4)
    for qi, a, d, al in zip(q, DH_A, DH_D, DH_ALPHA, strict=True):
        cq, sq, ca, sa = np.cos(qi), np.sin(qi), np.cos(al), np.sin(al)
        T = T @ np.array(
            [[cq, -sq * ca, sq * sa, a * cq], [sq, cq * ca, -cq * sa, a * sq], [0, sa, ca, d], [0, 0, 0, 1]]
        )
    return T


@pytest.fixture(scope="module")
def sc():
    return _arm.scenario()[1]


def test_control_step_at_the_initial_state_is_finite_with_finite_derivatives(sc):
    """The rollout's pass 0 computes control_step on make_data's state (no
    kinematics yet) and discards it by a select: its values and its reverse-mode
    derivatives there (with respect to q0, the reference and the PI gains, the
    tuning gradient's inputs) must be finite, or a zero cotangent would still
    make the gradient NaN (0 * inf)."""
    from jaxservo.joint_control import pi_init
    from jaxservo.sim_arm import control_step

    arm, ep = sc.arm, sc.episode
    pi0 = pi_init(arm.nv, ep.q0.dtype)

    def f(q0, qd_ref, kp, ki):
        return control_step(arm, A.make_data(arm).replace(qpos=q0), qd_ref, PIGains(kp, ki), pi0)

    args = (ep.q0, jnp.full(arm.nv, 0.3), ep.pi.kp, ep.pi.ki)
    out, vjp = jax.vjp(f, *args)
    floats = [x for x in jax.tree.leaves(out) if jnp.issubdtype(x.dtype, jnp.inexact)]
    assert floats and all(bool(jnp.all(jnp.isfinite(x))) for x in floats)
    rng = np.random.default_rng(0)
    ct = jax.tree.map(
        lambda x: (
            jnp.asarray(rng.normal(size=x.shape), x.dtype)
            if jnp.issubdtype(x.dtype, jnp.inexact)
            else np.zeros(x.shape, jax.dtypes.float0)
        ),
        out,
    )
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in vjp(ct))


def test_model_loads_in_c_and_mjx_without_contacts_or_limits():
    m = _arm.mj_model()
    assert (m.nq, m.nv, m.nu) == (6, 6, 6)
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
    np.testing.assert_allclose(m.body_mass[1:], [3.761, 8.058, 2.846, 1.37, 1.3, 0.365])
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 1], [150, 150, 150, 28, 28, 28])
    assert np.all(m.jnt_limited) and m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_LIMIT
    assert m.opt.jacobian == mujoco.mjtJacobian.mjJAC_SPARSE
    arm = A.make_arm(m)
    assert not arm.constrained and A.make_data(arm)._impl.efc_J.shape[0] == 0
    assert A.make_arm(A.load_mj_model(joint_limits=True)).constrained
    # The camera's fovy gives the FLEA3's focal length (12 mm / 5.3 um).
    np.testing.assert_allclose(float(arm.camera.fx), 12e-3 / 5.3e-6, rtol=1e-8)


def test_kinematics_match_the_ur5e_dh_parameters(sc):
    arm = sc.arm
    f = jax.jit(lambda q: A.flange_pose(arm, A.kinematics(arm, A.make_data(arm).replace(qpos=q))))
    rng = np.random.default_rng(0)
    for q in rng.uniform(-np.pi, np.pi, (5, 6)):
        R, t = f(jnp.asarray(q))
        T = dh_flange(q)
        np.testing.assert_allclose(np.asarray(t), T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(np.asarray(R), T[:3, :3], atol=1e-12)


def test_bias_forces_match_mujoco_c(sc):
    m, arm = _arm.mj_model(), sc.arm

    def bias(q, v):
        with A.mjx_scope():
            d = A.make_data(arm).replace(qpos=q, qvel=v)
            return mjx.fwd_velocity(arm.mjx, mjx.fwd_position(arm.mjx, d)).qfrc_bias

    f = jax.jit(bias)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(1)
    for _ in range(3):
        d.qpos[:], d.qvel[:] = rng.uniform(-3, 3, 6), rng.normal(size=6)
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(
            np.asarray(f(jnp.asarray(d.qpos), jnp.asarray(d.qvel))), d.qfrc_bias, atol=1e-10
        )


def test_camera_jacobian_matches_finite_differences_and_mj_jac(sc):
    arm, q = sc.arm, sc.q_star + 0.1
    # A wrong hand-eye estimate: the Jacobian is that of the believed camera.
    R_f_c = so3_exp(jnp.asarray([0.02, -0.03, 0.05])) @ arm.R_f_c
    t_f_c = arm.t_f_c + jnp.asarray([0.01, 0.0, -0.01])

    @jax.jit
    def pose(q):
        d = A.kinematics(arm, A.make_data(arm).replace(qpos=q))
        R_w_f, t_w_f = A.flange_pose(arm, d)
        return R_w_f @ R_f_c, t_w_f + R_w_f @ t_f_c

    jacobian = jax.jit(
        lambda q: A.camera_jacobian(arm, A.kinematics(arm, A.make_data(arm).replace(qpos=q)), R_f_c, t_f_c)
    )
    J = jacobian(q)
    R0, t0 = pose(q)
    h = 1e-6
    for j in range(6):
        dq = jnp.zeros(6).at[j].set(h)
        (Rp, tp), (Rm, tm) = pose(q + dq), pose(q - dq)
        v = R0.T @ (tp - tm) / (2 * h)  # linear velocity in the camera frame
        W = R0.T @ (Rp - Rm) / (2 * h)  # skew(omega) in the camera frame
        w = jnp.asarray([W[2, 1], W[0, 2], W[1, 0]])
        np.testing.assert_allclose(np.asarray(J[:, j]), np.concatenate([v, w]), atol=1e-7)
    m = _arm.mj_model()
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(q)
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    Jc = arm_c.c_camera_jacobian(m, d, arm.flange_site, arm.flange_body, np.asarray(R_f_c), np.asarray(t_f_c))
    np.testing.assert_allclose(np.asarray(J), Jc, atol=1e-12)


def test_ik_reaches_poses_and_reports_failure(sc):
    solve_ik = jax.jit(A.solve_ik, static_argnames=("iterations", "tol"))  # one pose
    arm = sc.arm
    rng = np.random.default_rng(2)
    fk = jax.jit(lambda q: A.camera_pose_at(arm, q))
    for dq in rng.uniform(-0.3, 0.3, (3, 6)):
        R, t = fk(sc.q_star + jnp.asarray(dq))
        q, ok, err = solve_ik(arm, R, t, sc.q_star)
        assert bool(ok) and float(err) < 1e-9
        R2, t2 = fk(q)
        np.testing.assert_allclose(np.asarray(t2), np.asarray(t), atol=1e-10)
        np.testing.assert_allclose(np.asarray(R2), np.asarray(R), atol=1e-10)
    # Out of reach (2 m away): not ok, finite.
    q, ok, err = solve_ik(arm, R, t + jnp.asarray([2.0, 0.0, 0.0]), sc.q_star)
    assert not bool(ok) and np.all(np.isfinite(np.asarray(q)))


def test_damped_joint_velocity_inverts_away_from_singularities(sc):
    arm = sc.arm
    jacobian = jax.jit(
        lambda q: A.camera_jacobian(
            arm, A.kinematics(arm, A.make_data(arm).replace(qpos=q)), arm.R_f_c, arm.t_f_c
        )
    )
    inverse = jax.jit(lambda J, v: A.joint_velocity(J, v, w0=1e-3, damping_max=0.05))
    J = jacobian(sc.q_star)
    v = jnp.asarray([0.01, -0.02, 0.03, 0.1, -0.05, 0.2])
    qd, w = inverse(J, v)
    np.testing.assert_allclose(float(w), abs(float(jnp.linalg.det(J))), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(J @ qd), np.asarray(v), atol=1e-12)
    # At a wrist singularity (wrist 2 at 0: wrists 1 and 3 aligned) the damped
    # inverse stays finite and bounded.
    J = jacobian(sc.q_star.at[4].set(0.0))
    qd, w = inverse(J, v)
    assert float(w) < 1e-10 and np.all(np.isfinite(np.asarray(qd)))
    assert float(jnp.max(jnp.abs(qd))) < 100 * float(jnp.max(jnp.abs(v))) / 0.05


@pytest.mark.parametrize("xp", [np, jnp])
def test_pi_law_and_anti_windup(xp):
    gains = PIGains(xp.asarray([10.0, 10.0]), xp.asarray([100.0, 100.0]))
    state = PIState(xp.asarray([0.01, 0.5]))
    tau, new, excess = pi_torque(
        gains,
        state,
        xp.asarray([1.0, 1.0]),
        xp.asarray([0.9, 0.0]),
        xp.asarray([2.0, 2.0]),
        5.0,
        0.001,
        xp=xp,
    )
    # Joint 0: inside the limit, tau = b + kp e + ki (I + e dt).
    np.testing.assert_allclose(float(tau[0]), 2.0 + 10 * 0.1 + 100 * (0.01 + 0.1 * 0.001), rtol=1e-12)
    np.testing.assert_allclose(float(new.integral[0]), 0.01 + 0.1 * 0.001, rtol=1e-12)
    # Joint 1: saturated at +5 with its error pushing further: the integral is held.
    assert float(tau[1]) == 5.0 and float(excess[0]) == 0.0
    raw = 2.0 + 10 * 1.0 + 100 * (0.5 + 1.0 * 0.001)
    np.testing.assert_allclose(float(excess[1]), raw - 5.0, rtol=1e-12)
    assert float(new.integral[1]) == 0.5
    # Saturated but the error pulls back: integrate.
    tau, new, _ = pi_torque(
        gains,
        state,
        xp.asarray([0.0, -0.01]),
        xp.asarray([0.0, 0.0]),
        xp.asarray([0.0, 100.0]),
        5.0,
        0.001,
        xp=xp,
    )
    assert float(tau[1]) == 5.0 and float(new.integral[1]) < 0.5


def test_settling_time():
    err = jnp.asarray([5.0, 3.0, 0.5, 2.0, 0.9, 0.2, 0.1])
    st = settling(err, 1.0, 0.1, 0.3)  # in the band for the last 3 frames (0.3 s)
    assert bool(st.settled) and bool(st.in_band_at_end) and float(st.time) == pytest.approx(0.4)
    st = settling(err, 1.0, 0.1, 0.4)  # not for 0.4 s: in the band at the end, too late to tell
    assert not bool(st.settled) and bool(st.in_band_at_end) and float(st.time) == np.inf
    st = settling(err.at[-1].set(3.0), 1.0, 0.1, 0.0)
    assert not bool(st.settled) and not bool(st.in_band_at_end) and float(st.time) == np.inf


@pytest.fixture(scope="module")
def batch_run(sc):
    """Six 20 s episodes in one compiled batch (the one ``jaxservo run`` uses):
    [0] the paper's start, exact pixels; [1] at the desired pose with integer
    pixels; [2] starting with the target partly out of view; [3] at a wrist
    singularity; [4] as [0] with a one-frame vision latency; [5] the paper's
    start with integer pixels and 0.5 px noise."""
    ep = sc.episode
    eps = _arm.batch(ep, _arm.BATCH)
    q_sing = sc.q_star.at[4].set(0.0)
    off, _ = _episodes_off_view(sc)
    eps = eps._replace(
        q0=jnp.stack([ep.q0, sc.q_star, off, q_sing, ep.q0, ep.q0]),
        rounding=jnp.asarray([False, True, True, True, False, True]),
        latency=jnp.asarray([False, False, False, False, True, False]),
        noise_px=jnp.asarray([0.0, 0.0, 0.0, 0.0, 0.0, 0.5]),
    )
    keys = jax.random.split(jax.random.key(0), _arm.BATCH)
    f = _arm.batched_rollout()
    return eps, keys, jax.tree.map(np.asarray, f(sc.arm, sc.target, eps, keys))


def _episodes_off_view(sc):
    from jaxservo.scenario import episodes_from

    eps, ok = episodes_from(sc, jnp.asarray([[0.095, 0.0, -0.05]]), jnp.zeros((1, 3)))
    assert not bool(ok[0])  # a vertex starts outside the image
    return eps.q0[0], ok


def test_mjx_rollout_matches_mujoco_c_over_one_second(sc, batch_run):
    eps, keys, r = batch_run
    ep0 = jax.tree.map(lambda x: x[0], eps)
    h_c = arm_c.rollout_c(
        _arm.mj_model(), sc.arm, _arm.c_controller(), ep0, keys[0], frames=_arm.SECOND, settings=_arm.SETTINGS
    )
    h = jax.tree.map(lambda x: x[0, : _arm.SECOND], r.history)
    assert np.abs(h_c.q[-1] - h_c.q[0]).max() > 0.1  # it moved
    assert np.abs(h.q - h_c.q).max() < MJX_C_TOL_RAD
    assert np.abs(h.qd - h_c.qd).max() < 1e3 * MJX_C_TOL_RAD
    assert np.abs(h.uv - h_c.uv).max() < 1e-6
    np.testing.assert_allclose(h.v_c, h_c.v_c, atol=1e-9)


def test_arm_holds_still_at_the_goal_under_gravity_compensation(batch_run):
    _, _, r = batch_run
    h = jax.tree.map(lambda x: x[1], r.history)
    # Integer pixels at the taught pose: e = 0 exactly, so v_c = 0 and the PI loop
    # with the bias-force feed-forward holds the arm where it is.
    assert np.all(h.pixel_error == 0) and np.all(h.v_c == 0)
    assert np.abs(h.q - h.q[0]).max() < 1e-12
    assert bool(r.settled[1]) and float(r.settling_time[1]) == 0.0
    assert not (r.left_image[1] or r.joint_limit[1] or r.singular[1])


def test_flags_mark_episodes_and_never_stop_the_batch(sc, batch_run):
    eps, keys, r = batch_run
    assert list(r.left_image) == [False, False, True, True, False, False]
    assert list(r.singular) == [False, False, False, True, False, False]
    assert not np.any(r.joint_limit)
    # The start at the paper's pose converges with and without latency; with 0.5 px
    # noise the error ends at the noise level (inside 3 px), not in the 1 px band.
    assert np.all(r.settled[[0, 4]]) and np.all(r.final_pixel_error[[0, 4]] <= 1.0)
    assert r.final_pixel_error[5] < 3.0 < 100 * 3.0 < r.history.pixel_error[5, 0]
    for leaf in jax.tree.leaves(r.history):
        if np.issubdtype(leaf.dtype, np.floating):
            assert np.all(np.isfinite(leaf))
    # Tight joint ranges: every moving episode is flagged, in the same compiled batch.
    # (Built from host values, as make_arm builds its arrays: a device-computed
    # array would be committed and make jit compile the batch again.)
    tight = sc.arm.__class__(**{**sc.arm.__dict__, "q_max": jnp.asarray(np.asarray(sc.q_star) + 0.01)})
    r2 = _arm.batched_rollout()(tight, sc.target, eps, keys)
    assert bool(r2.joint_limit[0]) and not bool(r.joint_limit[0])


def test_cuboid_target_servos_in_the_same_compiled_batch(sc, batch_run):
    _, sc_c = _arm.scenario(target="cuboid")
    eps = _arm.batch(sc_c.episode, _arm.BATCH)
    keys = jax.random.split(jax.random.key(1), _arm.BATCH)
    r = _arm.batched_rollout()(sc_c.arm, sc_c.target, eps, keys)
    assert not np.any(r.left_image) and np.all(r.settled)
    assert float(r.final_pixel_error[0]) <= 1.0 < float(r.history.pixel_error[0, 0])
    assert sc_c.target.face.a == 0.04 and sc_c.target.face.b == 0.03


def test_one_frame_latency_applies_the_previous_image(sc, batch_run):
    eps, _, r = batch_run
    ep = jax.tree.map(lambda x: x[4], eps)
    h = jax.tree.map(lambda x: x[4], r.history)
    # The no-latency law applied to the previous frame's image gives this frame's twist.
    ctrl = jax.jit(jax.vmap(lambda uv, z: _twist(ep._replace(latency=jnp.asarray(False)), uv, z)))
    v_prev = np.asarray(ctrl(jnp.asarray(h.uv), jnp.asarray(h.z_true)))
    np.testing.assert_allclose(h.v_c[1:], v_prev[:-1], atol=1e-12)
    np.testing.assert_allclose(h.v_c[0], v_prev[0], atol=1e-12)
    assert np.abs(h.v_c[1:] - v_prev[1:]).max() > 1e-6  # not the current image's


def _twist(ep, uv, z_true):
    """The shared law's first twist on one image (no latency, no continuity term)."""
    s = _arm.SETTINGS.vision
    out, _ = vision_step(ep, s, vision_init(ep, s, uv, z_true), uv, z_true, 0.033)
    return out.v_c


def test_largest_batch_in_float32_matches_float64(batch_run):
    """The largest batch the project ships (4096, the benchmark's) in float32 with
    JAX's default configuration (x64 off, its own process: the background job
    ``arm-f32``; hang-guarded by CPU progress): it finishes, stays finite, and its nominal
    episode follows the float64 one."""
    job = _jobs.get("arm-f32").wait()
    with np.load(job.out) as res:
        q, x64 = res["q"], bool(res["x64"])
    assert not x64 and q.dtype == np.float32 and q.shape[0] == 4096
    assert np.all(np.isfinite(q))
    _, _, r64 = batch_run
    assert q.shape[1] == _arm.F32_FRAMES
    assert np.abs(q[0] - r64.history.q[0, : _arm.F32_FRAMES]).max() < 1e-4
    # A higher gain moves the arm further in the first second.
    moved = np.abs(q[:, -1] - q[:, 0]).max(axis=1)
    assert moved[-1] > moved[1] > 0


def test_arm_settings_validate():
    with pytest.raises(ValueError, match="camera rate"):
        ArmSettings(VisionSettings(rate=5000.0)).steps_per_frame(0.001)
    assert ArmSettings().steps_per_frame(0.001) == 33
