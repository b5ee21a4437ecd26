"""A batched free-flying camera: the kinematic IBVS simulator (cf. ViSP's
``vpSimulatorCamera``), rolled out with ``lax.scan``.

The camera pose ``T_w_c`` is integrated with the exact SE(3) exponential of the
commanded camera-frame twist: ``T_w_c <- T_w_c exp(v_c dt)``. Each step runs
the vision law shared with the arm (:mod:`jaxservo.vision_law`): measure the
target's vertices (rounding and noise optional), estimate the depths, build
``L_hat`` and compute the twist.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxservo import vision_law as vl
from jaxservo._checks import check_face_points, check_positive_int
from jaxservo._scan import tie
from jaxservo.camera import Camera, project
from jaxservo.geometry import Rectangle, Target
from jaxservo.ibvs import Gain, constant_gain
from jaxservo.transforms import Pose
from jaxservo.vision_law import UNIT_CAMERA, VisionSettings

Array = jax.Array


_EpisodeFields = vl.episode_base(
    "Episode",
    ("R_w_c", "t_w_c", "R_w_o", "t_w_o", "uv_star", "z_star", "gain"),
    ("camera_model", "face_model", "R_c_m", "t_c_m"),
)


class Episode(_EpisodeFields):
    """One episode of the free camera (a pytree; batch it with ``vmap``). Build it
    by keyword; ``interaction`` and ``depth_source`` are given by name and stored
    as indices (so a batch can mix them).

    Attributes:
      R_w_c, t_w_c: initial camera pose in the world (3, 3), (3,) [m].
      R_w_o, t_w_o: target pose in the world.
      uv_star: (4, 2) desired pixels of the vertices; z_star: (4,) desired depths [m].
      gain: the vision gain (:class:`jaxservo.Gain`).
      interaction: the form of ``L_hat`` (:data:`jaxservo.INTERACTION_FORMS`,
        default ``current``).
      depth_source: the depths in ``L_hat`` (:data:`jaxservo.DEPTH_SOURCES`,
        default ``true``: with ``current``, ViSP's CURRENT).
      mu: the continuity term's rate [1/s] (None: no continuity term).
      noise_px: Gaussian pixel noise [px] (default 0); rounding: round pixels to
        integers (default False).
      z_const: the ``constant`` depth source's depth [m] (None: the mean of ``z_star``).
      latency: bool or None: the controller acts on the previous step's image.
      camera_model, face_model: the controller's intrinsics and face (None: the
        true ones), for model-error studies.
      R_c_m, t_c_m: None, or the controller's error in the hand-eye transform,
        as the pose of the frame it believes is the camera's in the true camera
        frame: the commanded twist is applied through it,
        ``v_true = Ad(R_c_m, t_c_m) v`` (a free-flying camera carried by an end
        effector whose hand-eye calibration is off by this transform).

    ``rule=`` (a legacy rule name, :data:`jaxservo.ibvs.LEGACY_RULES`) still
    works for one release and sets the pair (``DeprecationWarning``).
    """

    __slots__ = ()

    def __new__(cls, *args, **kw):
        return super().__new__(cls, **vl.episode_fields(cls._fields, args, kw))


_HISTORY_OWN = {
    "R_w_c": "(T, 3, 3) camera pose at the measurement",
    "t_w_c": "(T, 3) [m]",
    "active": "(T,) bool, before convergence (the threshold stop)",
}


class History(vl.history_base("History", _HISTORY_OWN)):
    __slots__ = ()
    __doc__ = vl.history_doc(
        "Per-step records of the free camera (T = F steps leading), masked after"
        " convergence (``active``); the shared fields mean the same as in"
        " :class:`jaxservo.ArmHistory`.",
        _HISTORY_OWN,
    )


class ServoSettings(NamedTuple):
    """Loop settings of :func:`rollout` (static: they shape the compiled program).

    Attributes:
      vision: the vision law (:class:`jaxservo.VisionSettings`); the camera
        steps at ``dt = 1 / vision.rate``. The default: 100 Hz, stop below
        ``|e|^2 = 1e-10``, saturation at 1 m/s and 90 deg/s.
      remat: rematerialise each step in reverse-mode differentiation
        (``jax.checkpoint`` of the step): memory per episode is the carried
        state per step, for about one more forward pass. No effect on the values.
    """

    vision: VisionSettings = VisionSettings(rate=100.0, threshold=1e-10, v_max=1.0, w_max=float(jnp.pi / 2))
    remat: bool = False

    @property
    def dt(self) -> float:
        """The step [s], ``1 / vision.rate``."""
        return 1.0 / self.vision.rate


DEFAULT_SETTINGS = ServoSettings()


#: ViSP-compatible settings, for comparing with ``vpSimulatorCamera`` + ``vpServo``
#: (EYEINHAND_CAMERA, PSEUDO_INVERSE) iteration for iteration (docs/visp.md):
#: - integration: ``wMc = wMc * vpExponentialMap::direct(v, dt)``, the exact SE(3)
#:   exponential of the camera-frame twist, as :func:`rollout` does;
#: - sampling time 40 ms (``vpRobotSimulator``'s default; 25 Hz);
#: - saturation: ``vpRobot::saturateVelocities``, uniform scaling so that no
#:   component exceeds 1 m/s or 90 deg/s (the limits ViSP's camera-simulator
#:   examples set);
#: - pseudo-inverse: ``vpMatrix::pseudoInverse`` drops singular values below 1e-6
#:   times the largest;
#: - stopping rule: the loop ends once ``task.getError().sumSquare()`` is below a
#:   threshold (here 1e-10; set it to the one of the ViSP program compared with,
#:   0 for a fixed number of iterations).
#: jaxservo measures the features before the motion of each step, as a ViSP loop
#: does (``getPosition``, project, ``computeControlLaw``, ``setVelocity``).
VISP = ServoSettings(
    VisionSettings(rate=25.0, threshold=1e-10, rcond=1e-6, v_max=1.0, w_max=float(jnp.pi / 2))
)


class Rollout(NamedTuple):
    """A free-camera rollout; ``settled``, ``settling_time`` and
    ``final_pixel_error`` mean the same as in :class:`jaxservo.ArmRollout`."""

    history: History
    final_pixel_error: Array  # () [px]
    settled: Array  # () the pixel error stayed in the band (vision.settle_px) for vision.settle_dwell_s up to the end
    in_band_at_end: Array  # () the final pixel error is inside the band (for the dwell or not)
    settling_time: Array  # () [s] from which the error stays in the band (inf if not settled)
    converged: Array  # () bool, the threshold stop was reached (|e|^2 < settings.vision.threshold)
    converged_step: Array  # () int32, first step with |e|^2 < threshold (steps if never)


def rollout(
    camera: Camera | None,
    target: Target | Rectangle,
    episode: Episode,
    key: Array,
    *,
    steps: int,
    settings: ServoSettings = DEFAULT_SETTINGS,
) -> Rollout:
    """Roll out one IBVS episode of ``steps`` steps of ``settings.dt`` seconds.

    ``target`` is a :class:`jaxservo.Target` (e.g. a cuboid's face) or a
    :class:`jaxservo.Rectangle` centred in its object frame; ``episode.R_w_o,
    t_w_o`` place its object frame. ``camera=None`` servos on normalized
    coordinates (exact features, no pixels; ``uv_star`` are normalized
    coordinates too, see :func:`visp_episode`).

    Stops (freezes the pose, zeroes the twist) from the first step whose squared
    feature error is below ``settings.vision.threshold``. Where the depth solver
    is not valid, the desired depths are used.

    Raises ``ValueError`` (when traced) for an episode field of the wrong shape
    (:func:`jaxservo.vision_law.check_episode`), a ``steps`` that is not a positive int, or a
    concrete target whose vertices are not a rectangle in label order
    (:class:`jaxservo.Target`).
    """
    check_positive_int("rollout_camera", "steps", steps)
    vl.check_episode("rollout_camera", episode)
    dt, law = settings.dt, settings.vision
    if isinstance(target, Rectangle):
        target = Target.of_rectangle(target)
    check_face_points("rollout_camera", "target.p_o", target.p_o, target.face)
    true_cam = UNIT_CAMERA if camera is None else camera
    episode = episode._replace(
        camera_model=true_cam if episode.camera_model is None else episode.camera_model,
        face_model=target.face if episode.face_model is None else episode.face_model,
    )
    p_w = Pose(episode.R_w_o, episode.t_w_o) @ target.p_o  # the target does not move

    def applied(v):
        if episode.R_c_m is None:
            return v
        R, t = episode.R_c_m, episode.t_c_m
        w = R @ v[3:]
        return jnp.concatenate([R @ v[:3] + jnp.cross(t, w), w])

    keys = jax.random.split(key, steps)
    # The law starts from the first step's own measurement (same noise key), so
    # that with the continuity term the first twist is exactly zero.
    T0 = Pose(episode.R_w_c, episode.t_w_c)
    m0 = vl.measure(camera, p_w, T0, episode, keys[0])
    state0 = vl.vision_start(episode, law, m0.uv, m0.z_true)  # step 0 runs the law's init

    def body(carry, xs):
        T_w_c, state = carry
        k, i = xs
        m = vl.measure(camera, p_w, T_w_c, episode, k)
        out, state = vl.vision_step(episode, law, state, m.uv, m.z_true, dt)
        rec = History(
            **vl.frame_record(i * dt, m, out, episode.uv_star),
            R_w_c=T_w_c.R,
            t_w_c=T_w_c.t,
            active=~state.done,
        )
        return (T_w_c @ Pose.exp(applied(out.v_c) * dt), state), rec

    step = jax.checkpoint(body, prevent_cse=False) if settings.remat else body
    T0 = tie(T0, episode, key)  # batched from the start under vmap (jaxservo._scan; state0 is already)
    (_, state), hist = jax.lax.scan(step, (T0, state0), (keys, jnp.arange(steps)))
    first = jnp.where(state.done, jnp.sum(hist.active.astype(jnp.int32)), steps)
    st = vl.settling(hist.pixel_error, law.settle_px, dt, law.settle_dwell_s)
    return Rollout(
        history=hist,
        final_pixel_error=hist.pixel_error[-1],
        settled=st.settled,
        in_band_at_end=st.in_band_at_end,
        settling_time=st.time,
        converged=state.done,
        converged_step=first,
    )


def visp_episode(
    cMo: Array,
    cdMo: Array,
    oP: Array,
    lam: float | Gain,
    *,
    camera: Camera | None = None,
    interaction: str = "current",
    depth_source: str = "true",
) -> tuple[Target, Episode]:
    """ViSP's quantities -> the target and the free-camera episode (docs/visp.md).

    ``cMo``, ``cdMo`` (4, 4): the object's pose in the initial and the desired
    camera frame (``vpHomogeneousMatrix``); ``oP`` (4, 3) [m]: the object points
    in ViSP's order round the face (``vpPoint::setWorldCoordinates``; the
    rollout lists them in label order 0, 1, 3, 2); ``lam``: the gain
    (``vpServo::setLambda``: a constant, or a :class:`jaxservo.Gain` for
    ``vpAdaptiveGain``). The world frame is the initial camera frame (ViSP's
    ``wMc`` starts at the identity, ``wMo = cMo``). The desired features and
    depths are those of ``cdMo``: normalized coordinates with ``camera=None``
    (ViSP's ``vpFeaturePoint``; roll out with ``camera=None`` too), pixels
    otherwise. ``interaction`` / ``depth_source`` default to ViSP's CURRENT.
    """
    oP = np.asarray(oP, np.float64)
    if oP.shape != (4, 3):
        raise ValueError(f"visp_episode: oP must have shape (4, 3), got {oP.shape}")
    p_o = oP[[0, 1, 3, 2]]
    target = Target.of_points(jnp.asarray(p_o))
    T_c_o, T_cd_o = Pose.from_matrix(cMo), Pose.from_matrix(cdMo)
    p_cd = T_cd_o @ target.p_o
    uv_star = project(UNIT_CAMERA if camera is None else camera, p_cd)
    gain = lam if isinstance(lam, Gain) else constant_gain(float(lam))
    dtype = target.p_o.dtype
    episode = Episode(
        R_w_c=jnp.eye(3, dtype=dtype),
        t_w_c=jnp.zeros(3, dtype),
        R_w_o=T_c_o.R,
        t_w_o=T_c_o.t,
        uv_star=uv_star,
        z_star=p_cd[:, 2],
        gain=gain,
        interaction=interaction,
        depth_source=depth_source,
    )
    return target, episode
