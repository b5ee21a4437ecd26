"""Monte Carlo sensitivity studies: the configuration, the grid of conditions, and
the pure, batched function that turns episode indices into per-episode metrics.

A study is the Cartesian product of its factor levels (pixel rounding, noise,
depth rule, gain, model errors, latency), each condition run from
``episodes_per_condition`` initial poses sampled around the desired pose of a
base :class:`jaxservo.RunConfig` scenario. Episode ``i`` is condition
``i // E`` and pose ``i % E`` (E = episodes per condition). Every random draw of
an episode (its initial pose, the direction of its hand-eye error, its pixel
noise) comes from ``fold_in(key(seed), i % E)``: the conditions share their
initial poses and noise draws (common random numbers, so differences between
conditions are not sampling noise), and an episode's result does not depend on
the chunk, device or process that ran it.

Two backends run the same episodes: ``camera`` (the free-flying camera,
:func:`jaxservo.sim_camera.rollout`, one step per camera frame) and ``arm`` (the
MJX arm, :func:`jaxservo.sim_arm.rollout`). Files and plotting are in
:mod:`jaxservo.study_runner` and :mod:`jaxservo.plots`.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxservo.arm import solve_ik
from jaxservo.camera import in_view, project
from jaxservo.config import Label, Seed, require
from jaxservo.geometry import Rectangle
from jaxservo.ibvs import DEPTH_RULES, Gain
from jaxservo.scenario import GainConfig, RunConfig, Scenario
from jaxservo.sim_arm import rollout as arm_rollout
from jaxservo.sim_arm import settling
from jaxservo.sim_camera import Episode, ServoSettings
from jaxservo.sim_camera import rollout as camera_rollout
from jaxservo.transforms import so3_exp, transform_points

Array = jax.Array

#: RunConfig fields that a study varies as factors (set them in the study, not in ``scenario``).
FACTOR_FIELDS = ("rounding", "noise_px", "depth_rule", "gain", "latency_frames", "seed")


@dataclasses.dataclass(frozen=True)
class PoseSampling:
    """Initial camera poses relative to the desired one, in the desired camera frame.

    Attributes:
      offset_xy_m: lateral offset, uniform in ``[-offset_xy_m, offset_xy_m]`` on x and y [m].
      offset_z_m: (min, max) offset along the optical axis [m] (negative: farther away).
      tilt_deg: rotation about a uniformly random axis of the image plane, uniform
        in ``[0, tilt_deg]`` [deg].
      roll_deg: (min, max) rotation about the optical axis [deg].
      attempts: candidate poses drawn per episode; the first from which the four
        vertices are in view (and, on the arm, that inverse kinematics reaches) is
        used. An episode with none is reported with ``start_ok = false``.
    """

    offset_xy_m: float = 0.04
    offset_z_m: tuple[float, float] = (-0.2, -0.05)
    tilt_deg: float = 10.0
    roll_deg: tuple[float, float] = (-60.0, 60.0)
    attempts: int = 4

    def check(self, prefix: str = "") -> None:
        require(self.offset_xy_m >= 0, prefix + "offset_xy_m", "an offset >= 0 m", self.offset_xy_m)
        lo, hi = self.offset_z_m
        require(lo <= hi, prefix + "offset_z_m", "(min, max) with min <= max", self.offset_z_m)
        require(0 <= self.tilt_deg <= 60, prefix + "tilt_deg", "a tilt in [0, 60] deg", self.tilt_deg)
        lo, hi = self.roll_deg
        require(
            -180 <= lo <= hi <= 180, prefix + "roll_deg", "(min, max) within [-180, 180] deg", self.roll_deg
        )
        require(1 <= self.attempts <= 32, prefix + "attempts", "an integer in [1, 32]", self.attempts)


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """A Monte Carlo study (``configs/sensitivity.yaml``). Saved with its results.

    Attributes:
      name: a label for the results.
      backend: ``camera`` (free-flying camera) or ``arm`` (the MJX arm).
      scenario: the base scenario (target, desired pose, duration, rates, inner
        loop, saturation); its factor fields (:data:`FACTOR_FIELDS`) are set by
        the study's lists instead.
      episodes_per_condition: initial poses per condition.
      poses: how the initial poses are sampled.
      rounding, noise_px, depth_rule, gain, latency_frames: factor levels.
      focal_error: relative error of the controller's focal lengths (0.01: 1 % long).
      side_error: relative error of the controller's face sides.
      hand_eye_mm, hand_eye_deg: size of the hand-eye error (translation [mm],
        rotation [deg]), in a random direction per pose.
      chunk_size: episodes per device per chunk (bounds memory; the unit saved).
      seed: PRNG seed of poses, hand-eye directions and pixel noise.
    """

    name: Label = "study"
    backend: Literal["camera", "arm"] = "camera"
    scenario: RunConfig = RunConfig(compare_rules=False)
    episodes_per_condition: int = 64
    poses: PoseSampling = PoseSampling()
    rounding: tuple[bool, ...] = (True,)
    noise_px: tuple[float, ...] = (0.0,)
    depth_rule: tuple[str, ...] = ("paper",)
    gain: tuple[GainConfig, ...] = (GainConfig(),)
    latency_frames: tuple[int, ...] = (0,)
    focal_error: tuple[float, ...] = (0.0,)
    side_error: tuple[float, ...] = (0.0,)
    hand_eye_mm: tuple[float, ...] = (0.0,)
    hand_eye_deg: tuple[float, ...] = (0.0,)
    chunk_size: int = 256
    seed: Seed = 0

    def check(self, prefix: str = "") -> None:
        p = prefix
        base = RunConfig(compare_rules=False)
        for f in FACTOR_FIELDS:
            require(
                getattr(self.scenario, f) == getattr(base, f),
                f"{p}scenario.{f}",
                f"its default (a study sets '{f}' as a factor: use the study's field)",
                getattr(self.scenario, f),
            )
        require(
            1 <= self.episodes_per_condition <= 10**7,
            p + "episodes_per_condition",
            "an integer in [1, 10**7]",
            self.episodes_per_condition,
        )
        require(1 <= self.chunk_size <= 65536, p + "chunk_size", "an integer in [1, 65536]", self.chunk_size)
        for f in (
            "rounding",
            "noise_px",
            "depth_rule",
            "gain",
            "latency_frames",
            "focal_error",
            "side_error",
            "hand_eye_mm",
            "hand_eye_deg",
        ):
            require(len(getattr(self, f)) >= 1, p + f, "a non-empty list of levels", getattr(self, f))
        for i, x in enumerate(self.noise_px):
            require(x >= 0, f"{p}noise_px[{i}]", "a noise level >= 0 px", x)
        for i, r in enumerate(self.depth_rule):
            require(r in DEPTH_RULES, f"{p}depth_rule[{i}]", "one of " + ", ".join(DEPTH_RULES), r)
        for i, x in enumerate(self.latency_frames):
            require(x in (0, 1), f"{p}latency_frames[{i}]", "0 or 1", x)
        for f in ("focal_error", "side_error"):
            for i, x in enumerate(getattr(self, f)):
                require(-0.5 < x < 0.5, f"{p}{f}[{i}]", "a relative error in (-0.5, 0.5)", x)
        for i, x in enumerate(self.hand_eye_mm):
            require(0 <= x <= 100, f"{p}hand_eye_mm[{i}]", "an error in [0, 100] mm", x)
        for i, x in enumerate(self.hand_eye_deg):
            require(0 <= x <= 45, f"{p}hand_eye_deg[{i}]", "an error in [0, 45] deg", x)
        for i, g in enumerate(self.gain):
            g.check(f"{p}gain[{i}].")
        self.scenario.check(p + "scenario.")
        self.poses.check(p + "poses.")

    @property
    def conditions(self) -> list[dict]:
        """The conditions in order (the last factor varies fastest), as plain dicts."""
        levels = [
            self.rounding,
            self.noise_px,
            self.depth_rule,
            self.gain,
            self.latency_frames,
            self.focal_error,
            self.side_error,
            self.hand_eye_mm,
            self.hand_eye_deg,
        ]
        out = []
        for r, n, d, g, lat, fe, se, hm, hd in itertools.product(*levels):
            out.append(
                dict(
                    rounding=r,
                    noise_px=n,
                    depth_rule=d,
                    gain_l0=g.l0,
                    gain_linf=g.linf,
                    gain_l0_slope=g.l0_slope,
                    latency_frames=lat,
                    focal_error=fe,
                    side_error=se,
                    hand_eye_mm=hm,
                    hand_eye_deg=hd,
                )
            )
        return out

    @property
    def n_episodes(self) -> int:
        return len(self.conditions) * self.episodes_per_condition


#: Condition columns of the episode table, in order.
CONDITION_COLUMNS = tuple(StudyConfig().conditions[0])


class Conditions(NamedTuple):
    """The condition grid as arrays (C leading), indexed by the condition id."""

    rounding: Array
    noise_px: Array
    rule: Array
    gain: Gain
    latency: Array
    focal_error: Array
    side_error: Array
    hand_eye_m: Array
    hand_eye_rad: Array


def condition_arrays(cfg: StudyConfig, dtype) -> Conditions:
    c = cfg.conditions
    col = lambda k: np.asarray([x[k] for x in c])
    f = lambda x: jnp.asarray(x, dtype)
    return Conditions(
        rounding=jnp.asarray(col("rounding"), bool),
        noise_px=f(col("noise_px")),
        rule=jnp.asarray([DEPTH_RULES.index(x["depth_rule"]) for x in c], jnp.int32),
        gain=Gain(f(col("gain_l0")), f(col("gain_linf")), f(col("gain_l0_slope"))),
        latency=jnp.asarray(col("latency_frames") == 1),
        focal_error=f(col("focal_error")),
        side_error=f(col("side_error")),
        hand_eye_m=f(col("hand_eye_mm") / 1000.0),
        hand_eye_rad=f(np.deg2rad(col("hand_eye_deg"))),
    )


def _unit(key: Array, dtype) -> Array:
    v = jax.random.normal(key, (3,), dtype)
    return v / jnp.sqrt(jnp.sum(v * v))


def sample_offsets(key: Array, poses: PoseSampling, dtype) -> tuple[Array, Array]:
    """``poses.attempts`` candidate initial poses relative to the desired camera:
    offsets (A, 3) [m] and rotation vectors (A, 3) [rad] (tilt, then roll about
    the optical axis)."""
    A = poses.attempts
    k_xy, k_z, k_axis, k_tilt, k_roll = jax.random.split(key, 5)
    xy = jax.random.uniform(k_xy, (A, 2), dtype, -poses.offset_xy_m, poses.offset_xy_m)
    z = jax.random.uniform(k_z, (A, 1), dtype, poses.offset_z_m[0], poses.offset_z_m[1])
    phi = jax.random.uniform(k_axis, (A,), dtype, -jnp.pi, jnp.pi)
    tilt = jax.random.uniform(k_tilt, (A,), dtype, 0.0, math.radians(poses.tilt_deg))
    lo, hi = (math.radians(x) for x in poses.roll_deg)
    roll = jax.random.uniform(k_roll, (A,), dtype, lo, hi)

    def rotvec(phi, tilt, roll):
        R = so3_exp(tilt * jnp.stack([jnp.cos(phi), jnp.sin(phi), jnp.zeros_like(phi)]))
        R = R @ so3_exp(jnp.stack([jnp.zeros_like(roll), jnp.zeros_like(roll), roll]))
        return R

    return jnp.concatenate([xy, z], axis=1), jax.vmap(rotvec)(phi, tilt, roll)


class EpisodeDraw(NamedTuple):
    """What an episode index decides: its condition, pose and random draws."""

    condition: Array  # () int32
    pose: Array  # () int32, index of the initial pose (shared by all conditions)
    offset: Array  # (3,) initial camera offset in the desired camera frame [m]
    R_off: Array  # (3, 3) initial camera rotation relative to the desired one
    q0: Array  # (nv,) initial joint angles (arm backend; the desired ones otherwise)
    start_ok: Array  # () bool
    R_err: Array  # (3, 3) hand-eye rotation error
    t_err: Array  # (3,) hand-eye translation error [m]
    noise_key: Array


def draw_episode(
    cfg: StudyConfig, sc: Scenario, conds: Conditions, index: Array, *, arm: bool
) -> EpisodeDraw:
    """The condition, initial pose and random draws of episode ``index`` (pure)."""
    dtype = sc.arm.q_min.dtype
    E = cfg.episodes_per_condition
    c, j = index // E, index % E
    key = jax.random.fold_in(jax.random.key(cfg.seed), j)
    k_pose, k_dir_t, k_dir_r, k_noise = jax.random.split(key, 4)
    offset, R_off, q0, ok = initial_pose(sc, k_pose, cfg.poses, arm=arm)
    R_err = so3_exp(conds.hand_eye_rad[c] * _unit(k_dir_r, dtype))
    t_err = conds.hand_eye_m[c] * _unit(k_dir_t, dtype)
    return EpisodeDraw(c.astype(jnp.int32), j.astype(jnp.int32), offset, R_off, q0, ok, R_err, t_err, k_noise)


def initial_pose(sc: Scenario, key: Array, poses: PoseSampling, *, arm: bool):
    """The first of ``poses.attempts`` candidate initial camera poses (drawn from
    ``key``) from which the four vertices are in view and, with ``arm``, that
    inverse kinematics reaches. Returns ``(offset (3,), R_off (3, 3), q0 (nv,),
    ok)`` relative to the desired camera (``q0`` is the desired configuration
    without ``arm``); ``ok`` is False when no candidate qualifies."""
    offsets, R_offs = sample_offsets(key, poses, sc.arm.q_min.dtype)
    R_s, t_s = sc.R_w_c_star, sc.t_w_c_star
    p_w = transform_points(sc.episode.R_w_o, sc.episode.t_w_o, sc.target.p_o)

    def candidate(offset, R_off):
        R_0, t_0 = R_s @ R_off, t_s + R_s @ offset
        p_c = (p_w - t_0[None, :]) @ R_0
        ok = jnp.all(in_view(sc.arm.camera, p_c))
        if arm:
            q0, ok_ik, _ = solve_ik(sc.arm, R_0, t_0, sc.q_star)
            return q0, ok & ok_ik
        return sc.q_star, ok

    q0s, oks = jax.vmap(candidate)(offsets, R_offs)
    first = jnp.argmax(oks)
    return offsets[first], R_offs[first], q0s[first], jnp.any(oks)


def _models(sc: Scenario, conds: Conditions, c: Array):
    cam = sc.arm.camera
    scale = 1.0 + conds.focal_error[c]
    cam_m = dataclasses.replace(cam, fx=cam.fx * scale, fy=cam.fy * scale)
    face = sc.target.face
    s = 1.0 + conds.side_error[c]
    return cam_m, Rectangle(face.a * s, face.b * s)


def camera_settings(s: RunConfig) -> ServoSettings:
    """The free-flying camera's loop for scenario ``s``: one step per camera
    frame, the scenario's vision law; it never stops early (the settling band
    decides)."""
    return ServoSettings(
        dt=1.0 / s.camera_rate,
        threshold=0.0,
        v_max=s.v_max,
        w_max=math.radians(s.w_max_deg),
        continuity_rate=s.continuity_rate,
        depth_method=s.depth_method,
    )


def camera_steps(s: RunConfig) -> int:
    """Camera frames of scenario ``s`` on the free-flying camera."""
    return int(math.ceil(s.duration * s.camera_rate))


def exact_images(sc: Scenario, R_w_c: Array, t_w_c: Array) -> Array:
    """The exact images (T, 4, 2) [px] (no rounding, no noise) of the target from
    the camera poses ``R_w_c`` (T, 3, 3), ``t_w_c`` (T, 3)."""
    ep = sc.episode
    p_w = transform_points(ep.R_w_o, ep.t_w_o, sc.target.p_o)
    return jax.vmap(lambda R, t: project(sc.arm.camera, (p_w - t[None, :]) @ R))(R_w_c, t_w_c)


def exact_pixel_errors(sc: Scenario, R_w_c: Array, t_w_c: Array) -> Array:
    """Largest vertex error [px] (T,) of the exact images from the camera poses."""
    uv = exact_images(sc, R_w_c, t_w_c)
    return jnp.max(jnp.sqrt(jnp.sum((uv - sc.episode.uv_star[None]) ** 2, axis=-1)), axis=-1)


def _depth_stats(z_est, z_true, valid):
    rel = jnp.abs(z_est - z_true) / z_true  # (T, 4)
    w = valid[:, None].astype(rel.dtype)
    n = jnp.maximum(jnp.sum(w) * 4, 1.0)
    rms = jnp.sqrt(jnp.sum(w * rel * rel) / n)
    mx = jnp.max(jnp.where(valid[:, None], rel, 0.0))
    first = jnp.where(valid[0], jnp.mean(rel[0]), jnp.nan)
    return rms, mx, first, jnp.sum(~valid).astype(jnp.int32)


def _common(
    d: EpisodeDraw, pixel_error, true_error, frame_dt, settle_px, z_est, z_true, z_valid, visible, v_c
):
    settled, t_settle = settling(true_error, settle_px, frame_dt)
    rms, mx, first, invalid = _depth_stats(z_est, z_true, z_valid)
    angle = jnp.arccos(jnp.clip(0.5 * (jnp.trace(d.R_off) - 1.0), -1.0, 1.0))
    return dict(
        offset_x_m=d.offset[0],
        offset_y_m=d.offset[1],
        offset_z_m=d.offset[2],
        initial_rotation_deg=jnp.degrees(angle),
        start_ok=d.start_ok,
        converged=settled & d.start_ok,
        settling_time_s=t_settle,
        initial_pixel_error_px=pixel_error[0],
        final_pixel_error_px=pixel_error[-1],
        final_true_pixel_error_px=true_error[-1],
        peak_pixel_error_px=jnp.max(pixel_error),
        left_image=jnp.any(~visible),
        initial_depth_m=jnp.mean(z_true[0]),
        depth_error_first=first,
        depth_error_rms=rms,
        depth_error_max=mx,
        depth_invalid_frames=invalid,
        peak_speed_m_s=jnp.max(jnp.sqrt(jnp.sum(v_c[:, :3] ** 2, axis=1))),
        peak_rate_deg_s=jnp.degrees(jnp.max(jnp.sqrt(jnp.sum(v_c[:, 3:] ** 2, axis=1)))),
    )


def camera_episode(cfg: StudyConfig, sc: Scenario, conds: Conditions, index: Array) -> dict:
    """Metrics of one episode on the free-flying camera (see :data:`METRIC_DOCS`)."""
    d = draw_episode(cfg, sc, conds, index, arm=False)
    c = d.condition
    cam_m, face_m = _models(sc, conds, c)
    ep = sc.episode
    episode = Episode(
        R_w_c=sc.R_w_c_star @ d.R_off,
        t_w_c=sc.t_w_c_star + sc.R_w_c_star @ d.offset,
        R_w_o=ep.R_w_o,
        t_w_o=ep.t_w_o,
        uv_star=ep.uv_star,
        z_star=ep.z_star,
        rule=conds.rule[c],
        gain=jax.tree.map(lambda x: x[c], conds.gain),
        noise_px=conds.noise_px[c],
        rounding=conds.rounding[c],
        z_const=ep.z_const,
        latency=conds.latency[c],
        camera_model=cam_m,
        face_model=face_m,
        R_c_m=d.R_err,
        t_c_m=d.t_err,
    )
    settings = camera_settings(cfg.scenario)
    r = camera_rollout(
        sc.arm.camera, sc.target, episode, d.noise_key, steps=camera_steps(cfg.scenario), settings=settings
    )
    h = r.history
    err = jnp.max(jnp.sqrt(jnp.sum((h.uv - ep.uv_star[None]) ** 2, axis=-1)), axis=-1)
    err_exact = exact_pixel_errors(sc, h.R_w_c, h.t_w_c)
    out = _common(
        d, err, err_exact, settings.dt, cfg.scenario.settle_px, h.z_est, h.z_true, h.z_valid, h.visible, h.v
    )
    nan = jnp.full((), jnp.nan, err.dtype)
    no = jnp.zeros((), bool)
    out.update(
        joint_limit=no, singular=no, peak_torque_Nm=nan, peak_torque_fraction=nan, saturation_fraction=nan
    )
    return out


def arm_episode(cfg: StudyConfig, sc: Scenario, conds: Conditions, index: Array) -> dict:
    """Metrics of one episode on the MJX arm (see :data:`METRIC_DOCS`)."""
    d = draw_episode(cfg, sc, conds, index, arm=True)
    c = d.condition
    cam_m, face_m = _models(sc, conds, c)
    arm = sc.arm
    episode = sc.episode._replace(
        q0=d.q0,
        rule=conds.rule[c],
        gain=jax.tree.map(lambda x: x[c], conds.gain),
        noise_px=conds.noise_px[c],
        rounding=conds.rounding[c],
        latency=conds.latency[c],
        camera_model=cam_m,
        face_model=face_m,
        R_f_c_model=arm.R_f_c @ d.R_err,
        t_f_c_model=arm.t_f_c + arm.R_f_c @ d.t_err,
    )
    settings = cfg.scenario.settings()
    frames = cfg.scenario.frames(arm)
    r = arm_rollout(arm, sc.target, episode, d.noise_key, frames=frames, settings=settings)
    h = r.history
    frame_dt = settings.steps_per_frame(arm.dt) * arm.dt
    out = _common(
        d,
        h.pixel_error,
        h.true_pixel_error,
        frame_dt,
        settings.settle_px,
        h.z_est,
        h.z_true,
        h.z_valid,
        h.visible,
        h.v_c,
    )
    out.update(
        joint_limit=r.joint_limit,
        singular=r.singular,
        peak_torque_Nm=jnp.max(h.tau_peak),
        peak_torque_fraction=jnp.max(h.tau_peak / arm.tau_max),
        saturation_fraction=r.saturation,
    )
    return out


def episode_metrics(cfg: StudyConfig, sc: Scenario, conds: Conditions, index: Array) -> dict:
    """Metrics (dict of scalars) of episode ``index`` on ``cfg.backend``. Pure and
    written for one episode: ``vmap`` it over indices."""
    fn = arm_episode if cfg.backend == "arm" else camera_episode
    return fn(cfg, sc, conds, index)


#: Metric columns of the episode table and their meaning (units in the names).
METRIC_DOCS = {
    "offset_x_m": "initial camera position in the desired camera frame, x (likewise y, z)",
    "offset_y_m": "see offset_x_m",
    "offset_z_m": "see offset_x_m (negative: farther from the target)",
    "initial_rotation_deg": "angle of the initial camera rotation relative to the desired one",
    "start_ok": "an initial pose was found (in view; reached by IK on the arm); if false, ignore the row",
    "converged": "start_ok and the exact image's largest vertex error |uv - uv*| ends inside the settling band"
    " (scenario.settle_px): the camera reached the desired pose, whatever the measurement noise",
    "settling_time_s": "time from which that error stays inside the band (inf if it ends outside)",
    "initial_pixel_error_px": "largest vertex error |uv - uv*| of the first measured image",
    "final_pixel_error_px": "the same, of the last measured image (rounding and noise included)",
    "final_true_pixel_error_px": "the same, of the last exact image (no rounding, no noise)",
    "peak_pixel_error_px": "largest vertex error of the measured images over the episode",
    "left_image": "a vertex left the image in some frame",
    "joint_limit": "a joint left its range (arm; always false on the camera backend)",
    "singular": "the camera Jacobian's manipulability fell below ArmSettings.w_singular (arm)",
    "initial_depth_m": "mean true depth of the four vertices in the first image",
    "depth_error_first": "mean relative depth error |z_est - z|/z of the first image (NaN if its solve was invalid)",
    "depth_error_rms": "rms relative depth error over the valid frames and four vertices",
    "depth_error_max": "largest relative depth error over the valid frames",
    "depth_invalid_frames": "frames whose depth solve was invalid (the desired depths were used)",
    "peak_speed_m_s": "largest commanded camera speed",
    "peak_rate_deg_s": "largest commanded camera angular rate",
    "peak_torque_Nm": "largest joint torque over joints and physics steps (arm; null on the camera)",
    "peak_torque_fraction": "largest |tau| / tau_max over joints (arm; null on the camera)",
    "saturation_fraction": "fraction of physics steps with a torque-saturated joint (arm; null on the camera)",
}

#: Columns that describe the episode rather than measure it.
EPISODE_DOCS = {
    "episode": "episode index: condition * episodes_per_condition + pose",
    "condition": "condition index (order of StudyConfig.conditions)",
    "pose": "initial pose index (the same pose in every condition)",
    **{k: "condition factor (see StudyConfig)" for k in CONDITION_COLUMNS},
}
