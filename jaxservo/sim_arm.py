"""The eye-in-hand arm in MJX under the control of Fig. 5, rolled out with
``lax.scan``: a P-type vision loop at the camera rate around a PI joint-velocity
loop in torque mode at the physics rate.

Each camera frame (every ``round(1 / (settings.vision.rate dt))`` physics steps):

1. the true camera pose from the MJX kinematics projects the target's vertices
   (rounding and noise optional); with ``episode.latency`` the controller
   sees the previous frame's measurement;
2. the vision law shared with the free camera (:mod:`jaxservo.vision_law`)
   under the controller's model (its intrinsics and face, which may be wrong)
   estimates the depths, builds ``L_hat`` and computes the camera twist ``v_c``;
3. ``v_c`` becomes joint velocities through the damped inverse of the camera
   Jacobian (:func:`jaxservo.arm.joint_velocity`), held until the next frame.

Each physics step: MJX position and velocity stages, the PI law with gravity
compensation from ``qfrc_bias`` (:mod:`jaxservo.joint_control`), then actuation,
acceleration and Euler integration (``mj_step1``, control, ``mj_step2`` in
MuJoCo C terms). Episodes that leave the image, the joint ranges or pass near a
singularity are flagged; nothing stops the batch.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from mujoco import mjx

from jaxservo._checks import check_face_points, check_positive_int, check_shape
from jaxservo._scan import tie
from jaxservo.arm import (
    Arm,
    camera_jacobian,
    camera_pose,
    flange_pose,
    joint_velocity,
    make_data,
    mjx_scope,
)
from jaxservo.geometry import Target
from jaxservo.joint_control import PIGains, PIState, pi_init, pi_torque
from jaxservo.transforms import Pose
from jaxservo.vision_law import (
    LawOutput,
    Measurement,
    VisionSettings,
    VisionState,
    check_episode,
    episode_base,
    episode_fields,
    frame_record,
    history_base,
    history_doc,
    measure,
    settling,
    vision_start,
    vision_step,
)

Array = jax.Array


class ArmSettings(NamedTuple):
    """Loop settings (static: they shape the compiled program).

    Attributes:
      vision: the vision law (:class:`jaxservo.VisionSettings`: camera rate,
        saturation, pseudo-inverse, depth method, settling band and dwell, controller);
        a frame lasts ``round(1 / (vision.rate dt))`` physics steps (30 Hz at
        1 kHz: 33 steps, an effective 30.3 Hz).
      w0, damping_max: damped inverse of the camera Jacobian; damping starts
        below manipulability ``w0`` (see :func:`jaxservo.arm.joint_velocity`).
      w_singular: an episode whose manipulability falls below it is flagged.
      remat: rematerialise each camera frame in reverse-mode differentiation
        (``jax.checkpoint`` of the frame body): memory per episode is the
        carried state per frame plus one frame's physics steps, for about one
        more forward pass of compute. No effect on the forward values.
    """

    vision: VisionSettings = VisionSettings()
    w0: float = 2e-3
    damping_max: float = 0.05
    w_singular: float = 5e-4
    remat: bool = False

    def steps_per_frame(self, dt: float) -> int:
        """Physics steps of ``dt`` [s] per camera frame."""
        n = int(round(1.0 / (self.vision.rate * dt)))
        if n < 1:
            raise ValueError(f"camera rate {self.vision.rate} Hz is above the physics rate {1 / dt} Hz")
        return n


DEFAULT_ARM_SETTINGS = ArmSettings()


_ArmEpisodeFields = episode_base(
    "ArmEpisode",
    (
        "q0",
        "R_w_o",
        "t_w_o",
        "uv_star",
        "z_star",
        "gain",
        "pi",
        "camera_model",
        "face_model",
        "R_f_c_model",
        "t_f_c_model",
    ),
)


class ArmEpisode(_ArmEpisodeFields):
    """One episode of the arm (a pytree; batch it with ``vmap``). Build it by
    keyword; the vision-law fields mean the same as in :class:`jaxservo.Episode`.

    Attributes:
      q0: (nv,) initial joint angles [rad] (at rest).
      R_w_o, t_w_o: the target's true pose in the world.
      uv_star: (4, 2) desired pixels; z_star: (4,) desired depths [m].
      gain: the vision gain; pi: the inner loop's gains.
      camera_model, face_model, R_f_c_model, t_f_c_model: what the controller
        believes (intrinsics, face, hand-eye); equal to the truth for a perfect model.
      interaction, depth_source: the form of ``L_hat`` and its depths, by name
        (stored as indices).
      mu: the continuity term's rate [1/s] (None: none).
      noise_px, rounding, z_const: measurement noise [px], integer pixels, the
        ``constant`` depth source's depth [m] (None: the mean of ``z_star``).
      latency: () bool, the controller acts on the previous frame's image (a
        one-frame vision latency).

    ``rule=`` (deprecated) works as in :class:`jaxservo.Episode`.
    """

    __slots__ = ()

    def __new__(cls, *args, **kw):
        return super().__new__(cls, **episode_fields(cls._fields, args, kw))


_HISTORY_OWN = {
    "v_ee": "(F, 6) flange twist in the robot frame: linear [m/s], angular [rad/s]",
    "p_ee": "(F, 3) flange position in the robot frame [m]",
    "q": "(F, nv) joint angles [rad]",
    "qd": "(F, nv) joint velocities [rad/s]",
    "tau_peak": "(F, nv) largest |tau| during the frame [N m]",
    "manipulability": "(F,) of the controller's camera Jacobian",
    "torque_excess": "(F,) integral over the frame of sum_j ((tau_cmd_j - tau_j) / tau_max_j)^2 [s]",
}


class ArmHistory(history_base("ArmHistory", _HISTORY_OWN)):
    __slots__ = ()
    __doc__ = history_doc(
        "Per camera frame of the arm (F leading), sampled at the frame's start; the"
        " shared fields mean the same as in :class:`jaxservo.History`.",
        _HISTORY_OWN,
    )


class ArmRollout(NamedTuple):
    """An arm rollout; ``final_pixel_error``, ``settled`` and ``settling_time``
    mean the same as in :class:`jaxservo.Rollout`."""

    history: ArmHistory
    final_pixel_error: Array  # () [px]
    settled: Array  # () the pixel error stayed in the band (vision.settle_px) for vision.settle_dwell_s up to the end
    in_band_at_end: Array  # () the final pixel error is inside the band (for the dwell or not)
    settling_time: Array  # () [s] from which the error stays in the band (inf if not settled)
    left_image: Array  # () a vertex left the image in some frame
    joint_limit: Array  # () some joint left its range at some physics step
    singular: Array  # () manipulability fell below ``w_singular``
    saturation: Array  # () fraction of physics steps with a torque-saturated joint


def position_velocity(arm: Arm, d: mjx.Data) -> mjx.Data:
    """MJX's position and velocity stages at ``d.qpos``, ``d.qvel`` (``mj_step1``):
    site poses, the camera Jacobian's quantities and ``qfrc_bias``."""
    m = arm.mjx
    with mjx_scope():
        return mjx.fwd_velocity(m, mjx.fwd_position(m, d))


def control_step(arm: Arm, d: mjx.Data, qd_ref: Array, gains: PIGains, pi: PIState):
    """The rest of a physics step after :func:`position_velocity`: the PI law's
    torques from the current ``qfrc_bias``, then actuation, acceleration,
    constraints (only with joint limits enabled) and Euler (``mj_step2``).
    Returns ``(d, pi, tau, excess)``: the applied torques and the command beyond
    the torque limits (nv,) [N m]."""
    m = arm.mjx
    tau, pi, excess = pi_torque(gains, pi, qd_ref, d.qvel, d.qfrc_bias, arm.tau_max, arm.dt)
    with mjx_scope():
        d = mjx.fwd_acceleration(m, mjx.fwd_actuation(m, d.replace(ctrl=tau)))
        d = mjx.solve(m, d) if arm.constrained else d.replace(qacc=d.qacc_smooth)
        d = mjx.euler(m, d)
    return d, pi, tau, excess


def physics_step(arm: Arm, d: mjx.Data, qd_ref: Array, gains: PIGains, pi: PIState):
    """One physics step under the PI law: :func:`position_velocity` then
    :func:`control_step` (MuJoCo's order: ``mj_step1``, the control, ``mj_step2``).
    Returns ``(d, pi, tau, excess)``."""
    return control_step(arm, position_velocity(arm, d), qd_ref, gains, pi)


def arm_measure(arm: Arm, p_w: Array, episode: ArmEpisode, d: mjx.Data, key: Array) -> Measurement:
    """The image of the target's world points ``p_w`` (4, 3) from the true camera
    pose of the kinematics in ``d`` (:func:`jaxservo.vision_law.measure`)."""
    return measure(arm.camera, p_w, Pose(*camera_pose(arm, d)), episode, key)


def arm_vision_step(
    episode: ArmEpisode,
    settings: ArmSettings,
    state: VisionState,
    uv: Array,
    z_true: Array,
    J_c: Array,
    frame_dt: float,
) -> tuple[Array, Array, LawOutput, VisionState]:
    """One vision-loop update on the arm: the shared law
    (:func:`jaxservo.vision_law.vision_step`) on this frame's image ``uv`` (n, 2)
    and its true depths ``z_true`` (n,) (n = 4 for a face, more for a board),
    then the joint-velocity reference through the damped inverse of the
    controller's camera Jacobian ``J_c`` (6, nv) (from its hand-eye model).

    Returns ``(qd_ref (nv,), manipulability, law output, state)``.
    """
    out, state = vision_step(episode, settings.vision, state, uv, z_true, frame_dt)
    qd_ref, w = joint_velocity(J_c, out.v_c, w0=settings.w0, damping_max=settings.damping_max)
    return qd_ref, w, out, state


class _Physics(NamedTuple):
    """The physics steps' carry within one frame."""

    d: mjx.Data
    pi: PIState
    tau_peak: Array  # (nv,) [N m]
    n_saturated: Array  # () int32
    excess_sq: Array  # () [s]
    out_of_range: Array  # () bool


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
    p_w = Pose(episode.R_w_o, episode.t_w_o) @ target.p_o
    keys = jax.random.split(key, frames)
    keys = jnp.concatenate([keys, keys[-1:]])  # the extra last pass's (unused) key
    # One copy of MJX's position and velocity stages in the program (the
    # rollout's HLO is mostly MJX's kinematics): pass j = 0..frames runs the
    # physics steps that end at frame j, then frame j's law on the fresh
    # kinematics. Each physics step is control_step then position_velocity
    # (MuJoCo's order, the loop boundary moved); pass 0's steps discard the
    # control step (a select on the unbatched pass index; its values and
    # derivatives at make_data's state are finite, tests/test_arm.py), so they
    # compute the initial kinematics at q0. The last pass's law is not recorded.
    d0 = make_data(arm).replace(qpos=episode.q0)
    n_pts = p_w.shape[0]
    vs0 = vision_start(
        episode, settings.vision, jnp.zeros((n_pts, 2), p_w.dtype), jnp.zeros((n_pts,), p_w.dtype)
    )
    pi0 = pi_init(arm.nv, episode.q0.dtype)
    zeros = jnp.zeros_like(episode.q0)

    def physics(qd_ref, first, c: _Physics) -> _Physics:
        hold = lambda c: (c.d, c.pi, zeros, zeros)
        advance = lambda c: control_step(arm, c.d, qd_ref, episode.pi, c.pi)
        if arm.constrained:  # the constraint solver: a branch (its values at make_data are not checked)
            d, pi, tau, excess = jax.lax.cond(first, hold, advance, c)
        else:  # a select: a branch copied the carry every step (8-24 % slower at batch 1024)
            d, pi, tau, excess = jax.tree.map(lambda a, h: jnp.where(first, h, a), advance(c), hold(c))
        d = position_velocity(arm, d)
        outside = jnp.any((d.qpos < arm.q_min) | (d.qpos > arm.q_max)) & ~first
        return _Physics(
            d=d,
            pi=pi,
            tau_peak=jnp.maximum(c.tau_peak, jnp.abs(tau)),
            n_saturated=c.n_saturated + jnp.any(excess != 0),
            excess_sq=c.excess_sq + jnp.sum((excess / arm.tau_max) ** 2) * arm.dt,
            out_of_range=c.out_of_range | outside,
        )

    def frame(carry, xs):
        d, pi, vs, flags, qd_ref = carry
        k, i = xs
        first, last = i == 0, i == frames
        inner = _Physics(d, pi, zeros, jnp.zeros((), jnp.int32), jnp.zeros((), zeros.dtype), flags[1])
        inner = tie(inner, d.qpos)  # batched from the start under vmap (jaxservo._scan)
        step = lambda c, _: (physics(qd_ref, first, c), None)  # qd_ref is held for the frame
        c, _ = jax.lax.scan(step, inner, None, length=n)
        d = c.d
        m = arm_measure(arm, p_w, episode, d, k)
        # The first frame's image is also the held one (the one-frame latency).
        held = jax.tree.map(lambda a, b: jnp.where(first, a, b), (m.uv, m.z_true), (vs.uv_held, vs.z_held))
        vs = vs._replace(uv_held=held[0], z_held=held[1])
        J_c = camera_jacobian(arm, d, episode.R_f_c_model, episode.t_f_c_model)
        qd_ref, w, out, vs = arm_vision_step(episode, settings, vs, m.uv, m.z_true, J_c, frame_dt)
        _, t_w_f = flange_pose(arm, d)
        with mjx_scope():
            jacp, jacr = mjx.jac(arm.mjx, d, t_w_f, arm.flange_body)
        v_ee = jnp.concatenate([jacp.T @ d.qvel, jacr.T @ d.qvel])
        rec = dict(
            **frame_record(i * frame_dt, m, out, episode.uv_star),
            v_ee=v_ee,
            p_ee=t_w_f,
            q=d.qpos,
            qd=d.qvel,
            manipulability=w,
        )
        flags = (
            flags[0] | (~m.visible & ~last),
            c.out_of_range,
            flags[2] | ((w < settings.w_singular) & ~last),
            flags[3] + c.n_saturated,
        )
        # The physics statistics are those of the steps before this frame.
        return (d, c.pi, vs, flags, qd_ref), (rec, (c.tau_peak, c.excess_sq))

    no = jnp.zeros((), bool)
    flags0 = (no, no, no, jnp.zeros((), jnp.int32))
    body = jax.checkpoint(frame, prevent_cse=False) if settings.remat else frame
    # Batched from the start under vmap (jaxservo._scan; vs0 is already).
    d0, pi0, flags0, qd0 = tie((d0, pi0, flags0, zeros), episode, key)
    carry0 = (d0, pi0, vs0, flags0, qd0)
    (_, _, _, flags, _), (law, phys) = jax.lax.scan(body, carry0, (keys, jnp.arange(frames + 1)))
    law = {name: x[:-1] for name, x in law.items()}
    hist = ArmHistory(**law, tau_peak=phys[0][1:], torque_excess=phys[1][1:])
    st = settling(hist.pixel_error, settings.vision.settle_px, frame_dt, settings.vision.settle_dwell_s)
    return ArmRollout(
        history=hist,
        final_pixel_error=hist.pixel_error[-1],
        settled=st.settled,
        in_band_at_end=st.in_band_at_end,
        settling_time=st.time,
        left_image=flags[0],
        joint_limit=flags[1],
        singular=flags[2],
        saturation=flags[3] / (frames * n),
    )
