"""A batched free-flying camera: the kinematic IBVS simulator (cf. ViSP's
``vpSimulatorCamera``), rolled out with ``lax.scan``.

The camera pose ``T_w_c`` is integrated with the exact SE(3) exponential of the
commanded camera-frame twist: ``T_w_c <- T_w_c exp(v_c dt)``. Each step projects
the target's four vertices, optionally rounds the pixels and adds noise,
estimates the depths with :func:`jaxservo.depth_from_face`, builds ``L_hat``
under a depth rule and computes the twist.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxservo._checks import check_face_points, check_positive_int, check_shape
from jaxservo.camera import Camera, in_view, normalize, pixel_noise, project, quantize
from jaxservo.depth import depth_from_face
from jaxservo.geometry import Cuboid, Rectangle
from jaxservo.ibvs import Controller, Gain, estimated_interaction, ibvs_controller
from jaxservo.transforms import se3_exp, transform_points

Array = jax.Array


class Target(NamedTuple):
    """The servoed face of a known object: its four vertices in the object frame
    (paper label order) and the rectangle they form (for the depth solver).

    ``p_o`` (4, 3) [m] lists vertices 1-4 in the paper's label order: 1 a
    corner, 2 and 3 its neighbours, 4 opposite 1, so ``P4 = P2 + P3 - P1``
    (docs/conventions.md); ``face`` has ``a = |P2 - P1|``, ``b = |P3 - P1|``.
    Build it with :meth:`of_points`, :meth:`of_rectangle` or :meth:`of_cuboid`,
    which check this (``ValueError`` otherwise, e.g. for vertices in a cyclic
    order round the face, 3 and 4 swapped); the rollouts check it again when the
    target is concrete (not traced). The plain constructor checks nothing (it
    is also the pytree's, called with traced leaves).
    """

    p_o: Array  # (4, 3) [m]
    face: Rectangle

    @staticmethod
    def of_points(p_o: Array, face: Rectangle | None = None) -> Target:
        """A target from its four object-frame vertices ``p_o`` (4, 3) [m] in the
        paper's label order, and the rectangle they form (default: the one of
        sides ``|P2 - P1|``, ``|P3 - P1|``). Raises ``ValueError`` if ``p_o`` is
        not a rectangle in that order, or does not match ``face``
        (concrete values only; traced ones are not inspected)."""
        check_face_points("Target.of_points", "p_o", p_o, face)
        if face is None:
            p = jnp.asarray(p_o)
            face = Rectangle(jnp.linalg.norm(p[1] - p[0]), jnp.linalg.norm(p[2] - p[0]))
        return Target(p_o, face)

    @staticmethod
    def of_rectangle(face: Rectangle) -> Target:
        """A planar target: the rectangle itself, centred in its object frame."""
        p_o = face.vertices()
        check_face_points("Target.of_rectangle", "face.vertices()", p_o, face)
        return Target(p_o, face)

    @staticmethod
    def of_cuboid(cuboid: Cuboid, face: int) -> Target:
        """Face ``face`` (an int in [0, 6)) of a cuboid (vertices from
        :meth:`Cuboid.face_vertices`)."""
        if isinstance(face, bool) or not isinstance(face, int | np.integer) or not 0 <= face < 6:
            raise ValueError(f"Target.of_cuboid: face must be an int in [0, 6), got {face!r}")
        p_o, rect = cuboid.face_vertices(face), cuboid.face(face)
        check_face_points("Target.of_cuboid", "cuboid.face_vertices(face)", p_o, rect)
        return Target(p_o, rect)


class Episode(NamedTuple):
    """One episode (a pytree; batch it with ``vmap``).

    Attributes:
      R_w_c, t_w_c: initial camera pose in the world (3, 3), (3,) [m].
      R_w_o, t_w_o: target pose in the world.
      uv_star: (4, 2) desired pixels of the vertices.
      z_star: (4,) desired depths [m].
      rule: () int, index into :data:`jaxservo.ibvs.DEPTH_RULES`.
      gain: the vision gain.
      noise_px: () Gaussian pixel noise [px].
      rounding: () bool, round pixels to integers.
      z_const: () depth of the ``constant`` rule [m].
      latency: () bool or None: the controller acts on the previous step's image.
      camera_model, face_model: the controller's intrinsics and face (None: the
        true ones), for model-error studies.
      R_c_m, t_c_m: None, or the controller's error in the hand-eye transform,
        as the pose of the frame it believes is the camera's in the true camera
        frame: the commanded twist is applied through it,
        ``v_true = Ad(R_c_m, t_c_m) v`` (a free-flying camera carried by an end
        effector whose hand-eye calibration is off by this transform).
    """

    R_w_c: Array
    t_w_c: Array
    R_w_o: Array
    t_w_o: Array
    uv_star: Array
    z_star: Array
    rule: Array
    gain: Gain
    noise_px: Array
    rounding: Array
    z_const: Array
    latency: Array | None = None
    camera_model: Camera | None = None
    face_model: Rectangle | None = None
    R_c_m: Array | None = None
    t_c_m: Array | None = None


class History(NamedTuple):
    """Per-step records (T leading), masked after convergence (``active``)."""

    uv: Array  # (T, 4, 2) measured pixels
    error: Array  # (T,) squared feature error |e|^2 (normalized coordinates)
    v: Array  # (T, 6) commanded twist (camera frame)
    z_est: Array  # (T, 4) depth estimates [m]
    z_true: Array  # (T, 4) true depths of the image the controller used [m]
    z_valid: Array  # (T,) the depth solver's valid flag
    R_w_c: Array  # (T, 3, 3)
    t_w_c: Array  # (T, 3)
    active: Array  # (T,) bool, before convergence
    visible: Array  # (T,) bool, all four vertices inside the image


class ServoSettings(NamedTuple):
    """Loop settings of :func:`rollout` (static: they shape the compiled program).

    Attributes:
      dt: time step [s].
      threshold: stop when the squared feature error ``sum(e^2)`` falls below it.
      rcond: relative singular-value threshold of the pseudo-inverse.
      v_max, w_max: twist saturation [m/s], [rad/s] (uniform scaling).
      continuity_rate: ``mu`` of the continuity term, or None.
      pinv_method: ``"svd"`` (ViSP's thresholded SVD) or ``"normal"`` (normal
        equations, ~4x cheaper; see :func:`jaxservo.ibvs.pinv_apply`).
      depth_method: :func:`jaxservo.depth_from_face` method for the estimated
        depths: ``"paper"`` (the paper's two triplets, ~10x cheaper) or
        ``"refine"`` (least squares over the six distances, more accurate).
      remat: rematerialise each step in reverse-mode differentiation
        (``jax.checkpoint`` of the step): memory per episode is the carried
        state per step, for about one more forward pass. No effect on the values.
      controller: ``None`` (:func:`jaxservo.ibvs_controller` with the settings
        above), or a function ``(gain, settings) -> Controller`` building another
        control law from the episode's gain (see ``docs/extending.md``). It must
        be hashable (a module-level function): it shapes the compiled program.
    """

    dt: float = 0.01
    threshold: float = 1e-10
    rcond: float = 1e-6
    v_max: float = 1.0
    w_max: float = float(jnp.pi / 2)
    continuity_rate: float | None = None
    pinv_method: str = "svd"
    depth_method: str = "paper"
    remat: bool = False
    controller: Callable | None = None


DEFAULT_SETTINGS = ServoSettings()


def make_controller(gain: Gain, settings) -> Controller:
    """The control law of ``settings`` (:class:`ServoSettings` or
    :class:`jaxservo.ArmSettings`) for ``gain``: ``settings.controller(gain,
    settings)``, or by default :func:`jaxservo.ibvs_controller` with the
    settings' ``rcond``, ``continuity_rate``, ``v_max``, ``w_max`` and ``pinv_method``."""
    if settings.controller is not None:
        return settings.controller(gain, settings)
    return ibvs_controller(
        gain,
        rcond=settings.rcond,
        continuity_rate=settings.continuity_rate,
        v_max=settings.v_max,
        w_max=settings.w_max,
        pinv_method=settings.pinv_method,
    )


#: ViSP-compatible settings, for comparing with ``vpSimulatorCamera`` + ``vpServo``
#: (EYEINHAND_CAMERA, PSEUDO_INVERSE) iteration for iteration:
#: - integration: ``wMc = wMc * vpExponentialMap::direct(v, dt)``, the exact SE(3)
#:   exponential of the camera-frame twist, as :func:`rollout` does;
#: - sampling time 40 ms (``vpRobotSimulator``'s default);
#: - saturation: ``vpRobot::saturateVelocities``, uniform scaling so that no
#:   component exceeds 1 m/s or 90 deg/s (the limits ViSP's camera-simulator
#:   examples set);
#: - pseudo-inverse: ``vpMatrix::pseudoInverse`` drops singular values below 1e-6
#:   times the largest;
#: - stopping rule: the loop ends once ``task.getError().sumSquare()`` is below a
#:   threshold (here 1e-10; set it to the one of the ViSP program compared with).
#: jaxservo measures the features before the motion of each step, as a ViSP loop
#: does (``getPosition``, project, ``computeControlLaw``, ``setVelocity``).
VISP = ServoSettings(dt=0.04, threshold=1e-10, rcond=1e-6, v_max=1.0, w_max=float(jnp.pi / 2))


def check_episode(where: str, episode) -> None:
    """Trace-time shape checks of an :class:`Episode` (or
    :class:`jaxservo.ArmEpisode`): poses (3, 3) and (3,), ``uv_star`` (4, 2),
    ``z_star`` (4,), ``rule`` (); the optional fields where given."""
    for name in ("R_w_c", "R_w_o", "R_c_m", "R_f_c_model"):
        check_shape(where, f"episode.{name}", getattr(episode, name, None), (3, 3))
    for name in ("t_w_c", "t_w_o", "t_c_m", "t_f_c_model"):
        check_shape(where, f"episode.{name}", getattr(episode, name, None), (3,))
    check_shape(where, "episode.uv_star", episode.uv_star, (4, 2))
    check_shape(where, "episode.z_star", episode.z_star, (4,))
    check_shape(where, "episode.rule", episode.rule, ())


class Rollout(NamedTuple):
    history: History
    converged: Array  # () bool
    converged_step: Array  # () int32, first step with |e|^2 < threshold (steps if never)


def rollout(
    camera: Camera,
    target: Target | Rectangle,
    episode: Episode,
    key: Array,
    *,
    steps: int,
    settings: ServoSettings = DEFAULT_SETTINGS,
) -> Rollout:
    """Roll out one IBVS episode of ``steps`` steps of ``settings.dt`` seconds.

    ``target`` is a :class:`Target` (e.g. a cuboid's face) or a :class:`Rectangle`
    centred in its object frame; ``episode.R_w_o, t_w_o`` place its object frame.

    Stops (freezes the pose, zeroes the twist) from the first step whose squared
    feature error is below ``settings.threshold``. Where the depth solver is not
    valid, the desired depths are used.

    Raises ``ValueError`` (when traced) for an episode field of the wrong shape
    (:func:`check_episode`), a ``steps`` that is not a positive int, or a
    concrete target whose vertices are not a rectangle in label order
    (:class:`Target`).
    """
    check_positive_int("rollout_camera", "steps", steps)
    check_episode("rollout_camera", episode)
    dt, threshold = settings.dt, settings.threshold
    ctrl = make_controller(episode.gain, settings)
    if isinstance(target, Rectangle):
        target = Target.of_rectangle(target)
    check_face_points("rollout_camera", "target.p_o", target.p_o, target.face)
    p_o, face = target.p_o, target.face
    cam_m = camera if episode.camera_model is None else episode.camera_model
    face_m = face if episode.face_model is None else episode.face_model
    xy_star = normalize(cam_m, episode.uv_star)
    p_w = transform_points(episode.R_w_o, episode.t_w_o, p_o)  # the target does not move

    def image(R_w_c, t_w_c, k):
        p_c = (p_w - t_w_c[None, :]) @ R_w_c  # R_c_w = R_w_c^T
        uv = project(camera, p_c)
        uv = jnp.where(episode.rounding, quantize(uv), uv)
        uv = pixel_noise(k, uv, episode.noise_px)
        return uv, p_c[:, 2], jnp.all(in_view(camera, p_c))

    def law(uv, z_true):
        est = depth_from_face(cam_m, uv, face_m, method=settings.depth_method)
        z_est = jnp.where(est.valid, est.z, episode.z_star)
        xy = normalize(cam_m, uv)
        e = (xy - xy_star).reshape(-1)
        L_hat = estimated_interaction(
            episode.rule,
            xy,
            xy_star,
            z_true=z_true,
            z_est=z_est,
            z_star=episode.z_star,
            z_const=episode.z_const,
        )
        return e, L_hat, z_est, est.valid

    def applied(v):
        if episode.R_c_m is None:
            return v
        R, t = episode.R_c_m, episode.t_c_m
        w = R @ v[3:]
        return jnp.concatenate([R @ v[:3] + jnp.cross(t, w), w])

    keys = jax.random.split(key, steps)
    # The controller starts from the first step's own measurement (same noise key),
    # so that with the continuity term the first twist is exactly zero.
    uv0, z0, _ = image(episode.R_w_c, episode.t_w_c, keys[0])
    e0, L0, *_ = law(uv0, z0)
    state0 = ctrl.init(L0, e0)
    latency = jnp.zeros((), bool) if episode.latency is None else episode.latency

    def body(carry, k):
        R_w_c, t_w_c, state, done, uv_prev, z_prev = carry
        uv, z_true, visible = image(R_w_c, t_w_c, k)
        uv_used = jnp.where(latency, uv_prev, uv)
        z_used = jnp.where(latency, z_prev, z_true)
        e_now = (normalize(cam_m, uv) - xy_star).reshape(-1)
        e, L_hat, z_est, z_valid = law(uv_used, z_used)
        err = jnp.sum(e_now * e_now)
        done = done | (err < threshold)
        v, state = ctrl.step(L_hat, e, state, dt)
        v = jnp.where(done, jnp.zeros_like(v), v)
        dR, dt_ = se3_exp(applied(v) * dt)
        R_new, t_new = R_w_c @ dR, t_w_c + R_w_c @ dt_
        rec = History(uv, err, v, z_est, z_used, z_valid, R_w_c, t_w_c, ~done, visible)
        return (R_new, t_new, state, done, uv, z_true), rec

    init = (episode.R_w_c, episode.t_w_c, state0, jnp.zeros((), bool), uv0, z0)
    step = jax.checkpoint(body, prevent_cse=False) if settings.remat else body
    (_, _, _, done, _, _), hist = jax.lax.scan(step, init, keys)
    first = jnp.where(done, jnp.sum(hist.active.astype(jnp.int32)), steps)
    return Rollout(hist, done, first)
