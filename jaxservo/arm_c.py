"""The same episode on MuJoCo C: an ``mj_step1`` / control / ``mj_step2`` loop in
Python, the cross-check of :func:`jaxservo.sim_arm.rollout` and the baseline of
``experiments/bench_rollout.py``.

The physics is MuJoCo C's; the inner PI law is :func:`jaxservo.joint_control.pi_torque`
on NumPy arrays; the camera Jacobian comes from ``mj_jac``. The vision update
(image, depths, IBVS law, damped inverse) is jaxservo's own
:func:`jaxservo.sim_arm.arm_vision_step` (the shared vision law), compiled once and called once per frame
with the C kinematics, so that a difference between the two rollouts measures
the physics (MJX against C), not two implementations of the controller.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import mujoco
import numpy as np

from jaxservo.arm import Arm
from jaxservo.camera import rotation_mujoco_to_camera
from jaxservo.geometry import Target
from jaxservo.joint_control import PIGains, pi_init, pi_torque
from jaxservo.sim_arm import ArmEpisode, ArmSettings, arm_vision_step
from jaxservo.transforms import Pose
from jaxservo.vision_law import measure, vision_init


class CHistory(NamedTuple):
    """Per camera frame, at the frame's start: ``q``, ``qd`` (F, nv), ``uv`` (F, 4, 2),
    ``v_c`` (F, 6), as in :class:`jaxservo.sim_arm.ArmHistory`."""

    q: np.ndarray
    qd: np.ndarray
    uv: np.ndarray
    v_c: np.ndarray


class CController(NamedTuple):
    """The compiled per-frame functions of one (arm, target, settings)."""

    first: callable
    frame: callable


def c_controller(arm: Arm, target: Target, settings: ArmSettings) -> CController:
    """Compile the vision functions the C loop calls (once per frame)."""
    frame_dt = settings.steps_per_frame(arm.dt) * arm.dt

    def image(episode, R_mj, t_w_c, key):
        p_w = Pose(episode.R_w_o, episode.t_w_o) @ target.p_o
        return measure(arm.camera, p_w, Pose(rotation_mujoco_to_camera(R_mj), t_w_c), episode, key)

    def first(episode, R_mj, t_w_c, key):
        m = image(episode, R_mj, t_w_c, key)
        return vision_init(episode, settings.vision, m.uv, m.z_true)

    def frame(episode, state, R_mj, t_w_c, J_c, key):
        m = image(episode, R_mj, t_w_c, key)
        qd_ref, _, out, state = arm_vision_step(episode, settings, state, m.uv, m.z_true, J_c, frame_dt)
        return qd_ref, out.v_c, m.uv, state

    return CController(jax.jit(first), jax.jit(frame))


def c_frame_physics(
    m: mujoco.MjModel, d: mujoco.MjData, gains: PIGains, pi, qd_ref: np.ndarray, tau_max: np.ndarray, n: int
):
    """``n`` physics steps of MuJoCo C under the PI law holding ``qd_ref`` (nv,).
    Changes ``d`` in place; returns the PI state."""
    dt = m.opt.timestep
    for _ in range(n):
        mujoco.mj_step1(m, d)
        tau, pi, _ = pi_torque(gains, pi, qd_ref, d.qvel, d.qfrc_bias, tau_max, dt, xp=np)
        d.ctrl[:] = tau
        mujoco.mj_step2(m, d)
    return pi


def c_camera_jacobian(m, d, flange_site: int, flange_body: int, R_f_c, t_f_c) -> np.ndarray:
    """(6, nv) camera Jacobian from ``mj_jac`` (as :func:`jaxservo.arm.camera_jacobian`);
    needs ``mj_kinematics`` and ``mj_comPos`` of ``d``."""
    R_w_f = d.site_xmat[flange_site].reshape(3, 3)
    p = d.site_xpos[flange_site] + R_w_f @ t_f_c
    jacp = np.zeros((3, m.nv))
    jacr = np.zeros((3, m.nv))
    mujoco.mj_jac(m, d, jacp, jacr, p, flange_body)
    R_w_c = R_w_f @ R_f_c
    return np.concatenate([R_w_c.T @ jacp, R_w_c.T @ jacr])


def rollout_c(
    m: mujoco.MjModel,
    arm: Arm,
    ctrl: CController,
    episode: ArmEpisode,
    key: jax.Array,
    *,
    frames: int,
    settings: ArmSettings,
) -> CHistory:
    """Roll out ``episode`` for ``frames`` frames on MuJoCo C (model ``m``, the C
    twin of ``arm``), from rest at ``episode.q0``. Noise keys are those of
    :func:`jaxservo.sim_arm.rollout` with the same ``key``."""
    n = settings.steps_per_frame(m.opt.timestep)
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(episode.q0)
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    keys = jax.random.split(key, frames)
    eye = arm.eye_site
    state = ctrl.first(episode, d.site_xmat[eye].reshape(3, 3), d.site_xpos[eye].copy(), keys[0])
    gains = PIGains(np.asarray(episode.pi.kp), np.asarray(episode.pi.ki))
    pi = pi_init(m.nv, np.float64, xp=np)
    tau_max = np.asarray(arm.tau_max)
    R_f_c, t_f_c = np.asarray(episode.R_f_c_model), np.asarray(episode.t_f_c_model)
    out = {k: [] for k in CHistory._fields}
    for k in range(frames):
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        J_c = c_camera_jacobian(m, d, arm.flange_site, arm.flange_body, R_f_c, t_f_c)
        qd_ref, v_c, uv, state = ctrl.frame(
            episode, state, d.site_xmat[eye].reshape(3, 3), d.site_xpos[eye].copy(), J_c, keys[k]
        )
        qd_ref = np.asarray(qd_ref)
        out["q"].append(d.qpos.copy())
        out["qd"].append(d.qvel.copy())
        out["uv"].append(np.asarray(uv))
        out["v_c"].append(np.asarray(v_c))
        pi = c_frame_physics(m, d, gains, pi, qd_ref, tau_max, n)
    return CHistory(**{k: np.asarray(v) for k, v in out.items()})
