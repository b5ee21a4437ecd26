"""Monte Carlo sensitivity studies: the configuration and the grid of conditions
(:mod:`jaxservo.study_config`, re-exported here), and the pure, batched
function that turns episode indices into per-episode metrics.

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
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxservo.arm import solve_ik
from jaxservo.camera import in_view
from jaxservo.geometry import Rectangle
from jaxservo.ibvs import Gain
from jaxservo.scenario import RunConfig, Scenario, camera_episode
from jaxservo.sim_arm import rollout as arm_rollout
from jaxservo.sim_camera import ServoSettings
from jaxservo.sim_camera import rollout as camera_rollout
from jaxservo.study_config import (  # noqa: F401 (re-exported: their old home)
    ARM_ONLY_OUTPUTS,
    COLUMN_NAMES,
    CONDITION_COLUMNS,
    DESIGN_COLUMNS,
    DESIGN_OUTPUTS,
    FACTOR_FIELDS,
    FACTORS,
    DesignConfig,
    DesignFactors,
    Factor,
    PoseSampling,
    StudyConfig,
    design_rows,
)
from jaxservo.transforms import Pose, so3_exp, world_to_camera
from jaxservo.vision_law import settling

Array = jax.Array


def condition_arrays(cfg: StudyConfig, dtype) -> dict[str, Array]:
    """The condition grid as arrays (C leading), one per condition column: names
    as int32 indices (:data:`COLUMN_NAMES`), booleans as bool, numbers in ``dtype``."""
    rows = cfg.conditions
    out = {}
    if cfg.design is not None:  # each row's random draw (StudyConfig.pose_index)
        out["pose"] = jnp.asarray(design_rows(cfg.design)[1], jnp.int32)
    for col in CONDITION_COLUMNS:
        vals = [r[col] for r in rows]
        if col in COLUMN_NAMES:
            out[col] = jnp.asarray([COLUMN_NAMES[col].index(v) for v in vals], jnp.int32)
        elif isinstance(vals[0], bool):
            out[col] = jnp.asarray(vals, bool)
        else:
            out[col] = jnp.asarray(np.asarray(vals, np.float64), dtype)
    return out


def condition_fields(sc: Scenario, conds: dict[str, Array], c: Array) -> dict:
    """The effect of condition ``c``'s factors on the episode: the vision-law
    fields (:data:`jaxservo.vision_law.LAW_FIELDS`) they set, by keyword."""
    at = {k: v[c] for k, v in conds.items() if k in CONDITION_COLUMNS}
    cam = sc.episode.camera_model  # the controller's nominal camera (the true one, or calibrated)
    scale = 1.0 + at["focal_error"]
    face = sc.target.face
    side = 1.0 + at["side_error"]
    lens = cam.distortion  # the nominal lens (StudyConfig.base_scenario), if any
    if lens is not None:
        lens = dataclasses.replace(lens, k1=lens.k1 + at["lens_k1_error"])
    return dict(
        rounding=at["rounding"],
        noise_px=at["noise_px"],
        interaction=at["interaction"],
        depth_source=at["depth_source"],
        gain=Gain(at["gain_l0"], at["gain_linf"], at["gain_l0_slope"]),
        latency=at["latency_frames"] > 0.5,
        camera_model=dataclasses.replace(cam, fx=cam.fx * scale, fy=cam.fy * scale, distortion=lens),
        face_model=Rectangle(face.a * side, face.b * side),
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


def draw_episode(cfg: StudyConfig, sc: Scenario, conds: dict, index: Array, *, arm: bool) -> EpisodeDraw:
    """The condition, initial pose and random draws of episode ``index`` (pure)."""
    dtype = sc.arm.q_min.dtype
    E = cfg.per_condition
    c, j = index // E, index % E
    if "pose" in conds:  # a design: the row's random draw
        j = conds["pose"][c]
    key = jax.random.fold_in(jax.random.key(cfg.seed), j)
    k_pose, k_dir_t, k_dir_r, k_noise = jax.random.split(key, 4)
    offset, R_off, q0, ok = initial_pose(sc, k_pose, cfg.poses, arm=arm)
    R_err = so3_exp(jnp.deg2rad(conds["hand_eye_deg"][c]) * _unit(k_dir_r, dtype))
    t_err = conds["hand_eye_mm"][c] / 1000.0 * _unit(k_dir_t, dtype)
    return EpisodeDraw(
        condition=c.astype(jnp.int32),
        pose=j.astype(jnp.int32),
        offset=offset,
        R_off=R_off,
        q0=q0,
        start_ok=ok,
        R_err=R_err,
        t_err=t_err,
        noise_key=k_noise,
    )


def initial_pose(sc: Scenario, key: Array, poses: PoseSampling, *, arm: bool):
    """The first of ``poses.attempts`` candidate initial camera poses (drawn from
    ``key``) from which the four vertices are in view and, with ``arm``, that
    inverse kinematics reaches. Returns ``(offset (3,), R_off (3, 3), q0 (nv,),
    ok)`` relative to the desired camera (``q0`` is the desired configuration
    without ``arm``); ``ok`` is False when no candidate qualifies."""
    offsets, R_offs = sample_offsets(key, poses, sc.arm.q_min.dtype)
    p_w = sc.target_points_w

    def candidate(offset, R_off):
        T_0 = sc.T_w_c_star @ Pose(R_off, offset)
        ok = jnp.all(in_view(sc.arm.camera, world_to_camera(T_0, p_w)))
        if arm:
            q0, ok_ik, _ = solve_ik(sc.arm, T_0.R, T_0.t, sc.q_star)
            return q0, ok & ok_ik
        return sc.q_star, ok

    q0s, oks = jax.vmap(candidate)(offsets, R_offs)
    first = jnp.argmax(oks)
    return offsets[first], R_offs[first], q0s[first], jnp.any(oks)


def camera_settings(s: RunConfig) -> ServoSettings:
    """The free-flying camera's loop for scenario ``s``: one step per camera
    frame, the scenario's vision law (:meth:`RunConfig.vision`); it never stops
    early (the settling band decides)."""
    return ServoSettings(vision=s.vision(threshold=0.0))


def camera_steps(s: RunConfig) -> int:
    """Camera frames of scenario ``s`` on the free-flying camera."""
    return int(math.ceil(s.duration * s.camera_rate))


class BackendRun(NamedTuple):
    """A rollout on either backend, with its frame period [s]."""

    rollout: Any  # jaxservo.Rollout (camera) or jaxservo.ArmRollout (arm)
    frame_dt: float


def backend_rollout(
    backend: str, sc: Scenario, s: RunConfig, episode, key: Array, *, remat: bool = False, settings=None
) -> BackendRun:
    """Roll out ``episode`` (an :class:`jaxservo.Episode` on ``camera``, an
    :class:`jaxservo.ArmEpisode` on ``arm``) under scenario ``s``'s loop: the one
    path of the studies and the tuning to both simulators. Their histories
    share the per-frame names (:data:`jaxservo.vision_law.FRAME_FIELDS`).
    ``settings``: the loop settings to use instead of the scenario's (an
    :class:`jaxservo.ArmSettings` or :class:`jaxservo.ServoSettings`, e.g. with
    traced saturation limits; ``remat`` is then theirs)."""
    if backend == "arm":
        settings = s.settings()._replace(remat=remat) if settings is None else settings
        r = arm_rollout(sc.arm, sc.target, episode, key, frames=s.frames(sc.arm), settings=settings)
        return BackendRun(r, settings.steps_per_frame(sc.arm.dt) * sc.arm.dt)
    settings = camera_settings(s)._replace(remat=remat) if settings is None else settings
    r = camera_rollout(sc.arm.camera, sc.target, episode, key, steps=camera_steps(s), settings=settings)
    return BackendRun(r, settings.dt)


def backend_episode(backend: str, sc: Scenario, offset: Array, R_off: Array, q0: Array, **fields):
    """The scenario's episode on ``backend`` from the initial camera pose
    ``(R_off, offset)`` relative to the desired one (``q0`` its joint angles on
    the arm), with the vision-law ``fields`` replaced."""
    if backend == "arm":
        return sc.episode._replace(q0=q0, **fields)
    return camera_episode(sc, sc.T_w_c_star @ Pose(R_off, offset))._replace(**fields)


def _depth_stats(z_est, z_true, valid):
    rel = jnp.abs(z_est - z_true) / z_true  # (T, 4)
    w = valid[:, None].astype(rel.dtype)
    n = jnp.maximum(jnp.sum(w) * 4, 1.0)
    rms = jnp.sqrt(jnp.sum(w * rel * rel) / n)
    mx = jnp.max(jnp.where(valid[:, None], rel, 0.0))
    first = jnp.where(valid[0], jnp.mean(rel[0]), jnp.nan)
    return rms, mx, first, jnp.sum(~valid).astype(jnp.int32)


def episode_metrics(cfg: StudyConfig, sc: Scenario, conds: dict, index: Array) -> dict:
    """Metrics (dict of scalars, :data:`METRIC_DOCS`) of episode ``index`` on
    ``cfg.backend``. Pure and written for one episode: ``vmap`` it over indices."""
    arm = cfg.backend == "arm"
    d = draw_episode(cfg, sc, conds, index, arm=arm)
    fields = condition_fields(sc, conds, d.condition)
    if arm:
        # The hand-eye error is relative to the controller's nominal transform.
        R_f_c, t_f_c = sc.episode.R_f_c_model, sc.episode.t_f_c_model
        fields.update(R_f_c_model=R_f_c @ d.R_err, t_f_c_model=t_f_c + R_f_c @ d.t_err)
    else:
        fields.update(R_c_m=d.R_err, t_c_m=d.t_err)
    episode = backend_episode(cfg.backend, sc, d.offset, d.R_off, d.q0, **fields)
    r, frame_dt = backend_rollout(cfg.backend, sc, cfg.scenario, episode, d.noise_key)
    h = r.history
    st = settling(h.true_pixel_error, cfg.scenario.settle_px, frame_dt, cfg.scenario.settle_dwell_s)
    rms, mx, first, invalid = _depth_stats(h.z_est, h.z_true, h.z_valid)
    angle = jnp.arccos(jnp.clip(0.5 * (jnp.trace(d.R_off) - 1.0), -1.0, 1.0))
    nan = jnp.full((), jnp.nan, h.pixel_error.dtype)
    no = jnp.zeros((), bool)
    return dict(
        offset_x_m=d.offset[0],
        offset_y_m=d.offset[1],
        offset_z_m=d.offset[2],
        initial_rotation_deg=jnp.degrees(angle),
        start_ok=d.start_ok,
        converged=st.settled & d.start_ok,
        in_band_at_end=st.in_band_at_end & d.start_ok,
        settling_time_s=st.time,
        initial_pixel_error_px=h.pixel_error[0],
        final_pixel_error_px=h.pixel_error[-1],
        final_true_pixel_error_px=h.true_pixel_error[-1],
        peak_pixel_error_px=jnp.max(h.pixel_error),
        left_image=jnp.any(~h.visible),
        joint_limit=r.joint_limit if arm else no,
        singular=r.singular if arm else no,
        initial_depth_m=jnp.mean(h.z_true[0]),
        depth_error_first=first,
        depth_error_rms=rms,
        depth_error_max=mx,
        depth_invalid_frames=invalid,
        peak_speed_m_s=jnp.max(jnp.sqrt(jnp.sum(h.v_c[:, :3] ** 2, axis=1))),
        peak_rate_deg_s=jnp.degrees(jnp.max(jnp.sqrt(jnp.sum(h.v_c[:, 3:] ** 2, axis=1)))),
        peak_torque_Nm=jnp.max(h.tau_peak) if arm else nan,
        peak_torque_fraction=jnp.max(h.tau_peak / sc.arm.tau_max) if arm else nan,
        saturation_fraction=r.saturation if arm else nan,
    )


#: Metric columns of the episode table and their meaning (units in the names).
METRIC_DOCS = {
    "offset_x_m": "initial camera position in the desired camera frame, x (likewise y, z)",
    "offset_y_m": "see offset_x_m",
    "offset_z_m": "see offset_x_m (negative: farther from the target)",
    "initial_rotation_deg": "angle of the initial camera rotation relative to the desired one",
    "start_ok": "an initial pose was found (in view; reached by IK on the arm); if false, ignore the row",
    "converged": "start_ok and the exact image's largest vertex error |uv - uv*| stayed inside the settling band"
    " (scenario.settle_px) for at least the dwell (scenario.settle_dwell_s) up to the episode's end: the camera"
    " reached the desired pose, whatever the measurement noise",
    "in_band_at_end": "start_ok and the exact image's error is inside the band at the last frame, whether or not"
    " for the dwell; in_band_at_end & ~converged: entered the band too late to tell",
    "settling_time_s": "time from which that error stays inside the band (inf if it did not stay inside for the"
    " dwell, scenario.settle_dwell_s, up to the end)",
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
