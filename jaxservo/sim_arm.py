"""The eye-in-hand arm in MJX under the control of Fig. 5, rolled out with
``lax.scan``: a P-type vision loop at the camera rate around a PI joint-velocity
loop in torque mode at the physics rate.

Each camera frame (every ``round(1 / (camera_rate dt))`` physics steps):

1. the true camera pose from the MJX kinematics projects the target's vertices
   (rounding and noise optional); with ``episode.latency`` the controller
   sees the previous frame's measurement;
2. the controller's model (its intrinsics, face and hand-eye transform, which
   may be wrong) estimates the depths, builds ``L_hat`` under a depth rule and
   computes the camera twist ``v_c`` (:func:`jaxservo.ibvs_controller`);
3. ``v_c`` becomes joint velocities through the damped inverse of the camera
   Jacobian (:func:`jaxservo.arm.joint_velocity`), held until the next frame.

Each physics step: MJX position and velocity stages, the PI law with gravity
compensation from ``qfrc_bias`` (:mod:`jaxservo.joint_control`), then actuation,
acceleration and Euler integration (``mj_step1``, control, ``mj_step2`` in
MuJoCo C terms). Episodes that leave the image, the joint ranges or pass near a
singularity are flagged; nothing stops the batch.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from mujoco import mjx

from jaxservo._checks import check_face_points, check_positive_int, check_shape
from jaxservo.arm import (
    Arm,
    camera_jacobian,
    camera_pose,
    flange_pose,
    joint_velocity,
    kinematics,
    make_data,
    mjx_scope,
)
from jaxservo.camera import Camera, in_view, normalize, pixel_noise, project, quantize
from jaxservo.depth import depth_from_face
from jaxservo.geometry import Rectangle
from jaxservo.ibvs import ControllerState, Gain, estimated_interaction
from jaxservo.joint_control import PIGains, PIState, pi_init, pi_torque
from jaxservo.sim_camera import Target, check_episode, make_controller
from jaxservo.transforms import transform_points

Array = jax.Array


class ArmSettings(NamedTuple):
    """Loop settings (static: they shape the compiled program).

    Attributes:
      camera_rate: vision rate [Hz]; a frame lasts ``round(1 / (rate dt))``
        physics steps (30 Hz at 1 kHz: 33 steps, an effective 30.3 Hz).
      rcond, v_max, w_max, continuity_rate, pinv_method, depth_method: the
        vision law, as in :class:`jaxservo.ServoSettings`.
      w0, damping_max: damped inverse of the camera Jacobian; damping starts
        below manipulability ``w0`` (see :func:`jaxservo.arm.joint_velocity`).
      w_singular: an episode whose manipulability falls below it is flagged.
      settle_px: settling band [px] on the largest vertex pixel error.
      remat: rematerialise each camera frame in reverse-mode differentiation
        (``jax.checkpoint`` of the frame body): memory per episode is the
        carried state per frame plus one frame's physics steps, for about one
        more forward pass of compute. No effect on the forward values.
      controller: the vision law, as :class:`jaxservo.ServoSettings`'s
        (``None``: :func:`jaxservo.ibvs_controller`).
    """

    camera_rate: float = 30.0
    rcond: float = 1e-6
    v_max: float = 0.25
    w_max: float = math.radians(30.0)
    continuity_rate: float | None = None
    pinv_method: str = "svd"
    depth_method: str = "paper"
    w0: float = 2e-3
    damping_max: float = 0.05
    w_singular: float = 5e-4
    settle_px: float = 1.0
    remat: bool = False
    controller: Callable | None = None

    def steps_per_frame(self, dt: float) -> int:
        n = int(round(1.0 / (self.camera_rate * dt)))
        if n < 1:
            raise ValueError(f"camera_rate {self.camera_rate} Hz is above the physics rate {1 / dt} Hz")
        return n


DEFAULT_ARM_SETTINGS = ArmSettings()


class ArmEpisode(NamedTuple):
    """One episode (a pytree; batch it with ``vmap``).

    Attributes:
      q0: (nv,) initial joint angles [rad] (at rest).
      R_w_o, t_w_o: the target's true pose in the world.
      uv_star: (4, 2) desired pixels; z_star: (4,) desired depths [m].
      rule: () int index into :data:`jaxservo.DEPTH_RULES`; gain: the vision gain.
      pi: the inner loop's gains.
      noise_px, rounding, z_const: measurement noise [px], integer pixels, the
        ``constant`` rule's depth [m].
      latency: () bool, the controller acts on the previous frame's image (a
        one-frame vision latency).
      camera_model, face_model, R_f_c_model, t_f_c_model: what the controller
        believes (intrinsics, face, hand-eye); equal to the truth for a perfect model.
    """

    q0: Array
    R_w_o: Array
    t_w_o: Array
    uv_star: Array
    z_star: Array
    rule: Array
    gain: Gain
    pi: PIGains
    noise_px: Array
    rounding: Array
    z_const: Array
    latency: Array
    camera_model: Camera
    face_model: Rectangle
    R_f_c_model: Array
    t_f_c_model: Array


class VisionState(NamedTuple):
    """The vision loop's state: the IBVS controller's, and the measurement held
    for the one-frame latency (pixels (4, 2), true depths (4,))."""

    ctrl: ControllerState
    uv_held: Array
    z_held: Array


class ArmHistory(NamedTuple):
    """Per camera frame (F leading), sampled at the frame's start."""

    t: Array  # (F,) [s]
    uv: Array  # (F, 4, 2) measured pixels
    pixel_error: Array  # (F,) largest vertex distance |uv - uv*| [px]
    v_c: Array  # (F, 6) commanded camera twist (camera frame) [m/s, rad/s]
    v_ee: Array  # (F, 6) flange twist in the robot frame: linear [m/s], angular [rad/s]
    p_ee: Array  # (F, 3) flange position in the robot frame [m]
    q: Array  # (F, nv) [rad]
    qd: Array  # (F, nv) [rad/s]
    tau_peak: Array  # (F, nv) largest |tau| during the frame [N m]
    z_est: Array  # (F, 4) estimated depths used [m]
    z_true: Array  # (F, 4) true depths of the same image [m]
    z_valid: Array  # (F,) the depth solver's valid flag
    visible: Array  # (F,) all four vertices inside the image
    manipulability: Array  # (F,) of the controller's camera Jacobian
    true_pixel_error: Array  # (F,) the same as pixel_error for the exact image (no rounding, no noise)
    uv_exact: Array  # (F, 4, 2) the exact image (no rounding, no noise) [px]
    torque_excess: Array  # (F,) integral over the frame of sum_j ((tau_cmd_j - tau_j) / tau_max_j)^2 [s]


class ArmRollout(NamedTuple):
    history: ArmHistory
    final_pixel_error: Array  # () [px]
    settled: Array  # () the final pixel error is inside the settling band
    settling_time: Array  # () [s] from which the error stays in the band (inf if not settled)
    left_image: Array  # () a vertex left the image in some frame
    joint_limit: Array  # () some joint left its range at some physics step
    singular: Array  # () manipulability fell below ``w_singular``
    saturation: Array  # () fraction of physics steps with a torque-saturated joint


def physics_step(arm: Arm, d: mjx.Data, qd_ref: Array, gains: PIGains, pi: PIState):
    """One physics step under the PI law. Returns ``(d, pi, tau, excess)``: the
    applied torques and the command beyond the torque limits (nv,) [N m].

    MJX stages in MuJoCo's order: position and velocity (``mj_step1``), the
    control from the current ``qfrc_bias``, then actuation, acceleration,
    constraints (only with joint limits enabled) and Euler (``mj_step2``).
    """
    m = arm.mjx
    with mjx_scope():
        d = mjx.fwd_velocity(m, mjx.fwd_position(m, d))
    tau, pi, excess = pi_torque(gains, pi, qd_ref, d.qvel, d.qfrc_bias, arm.tau_max, arm.dt)
    with mjx_scope():
        d = mjx.fwd_acceleration(m, mjx.fwd_actuation(m, d.replace(ctrl=tau)))
        d = mjx.solve(m, d) if arm.constrained else d.replace(qacc=d.qacc_smooth)
        d = mjx.euler(m, d)
    return d, pi, tau, excess


def measure(arm: Arm, p_w: Array, episode: ArmEpisode, R_w_c: Array, t_w_c: Array, key: Array):
    """Image of the target's world points ``p_w`` (4, 3) from the true camera pose.
    Returns ``(uv (4, 2), z_true (4,), visible ())``."""
    p_c = (p_w - t_w_c[None, :]) @ R_w_c
    uv = project(arm.camera, p_c)
    uv = jnp.where(episode.rounding, quantize(uv), uv)
    return pixel_noise(key, uv, episode.noise_px), p_c[:, 2], jnp.all(in_view(arm.camera, p_c))


def exact_image(arm: Arm, p_w: Array, R_w_c: Array, t_w_c: Array) -> Array:
    """The exact image (4, 2) [px] of the world points ``p_w`` (no rounding, no noise)."""
    return project(arm.camera, (p_w - t_w_c[None, :]) @ R_w_c)


def vision_law(episode: ArmEpisode, settings: ArmSettings, uv: Array, z_true: Array):
    """The controller's view of an image: ``(e (8,), L_hat (8, 6), z_est (4,), valid)``
    from its own camera model and face model."""
    cam = episode.camera_model
    est = depth_from_face(cam, uv, episode.face_model, method=settings.depth_method)
    z_est = jnp.where(est.valid, est.z, episode.z_star)
    xy, xy_star = normalize(cam, uv), normalize(cam, episode.uv_star)
    L_hat = estimated_interaction(
        episode.rule,
        xy,
        xy_star,
        z_true=z_true,
        z_est=z_est,
        z_star=episode.z_star,
        z_const=episode.z_const,
    )
    return (xy - xy_star).reshape(-1), L_hat, z_est, est.valid


def vision_init(episode: ArmEpisode, settings: ArmSettings, uv0: Array, z0: Array) -> VisionState:
    """The vision state from the first frame's measurement (so that the
    continuity term starts the twist at zero)."""
    e, L_hat, _, _ = vision_law(episode, settings, uv0, z0)
    return VisionState(make_controller(episode.gain, settings).init(L_hat, e), uv0, z0)


def vision_step(
    episode: ArmEpisode,
    settings: ArmSettings,
    state: VisionState,
    uv: Array,
    z_true: Array,
    J_c: Array,
    frame_dt: float,
):
    """One vision-loop update from this frame's measurement ``uv``, ``z_true`` and the
    controller's camera Jacobian ``J_c`` (6, nv).

    Returns ``(qd_ref (nv,), v_c (6,), z_est (4,), z_valid, manipulability, state)``.
    """
    uv_used = jnp.where(episode.latency, state.uv_held, uv)
    z_used = jnp.where(episode.latency, state.z_held, z_true)
    e, L_hat, z_est, valid = vision_law(episode, settings, uv_used, z_used)
    v_c, ctrl = make_controller(episode.gain, settings).step(L_hat, e, state.ctrl, frame_dt)
    qd_ref, w = joint_velocity(J_c, v_c, w0=settings.w0, damping_max=settings.damping_max)
    return qd_ref, v_c, z_est, valid, w, VisionState(ctrl, uv, z_true)


def settling(pixel_error: Array, band: float, frame_dt: float) -> tuple[Array, Array]:
    """``(settled, settling_time [s])``: the error (F,) ends inside ``band`` and the
    time from which it stays there (``inf`` if it does not end inside)."""
    idx = jnp.arange(1, pixel_error.shape[0] + 1)
    last_out = jnp.max(jnp.where(pixel_error > band, idx, 0))
    settled = pixel_error[-1] <= band
    return settled, jnp.where(settled, last_out * frame_dt, jnp.inf)


def rollout(
    arm: Arm,
    target: Target,
    episode: ArmEpisode,
    key: Array,
    *,
    frames: int,
    settings: ArmSettings = DEFAULT_ARM_SETTINGS,
) -> ArmRollout:
    """Roll out one episode of ``frames`` camera frames from rest at ``episode.q0``.

    ``target`` holds the true vertices (object frame) of the servoed face.

    Raises ``ValueError`` (when traced) for an episode field of the wrong shape
    (``q0`` (nv,), poses (3, 3) and (3,), ``uv_star`` (4, 2), ``z_star`` (4,)),
    a ``frames`` that is not a positive int, or a concrete target whose
    vertices are not a rectangle in label order (:class:`jaxservo.Target`).
    """
    check_positive_int("rollout_arm", "frames", frames)
    check_episode("rollout_arm", episode)
    check_shape("rollout_arm", "episode.q0", episode.q0, (arm.nv,))
    check_face_points("rollout_arm", "target.p_o", target.p_o, target.face)
    n = settings.steps_per_frame(arm.dt)
    frame_dt = n * arm.dt
    p_w = transform_points(episode.R_w_o, episode.t_w_o, target.p_o)
    keys = jax.random.split(key, frames)
    d0 = make_data(arm).replace(qpos=episode.q0)
    d0 = kinematics(arm, d0)
    uv0, z0, _ = measure(arm, p_w, episode, *camera_pose(arm, d0), keys[0])
    vs0 = vision_init(episode, settings, uv0, z0)
    pi0 = pi_init(arm.nv, episode.q0.dtype)

    def physics(qd_ref, carry):
        d, pi, tau_peak, n_sat, excess_sq, out = carry
        d, pi, tau, excess = physics_step(arm, d, qd_ref, episode.pi, pi)
        out = out | jnp.any((d.qpos < arm.q_min) | (d.qpos > arm.q_max))
        excess_sq = excess_sq + jnp.sum((excess / arm.tau_max) ** 2) * arm.dt
        return d, pi, jnp.maximum(tau_peak, jnp.abs(tau)), n_sat + jnp.any(excess != 0), excess_sq, out

    def frame(carry, xs):
        d, pi, vs, flags = carry
        k, i = xs
        d = kinematics(arm, d)
        R_w_c, t_w_c = camera_pose(arm, d)
        uv, z_true, visible = measure(arm, p_w, episode, R_w_c, t_w_c, k)
        uv_exact = exact_image(arm, p_w, R_w_c, t_w_c)
        err_exact = jnp.max(jnp.linalg.norm(uv_exact - episode.uv_star, axis=-1))
        J_c = camera_jacobian(arm, d, episode.R_f_c_model, episode.t_f_c_model)
        qd_ref, v_c, z_est, valid, w, vs = vision_step(episode, settings, vs, uv, z_true, J_c, frame_dt)
        _, t_w_f = flange_pose(arm, d)
        with mjx_scope():
            jacp, jacr = mjx.jac(arm.mjx, d, t_w_f, arm.flange_body)
        v_ee = jnp.concatenate([jacp.T @ d.qvel, jacr.T @ d.qvel])
        q, qd = d.qpos, d.qvel
        zeros = jnp.zeros_like(episode.q0)
        inner = (d, pi, zeros, jnp.zeros((), jnp.int32), jnp.zeros((), zeros.dtype), flags[1])
        step = lambda carry, _: (physics(qd_ref, carry), None)  # qd_ref is held for the frame
        (d, pi, tau_peak, n_sat, excess_sq, out), _ = jax.lax.scan(step, inner, None, length=n)
        err = jnp.max(jnp.linalg.norm(uv - episode.uv_star, axis=-1))
        rec = ArmHistory(
            i * frame_dt,
            uv,
            err,
            v_c,
            v_ee,
            t_w_f,
            q,
            qd,
            tau_peak,
            z_est,
            z_true,
            valid,
            visible,
            w,
            err_exact,
            uv_exact,
            excess_sq,
        )
        flags = (flags[0] | ~visible, out, flags[2] | (w < settings.w_singular), flags[3] + n_sat)
        return (d, pi, vs, flags), rec

    no = jnp.zeros((), bool)
    flags0 = (no, no, no, jnp.zeros((), jnp.int32))
    body = jax.checkpoint(frame, prevent_cse=False) if settings.remat else frame
    (_, _, _, flags), hist = jax.lax.scan(body, (d0, pi0, vs0, flags0), (keys, jnp.arange(frames)))
    settled, t_settle = settling(hist.pixel_error, settings.settle_px, frame_dt)
    return ArmRollout(
        hist,
        hist.pixel_error[-1],
        settled,
        t_settle,
        flags[0],
        flags[1],
        flags[2],
        flags[3] / (frames * n),
    )
