"""A batched free-flying camera: the kinematic IBVS simulator (cf. ViSP's
``vpSimulatorCamera``), rolled out with ``lax.scan``.

The camera pose ``T_w_c`` is integrated with the exact SE(3) exponential of the
commanded camera-frame twist: ``T_w_c <- T_w_c exp(v_c dt)``. Each step projects
the target's four vertices, optionally rounds the pixels and adds noise,
estimates the depths with :func:`jaxservo.depth_from_face`, builds ``L_hat``
under a depth rule and computes the twist.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxservo.camera import Camera, normalize, project, quantize
from jaxservo.depth import depth_from_face
from jaxservo.geometry import Cuboid, Rectangle
from jaxservo.ibvs import Gain, estimated_interaction, ibvs_controller
from jaxservo.transforms import se3_exp, transform_points

Array = jax.Array


class Target(NamedTuple):
    """The servoed face of a known object: its four vertices in the object frame
    (paper label order) and the rectangle they form (for the depth solver)."""

    p_o: Array  # (4, 3) [m]
    face: Rectangle

    @staticmethod
    def of_rectangle(face: Rectangle) -> Target:
        """A planar target: the rectangle itself, centred in its object frame."""
        return Target(face.vertices(), face)

    @staticmethod
    def of_cuboid(cuboid: Cuboid, face: int) -> Target:
        """Face ``face`` of a cuboid (vertices from :meth:`Cuboid.face_vertices`)."""
        return Target(cuboid.face_vertices(face), cuboid.face(face))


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


class History(NamedTuple):
    """Per-step records (T leading), masked after convergence (``active``)."""

    uv: Array  # (T, 4, 2) measured pixels
    error: Array  # (T,) squared feature error |e|^2 (normalized coordinates)
    v: Array  # (T, 6) commanded twist (camera frame)
    z_est: Array  # (T, 4) depth estimates [m]
    z_true: Array  # (T, 4) true depths [m]
    z_valid: Array  # (T,) the depth solver's valid flag
    R_w_c: Array  # (T, 3, 3)
    t_w_c: Array  # (T, 3)
    active: Array  # (T,) bool, before convergence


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
    """

    dt: float = 0.01
    threshold: float = 1e-10
    rcond: float = 1e-6
    v_max: float = 1.0
    w_max: float = float(jnp.pi / 2)
    continuity_rate: float | None = None
    pinv_method: str = "svd"
    depth_method: str = "paper"


DEFAULT_SETTINGS = ServoSettings()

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
    """
    dt, threshold = settings.dt, settings.threshold
    ctrl = ibvs_controller(
        episode.gain,
        rcond=settings.rcond,
        continuity_rate=settings.continuity_rate,
        v_max=settings.v_max,
        w_max=settings.w_max,
        pinv_method=settings.pinv_method,
    )
    if isinstance(target, Rectangle):
        target = Target.of_rectangle(target)
    p_o, face = target.p_o, target.face
    xy_star = normalize(camera, episode.uv_star)
    p_w = transform_points(episode.R_w_o, episode.t_w_o, p_o)  # the target does not move

    def measure(R_w_c, t_w_c, k):
        p_c = (p_w - t_w_c[None, :]) @ R_w_c  # R_c_w = R_w_c^T
        uv = project(camera, p_c)
        uv = jnp.where(episode.rounding, quantize(uv), uv)
        uv = uv + episode.noise_px * jax.random.normal(k, uv.shape, uv.dtype)
        est = depth_from_face(camera, uv, face, method=settings.depth_method)
        z_est = jnp.where(est.valid, est.z, episode.z_star)
        xy = normalize(camera, uv)
        e = (xy - xy_star).reshape(-1)
        L_hat = estimated_interaction(
            episode.rule,
            xy,
            xy_star,
            z_true=p_c[:, 2],
            z_est=z_est,
            z_star=episode.z_star,
            z_const=episode.z_const,
        )
        return uv, e, L_hat, z_est, p_c[:, 2], est.valid

    keys = jax.random.split(key, steps)
    # The controller starts from the first step's own measurement (same noise key),
    # so that with the continuity term the first twist is exactly zero.
    _, e0, L0, *_ = measure(episode.R_w_c, episode.t_w_c, keys[0])
    state0 = ctrl.init(L0, e0)

    def body(carry, k):
        R_w_c, t_w_c, state, done = carry
        uv, e, L_hat, z_est, z_true, z_valid = measure(R_w_c, t_w_c, k)
        err = jnp.sum(e * e)
        done = done | (err < threshold)
        v, state = ctrl.step(L_hat, e, state, dt)
        v = jnp.where(done, jnp.zeros_like(v), v)
        dR, dt_ = se3_exp(v * dt)
        R_new, t_new = R_w_c @ dR, t_w_c + R_w_c @ dt_
        rec = History(uv, err, v, z_est, z_true, z_valid, R_w_c, t_w_c, ~done)
        return (R_new, t_new, state, done), rec

    init = (episode.R_w_c, episode.t_w_c, state0, jnp.zeros((), bool))
    (_, _, _, done), hist = jax.lax.scan(body, init, keys)
    first = jnp.where(done, jnp.sum(hist.active.astype(jnp.int32)), steps)
    return Rollout(hist, done, first)
