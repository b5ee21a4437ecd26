"""The vision law both simulators run: from the image of the target to the
commanded camera twist (docs/model.md section 2).

Each camera frame:

1. :func:`measure` projects the target's world points from the true camera
   pose ``T_w_c`` (rounding and Gaussian noise as the episode says);
2. :func:`vision_step` takes the image the controller sees (this frame's, or
   the previous one's with ``episode.latency``), estimates the depths with
   :func:`jaxservo.depth_from_face` under the controller's camera and face
   models, builds ``L_hat`` of the episode's interaction form at the depths of
   its depth source (:func:`jaxservo.ibvs.interaction_estimate`) and returns
   the controller's twist ``v_c`` (:func:`jaxservo.ibvs.make_controller`).

The free camera (:mod:`jaxservo.sim_camera`) applies ``v_c`` to its pose; the
arm (:mod:`jaxservo.sim_arm`) turns it into joint velocities. Both record the
same per-frame quantities under the same names (:data:`FRAME_FIELDS`).

The episode fields the law reads are named the same in
:class:`jaxservo.Episode` and :class:`jaxservo.ArmEpisode` (:data:`LAW_FIELDS`).
"""

from __future__ import annotations

import collections
import math
import warnings
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxservo._checks import check_shape
from jaxservo._scan import tie
from jaxservo.camera import Camera, in_view, normalize, pixel_noise, project, quantize
from jaxservo.depth import DepthResult, depth_from_face, depth_from_plane
from jaxservo.geometry import PlanarPoints
from jaxservo.ibvs import (
    DEPTH_SOURCES,
    ControllerFactory,
    depths_of,
    form_index,
    interaction_estimate,
    make_controller,
    rule_indices,
    source_index,
)
from jaxservo.transforms import Pose, world_to_camera

Array = jax.Array

#: The camera of normalized coordinates (``fx = fy = 1``, ``cx = cy = 0``): with
#: it, "pixels" are the normalized image coordinates ``(X, Y) = (x / z, y / z)``.
UNIT_CAMERA = Camera(1.0, 1.0, 0.0, 0.0)

#: The episode fields the vision law reads, in both simulators' episodes.
LAW_FIELDS = (
    "uv_star",
    "z_star",
    "gain",
    "interaction",
    "depth_source",
    "mu",
    "noise_px",
    "rounding",
    "z_const",
    "latency",
    "camera_model",
    "face_model",
)


#: The vision-law fields both episodes declare after their own required
#: fields, with their defaults (ViSP's CURRENT, no continuity term, exact
#: pixels, ``z_const`` the mean desired depth, no latency).
LAW_DEFAULTS = {
    "interaction": "current",
    "depth_source": "true",
    "mu": None,
    "noise_px": 0.0,
    "rounding": False,
    "z_const": None,
    "latency": None,
}


def episode_base(name: str, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> type:
    """The NamedTuple base of an episode type: its ``required`` fields, then
    :data:`LAW_DEFAULTS`, then its ``optional`` fields (default None)."""
    fields = required + tuple(LAW_DEFAULTS) + optional
    defaults = tuple(LAW_DEFAULTS.values()) + (None,) * len(optional)
    return collections.namedtuple(name, fields, defaults=defaults)


class VisionSettings(NamedTuple):
    """Settings of the vision law (static: they shape the compiled program),
    nested in :class:`jaxservo.ServoSettings` and :class:`jaxservo.ArmSettings`.

    Attributes:
      rate: camera rate [Hz] (the free camera steps at ``1 / rate``; on the arm
        a frame is ``round(1 / (rate dt))`` physics steps).
      threshold: the twist is zero from the first frame whose squared feature
        error ``sum(e^2)`` (normalized coordinates) is below it (0: never).
      settle_px: settling band [px] on the largest vertex pixel error.
      settle_dwell_s: settling dwell [s]: settled means the error stayed inside
        the band for at least this long up to the end (:func:`settling`).
      rcond: relative singular-value threshold of the pseudo-inverse.
      v_max, w_max: twist saturation [m/s], [rad/s] (uniform scaling).
      pinv_method: ``"svd"`` (ViSP's thresholded SVD: computed by a certified
        QR where no singular value is dropped, by the SVD elsewhere) or
        ``"normal"`` (normal equations, no threshold; see
        :func:`jaxservo.ibvs.pinv_apply`).
      depth_method: :func:`jaxservo.depth_from_face` method of the estimated
        depths: ``"paper"`` (the paper's two triplets, ~10x cheaper) or
        ``"refine"`` (least squares over the six distances, more accurate).
      controller: ``None`` (:func:`jaxservo.ibvs_controller` with the settings
        above), or a :class:`jaxservo.ibvs.ControllerFactory` ``(gain,
        settings, mu) -> Controller`` (see ``docs/extending.md``).
      depth_sources: the depth sources (:data:`jaxservo.ibvs.DEPTH_SOURCES`)
        the batch's episodes use, or ``None`` (any: the default). The depth
        solver runs only where ``"estimated"`` is among them (``None``: every
        frame, its estimate recorded whatever the episode's source); without
        it ``z_est`` records ``z_star`` and ``z_valid`` is False, as for an
        estimate that failed (an episode of the ``estimated`` source would
        run on ``z_star``). Raises ``ValueError`` (when traced) for another
        name.
    """

    rate: float = 30.0
    threshold: float = 0.0
    settle_px: float = 1.0
    settle_dwell_s: float = 0.5
    rcond: float = 1e-6
    v_max: float = 0.25
    w_max: float = math.radians(30.0)
    pinv_method: str = "svd"
    depth_method: str = "paper"
    controller: ControllerFactory | None = None
    depth_sources: tuple[str, ...] | None = None

    def estimates_depths(self) -> bool:
        """Whether the law runs the depth solver (``depth_sources``)."""
        if self.depth_sources is None:
            return True
        if not isinstance(self.depth_sources, tuple) or any(
            s not in DEPTH_SOURCES for s in self.depth_sources
        ):
            raise ValueError(
                f"VisionSettings.depth_sources: a tuple of {DEPTH_SOURCES} or None, got {self.depth_sources!r}"
            )
        return "estimated" in self.depth_sources


class Measurement(NamedTuple):
    """One image of the target's four vertices."""

    uv: Array  # (n, 2) measured pixels (rounded and noisy as the episode says); n = 4 for a face
    uv_exact: Array  # (n, 2) the exact projection [px]
    z_true: Array  # (n,) true depths [m]
    visible: Array  # () all four vertices inside the image (in front, for normalized coordinates)


def check_episode(where: str, episode) -> None:
    """Trace-time shape checks of an :class:`Episode` (or
    :class:`jaxservo.ArmEpisode`): poses (3, 3) and (3,), ``uv_star`` (n, 2),
    ``z_star`` (n,) with ``n = 4`` (a face) or the points of a
    :class:`jaxservo.geometry.PlanarPoints` ``face_model``, ``interaction`` and
    ``depth_source`` (); the optional fields where given."""
    for name in ("R_w_c", "R_w_o", "R_c_m", "R_f_c_model"):
        check_shape(where, f"episode.{name}", getattr(episode, name, None), (3, 3))
    for name in ("t_w_c", "t_w_o", "t_c_m", "t_f_c_model"):
        check_shape(where, f"episode.{name}", getattr(episode, name, None), (3,))
    n = 4
    model = getattr(episode, "face_model", None)
    if isinstance(model, PlanarPoints):
        n = check_shape(where, "episode.face_model.p_o", model.p_o, (None, 3))[0]
    check_shape(where, "episode.uv_star", episode.uv_star, (n, 2))
    check_shape(where, "episode.z_star", episode.z_star, (n,))
    check_shape(where, "episode.interaction", episode.interaction, ())
    check_shape(where, "episode.depth_source", episode.depth_source, ())


def measure(camera: Camera | None, p_w: Array, T_w_c: Pose, episode, key: Array) -> Measurement:
    """The image of the world points ``p_w`` (4, 3) [m] from the camera pose
    ``T_w_c``, rounded if ``episode.rounding``, with Gaussian noise of
    ``episode.noise_px`` [px] drawn from ``key``. ``camera=None`` measures
    normalized coordinates (:data:`UNIT_CAMERA`; visible means in front)."""
    p_c = world_to_camera(T_w_c, p_w)
    uv_exact = project(UNIT_CAMERA if camera is None else camera, p_c)
    uv = jnp.where(episode.rounding, quantize(uv_exact), uv_exact)
    uv = pixel_noise(key, uv, episode.noise_px)
    visible = jnp.all(p_c[:, 2] >= 1e-3) if camera is None else jnp.all(in_view(camera, p_c))
    return Measurement(uv=uv, uv_exact=uv_exact, z_true=p_c[:, 2], visible=visible)


def pixel_error(uv: Array, uv_star: Array) -> Array:
    """Largest vertex distance ``max_i |uv_i - uv*_i|`` [px] over the last-but-one
    axis (``uv`` (..., n, 2), ``uv_star`` (n, 2))."""
    d = uv - jnp.reshape(uv_star, (1,) * (jnp.ndim(uv) - 2) + jnp.shape(uv_star))
    return jnp.max(jnp.sqrt(jnp.sum(d * d, axis=-1)), axis=-1)


class Settling(NamedTuple):
    """Whether and when an error settled inside its band (:func:`settling`)."""

    settled: Array  # () bool: inside the band for at least the dwell time up to the horizon's end
    time: Array  # () [s] the time from which it stays inside the band (inf if not settled)
    in_band_at_end: Array  # () bool: inside the band at the last frame (for the dwell or not)


def settling(pixel_error: Array, band: float, frame_dt: float, dwell_s: float) -> Settling:
    """Settling of a per-frame error inside a band, defined by a dwell time so
    that it does not depend on where the horizon cuts the episode.

    Args:
      pixel_error: (F,) the error of each frame [px] (frame ``i``, 0-based,
        starts at ``i * frame_dt``).
      band: the settling band [px] (inside: ``error <= band``).
      frame_dt: the frame period [s].
      dwell_s: the dwell [s]: how long the error must have stayed inside the
        band at the end of the horizon to count as settled.

    With ``last_out`` the 1-based index of the last frame outside the band (0 if
    none), the error has stayed inside for the last ``F - last_out`` frames, and

    - ``settled`` iff ``F - last_out >= max(1, ceil(dwell_s / frame_dt - 1e-9))``;
    - ``time = last_out * frame_dt`` [s] if settled, else ``inf``;
    - ``in_band_at_end = pixel_error[-1] <= band``.

    All three are ``()``; ``time`` has the error's dtype (float32 or float64),
    in which ``band`` is compared too.
    ``in_band_at_end & ~settled``: it entered the band less than the dwell
    before the end (too late to tell). Pure ``jnp``: jit- and vmap-able (``band``,
    ``frame_dt`` and ``dwell_s`` may be traced too).
    """
    pixel_error = jnp.asarray(pixel_error)
    check_shape("settling", "pixel_error", pixel_error, (None,))
    n = pixel_error.shape[0]
    band = jnp.asarray(band, pixel_error.dtype)  # compared in the error's dtype
    last_out = jnp.max(jnp.where(pixel_error > band, jnp.arange(1, n + 1), 0))
    settled = (n - last_out) >= _dwell_frames(dwell_s, frame_dt)
    time = jnp.where(settled, last_out * jnp.asarray(frame_dt, pixel_error.dtype), jnp.inf)
    return Settling(settled=settled, time=time, in_band_at_end=pixel_error[-1] <= band)


def _dwell_frames(dwell_s, frame_dt):
    """``max(1, ceil(dwell_s / frame_dt - 1e-9))`` frames: in Python floats
    (float64, whatever the error's dtype) when both are static numbers, else
    in the promoted dtype of the traced values."""
    if isinstance(dwell_s, (int, float, np.number)) and isinstance(frame_dt, (int, float, np.number)):
        return max(1, math.ceil(float(dwell_s) / float(frame_dt) - 1e-9))
    return jnp.maximum(1, jnp.ceil(jnp.asarray(dwell_s) / jnp.asarray(frame_dt) - 1e-9))


class VisionState(NamedTuple):
    """The vision law's state between frames."""

    ctrl: Any  # the controller's state
    uv_held: Array  # (n, 2) the previous frame's image (for the one-frame latency)
    z_held: Array  # (n,) its true depths [m]
    L_first: Array  # (2n, 6) the first frame's L(s, Z) (the ``constant`` form)
    done: Array  # () bool, the feature error fell below the threshold
    started: Array  # () bool, the first frame was seen (False: ``L_first`` and ``ctrl`` are placeholders); the same for every episode of a batch


class LawOutput(NamedTuple):
    """What the vision law produced in one frame."""

    v_c: Array  # (6,) commanded camera twist (camera frame) [m/s, rad/s]
    feature_error: Array  # () squared feature error |e|^2 of this frame's image
    z_est: Array  # (n,) depths used where the estimate is (the estimate, or z_star) [m]
    z_true: Array  # (n,) true depths of the image the law used [m]
    z_valid: Array  # () the depth solver's valid flag


#: The per-frame records both histories hold under these names (F frames
#: leading; see :func:`frame_record`), and what each is.
FRAME_DOCS = {
    "t": "(F,) time of the frame's start [s]",
    "uv": "(F, 4, 2) measured pixels (rounded and noisy as the episode says)",
    "uv_exact": "(F, 4, 2) the exact image (no rounding, no noise) [px]",
    "pixel_error": "(F,) largest vertex distance |uv - uv*| [px]",
    "true_pixel_error": "(F,) the same for the exact image [px]",
    "v_c": "(F, 6) commanded camera twist (camera frame) [m/s, rad/s]",
    "feature_error": "(F,) squared feature error |e|^2 of the frame's image (normalized coordinates)",
    "z_est": "(F, 4) depths used where the estimate is: the solver's, or z_star where invalid [m]",
    "z_true": "(F, 4) true depths of the image the controller used [m]",
    "z_valid": "(F,) the depth solver's valid flag",
    "visible": "(F,) all four vertices inside the image",
}
FRAME_FIELDS = tuple(FRAME_DOCS)


def history_base(name: str, own: dict[str, str]) -> type:
    """The NamedTuple base of a history type: :data:`FRAME_FIELDS`, then its
    ``own`` fields (name -> description)."""
    return collections.namedtuple(name, FRAME_FIELDS + tuple(own))


def history_doc(summary: str, own: dict[str, str]) -> str:
    """A history's docstring: ``summary`` and every field with its description."""
    lines = [f"  {k}: {v}" for k, v in {**FRAME_DOCS, **own}.items()]
    return summary + "\n\nAttributes:\n" + "\n".join(lines) + "\n"


def frame_record(t: Array, m: Measurement, out: LawOutput, uv_star: Array) -> dict:
    """The :data:`FRAME_FIELDS` of one frame starting at ``t`` [s], as keywords of a
    history record."""
    return dict(
        t=t,
        uv=m.uv,
        uv_exact=m.uv_exact,
        pixel_error=pixel_error(m.uv, uv_star),
        true_pixel_error=pixel_error(m.uv_exact, uv_star),
        v_c=out.v_c,
        feature_error=out.feature_error,
        z_est=out.z_est,
        z_true=out.z_true,
        z_valid=out.z_valid,
        visible=m.visible,
    )


def _materialize(z: Array, valid: Array) -> tuple[Array, Array]:
    """``(z, valid)`` unchanged, computed once: a product with the identity is not
    fused into consumers (XLA CPU drops ``optimization_barrier``)."""
    zv = jnp.concatenate([z, valid.astype(z.dtype)[None]])
    zv = jnp.dot(jnp.eye(zv.shape[0], dtype=z.dtype), zv, precision="highest")
    return zv[:-1], zv[-1] > 0.5


def feature_error(camera: Camera, uv: Array, uv_star: Array) -> Array:
    """``e = s - s*`` (2n,): the normalized-coordinate difference of the pixels
    ``uv`` and ``uv_star`` (n, 2), so that equal pixels give exactly zero.

    Pinhole: ``(uv - uv*) / f`` (``normalize(uv) - normalize(uv*)`` can differ by
    an ulp wherever XLA evaluates the two normalizations in different kernels).
    With a distortion: ``normalize(uv) - normalize(uv*)`` (undistorted), replaced
    for each point whose pixels equal ``uv*``'s by the linearization
    ``d normalize(uv*) (uv - uv*)``: exactly zero there, with the same derivative."""
    if camera.distortion is None:
        d = uv - uv_star
        return jnp.stack([d[:, 0] / camera.fx, d[:, 1] / camera.fy], axis=-1).reshape(-1)
    xy_star, lin = jax.jvp(lambda u: normalize(camera, u), (uv_star,), (uv - uv_star,))
    same = jnp.all(uv == uv_star, axis=-1, keepdims=True)
    return jnp.where(same, lin, normalize(camera, uv) - xy_star).reshape(-1)


def target_depths(camera: Camera, uv: Array, model, depth_method: str) -> DepthResult:
    """The controller's depth estimate of the target's points ``uv`` (n, 2): a
    face's four vertices (:class:`jaxservo.Rectangle`, :func:`jaxservo.depth_from_face`
    with ``depth_method``) or a board's ``n`` points (:class:`jaxservo.geometry.PlanarPoints`,
    :func:`jaxservo.depth_from_plane`; ``depth_method`` does not apply)."""
    if isinstance(model, PlanarPoints):
        return depth_from_plane(camera, uv, model)
    return depth_from_face(camera, uv, model, method=depth_method)


def _model(episode) -> tuple[Camera, Array, Array]:
    cam = episode.camera_model
    z_const = jnp.mean(episode.z_star) if episode.z_const is None else episode.z_const
    return cam, normalize(cam, episode.uv_star), z_const


def _law(episode, settings: VisionSettings, uv: Array, z_true: Array, L_first: Array, first: Array):
    """``(e (2n,), L_hat (2n, 6), L_first (2n, 6), z_est (n,), valid)`` of an image
    of ``n`` points under the controller's model; ``L_first`` (the ``constant``
    form's matrix) is returned as given, or on the ``first`` frame as this
    frame's ``L(s, Z)``."""
    cam, xy_star, z_const = _model(episode)
    if settings.estimates_depths():
        est = target_depths(cam, uv, episode.face_model, settings.depth_method)
        # Materialize the depths once: fused into their consumers (every entry of
        # every L below), XLA recomputes the solver's last stages per entry.
        z_est, valid = _materialize(jnp.where(est.valid, est.z, episode.z_star), est.valid)
    else:  # no episode of the batch uses the estimate: no solver
        z_est, valid = jnp.asarray(episode.z_star, uv.dtype), jnp.zeros((), bool)
    xy = normalize(cam, uv)
    Z = depths_of(episode.depth_source, z_true=z_true, z_est=z_est, z_const=z_const)
    L_now = interaction_estimate("current", xy, xy_star, Z, episode.z_star)
    L_first = jnp.where(first, L_now, L_first)
    L_hat = interaction_estimate(episode.interaction, xy, xy_star, Z, episode.z_star, L_first)
    return feature_error(cam, uv, episode.uv_star), L_hat, L_first, z_est, valid


def vision_start(episode, settings: VisionSettings, uv0: Array, z0: Array) -> VisionState:
    """The law's state before its first frame, computing nothing: the first
    :func:`vision_step` sets ``L_first`` and the controller's state from its own
    image (what :func:`vision_init` computes), so a rollout runs the law once per
    frame and traces and compiles it once. ``uv0`` (n, 2), ``z0`` (n,): the
    first frame's image and true depths (held for the one-frame latency).

    The placeholders are tied to the episode and the image
    (:func:`jaxservo._scan.tie`: batched and differentiable with them, so a
    vmapped scan carrying the state traces its body once); ``started`` is not:
    the same for every episode, it keeps the first frame's controller init a
    branch (``lax.cond``)."""
    n2 = 2 * uv0.shape[0]
    L, e = jnp.zeros((n2, 6), uv0.dtype), jnp.zeros((n2,), uv0.dtype)
    init = make_controller(episode.gain, settings, episode.mu).init
    ctrl = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(init, L, e))
    ctrl, L, done = tie((ctrl, L, jnp.zeros((), bool)), episode, uv0)
    return VisionState(ctrl=ctrl, uv_held=uv0, z_held=z0, L_first=L, done=done, started=jnp.zeros((), bool))


def vision_init(episode, settings: VisionSettings, uv0: Array, z0: Array) -> VisionState:
    """The law's state from the first frame's image ``uv0`` (n, 2) and true depths
    ``z0`` (n,): the controller starts from it (so that with the continuity term
    the first twist is exactly zero), and the ``constant`` form keeps its ``L``.
    The simulators start from :func:`vision_start` instead (the same first step,
    one law per frame)."""
    L = jnp.zeros((2 * uv0.shape[0], 6), uv0.dtype)
    e, L_hat, L0, _, _ = _law(episode, settings, uv0, z0, L, jnp.ones((), bool))
    ctrl = make_controller(episode.gain, settings, episode.mu)
    yes = jnp.ones((), bool)
    return VisionState(
        ctrl=ctrl.init(L_hat, e), uv_held=uv0, z_held=z0, L_first=L0, done=jnp.zeros((), bool), started=yes
    )


def vision_step(
    episode, settings: VisionSettings, state: VisionState, uv: Array, z_true: Array, dt: float
) -> tuple[LawOutput, VisionState]:
    """One frame of the law from this frame's image ``uv`` (n, 2) and its true depths
    ``z_true`` (n,); ``dt`` [s] is the frame period. With ``episode.latency`` the
    controller acts on the previous frame's image. The twist is zero once the
    squared feature error of this frame's image falls below ``settings.threshold``.
    From a :func:`vision_start` state, this first frame initializes the
    controller (``init``) from its ``L_hat`` and ``e`` before its ``step``."""
    latency = jnp.zeros((), bool) if episode.latency is None else episode.latency
    uv_used = jnp.where(latency, state.uv_held, uv)
    z_used = jnp.where(latency, state.z_held, z_true)
    e_now = feature_error(episode.camera_model, uv, episode.uv_star)
    err = jnp.sum(e_now * e_now)
    done = state.done | (err < settings.threshold)
    first = ~state.started
    e, L_hat, L_first, z_est, valid = _law(episode, settings, uv_used, z_used, state.L_first, first)
    law = make_controller(episode.gain, settings, episode.mu)
    # A branch, not a select: with ``started`` unbatched (the simulators keep it
    # so) the controller's init runs on the first frame only.
    ctrl = jax.lax.cond(first, lambda: law.init(L_hat, e), lambda: state.ctrl)
    v_c, ctrl = law.step(L_hat, e, ctrl, dt)
    v_c = jnp.where(done, jnp.zeros_like(v_c), v_c)
    out = LawOutput(v_c=v_c, feature_error=err, z_est=z_est, z_true=z_used, z_valid=valid)
    yes = jnp.ones((), bool)
    return out, VisionState(ctrl=ctrl, uv_held=uv, z_held=z_true, L_first=L_first, done=done, started=yes)


def episode_fields(fields: tuple[str, ...], args: tuple, kw: dict) -> dict:
    """The keywords of an episode constructor's ``args`` (in ``fields`` order) and
    ``kw``, with names resolved: ``interaction`` and
    ``depth_source`` given by name become indices (int32), and the deprecated
    ``rule=`` (a legacy name or index, :data:`jaxservo.ibvs.LEGACY_RULES`)
    becomes that pair (with a ``DeprecationWarning``)."""
    kw = {**dict(zip(fields, args, strict=False)), **kw}
    if "rule" in kw:
        rule = kw.pop("rule")
        warnings.warn(
            "the episode's 'rule' is deprecated: give 'interaction' and 'depth_source'"
            " (docs/model.md section 2 maps each old name)",
            DeprecationWarning,
            stacklevel=3,
        )
        if "interaction" in kw or "depth_source" in kw:
            raise ValueError("give either 'rule' (deprecated) or 'interaction' and 'depth_source'")
        kw["interaction"], kw["depth_source"] = rule_indices(rule)
    if isinstance(kw.get("interaction"), str):
        kw["interaction"] = form_index(kw["interaction"])
    if isinstance(kw.get("depth_source"), str):
        kw["depth_source"] = source_index(kw["depth_source"])
    return kw
