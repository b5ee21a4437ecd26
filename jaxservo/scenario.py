"""The paper's experiment on the arm (section IV-C, Figs. 5-9): its configuration,
episodes built from it, and the main job ``jaxservo run``.

A scenario places the camera at a desired pose looking at the target, teaches
the desired image there (measured like every other image: integer pixels when
``rounding`` is on), and starts the arm at rest at an initial camera pose given
relative to the desired one. Both poses are solved to joint angles by
:func:`jaxservo.arm.solve_ik`. The functions return numbers; plotting and files
are the caller's (``plots``, ``io``, ``cli``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxservo.arm import HOME_Q, Arm, load_mj_model, look_at, make_arm, solve_ik, target_face
from jaxservo.camera import Camera, in_view, project, quantize
from jaxservo.config import ConfigError, Note, Seed, require
from jaxservo.distortion import LensConfig
from jaxservo.geometry import Target
from jaxservo.ibvs import DEPTH_RULES, LEGACY_RULES, Gain, form_index, rule_pair, source_index
from jaxservo.joint_control import PIGains
from jaxservo.sim_arm import ArmEpisode, ArmRollout, ArmSettings, rollout
from jaxservo.sim_camera import Episode
from jaxservo.transforms import Pose, so3_exp, world_to_camera
from jaxservo.vision_law import LAW_FIELDS, VisionSettings


@dataclasses.dataclass(frozen=True)
class GainConfig:
    """Vision gain ``lambda(x) = (l0 - linf) exp(-l0_slope x / (l0 - linf)) + linf``;
    ``l0 = linf`` is a constant gain (the paper's P-type loop)."""

    l0: float = 0.5
    linf: float = 0.5
    l0_slope: float = 0.0

    def check(self, prefix: str = "") -> None:
        require(self.linf > 0, prefix + "linf", "a positive gain", self.linf)
        require(self.l0 >= self.linf, prefix + "l0", "a gain >= linf", self.l0)
        require(self.l0_slope >= 0, prefix + "l0_slope", "a slope >= 0", self.l0_slope)

    def gain(self) -> Gain:
        return Gain(self.l0, self.linf, self.l0_slope)


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """One arm scenario: the paper's experiment by default. Saved with its results.

    Attributes:
      target: ``square`` (the paper's 2 cm square) or ``cuboid`` (its top face).
      desired_depth: camera-to-target distance at the desired pose [m].
      desired_tilt_deg: tilt of the desired viewing direction about the target's
        x and y axes [deg]; desired_roll_deg: about the optical axis.
      initial_offset: initial camera position in the desired camera frame [m]
        (negative z: farther from the target).
      initial_rotation_deg: rotation vector of the initial camera relative to the
        desired one, in the desired camera frame [deg].
      duration: episode length [s].
      camera_rate: vision rate [Hz]; physics_dt: physics step [s].
      latency_frames: 0, or 1 for a one-frame vision latency.
      interaction: the form of ``L_hat``, one of :data:`jaxservo.INTERACTION_FORMS`
        (``paper``: the paper's ``L(s, (Z* + Z) / 2)``).
      depth_source: the depths ``Z`` in it, one of :data:`jaxservo.DEPTH_SOURCES`
        (``estimated``: the depth solver's).
      depth_rule: deprecated (one release): a legacy rule name of
        :data:`jaxservo.ibvs.LEGACY_RULES`, which sets ``interaction`` and
        ``depth_source`` to its pair (docs/model.md section 2) and is then null.
      depth_method: ``paper`` (two triplets) or ``refine`` (least squares).
      rounding, noise_px: integer pixels; Gaussian pixel noise [px].
      z_const: the ``constant`` depth source's depth [m].
      gain: the vision gain.
      kp, ki: PI gains of the six joints [N m s/rad], [N m/rad].
      v_max, w_max_deg: camera twist saturation [m/s], [deg/s].
      continuity_rate: the continuity term's rate ``mu`` [1/s] (a per-episode
        value, ``episode.mu``), or null.
      damping_max: the arm's largest damping of its camera Jacobian's inverse
        (:class:`jaxservo.ArmSettings`; the arm backend only).
      settle_px: settling band on the largest vertex pixel error [px].
      settle_dwell_s: settling dwell [s]: an episode settled when the error
        stayed inside the band for at least this long up to its end (so an
        error that only enters the band in the last frames is not settled;
        :func:`jaxservo.vision_law.settling`).
      joint_limits: enforce joint limits as constraints (not differentiable)
        instead of flagging them.
      compare_rules: also run the same episode under each rule of
        :data:`COMPARED_RULES` (one vmapped batch) and report each one's settling.
      lens: the camera's lens distortion (null: the ideal pinhole of the MJCF's
        camera). Images are projected through it, and the controller, which is
        told the same lens unless a study factor says otherwise, undistorts.
      calibration: null (the controller is told the true camera and hand-eye
        transform), or the path (from the working directory) of a
        ``calibration.yaml`` written by ``jaxservo calibrate``: the controller's
        intrinsics, lens and hand-eye transform are then the calibrated ones.
      calibration_method: which of the file's hand-eye results to use (one of
        :data:`jaxservo.calibrate.HAND_EYE_METHODS`).
      seed: PRNG seed of the pixel noise.
      dtype: float32 or float64.
    """

    target: Literal["square", "cuboid"] = "square"
    desired_depth: float = 0.30
    desired_tilt_deg: tuple[float, float] = (0.0, 0.0)
    desired_roll_deg: float = 0.0
    initial_offset: tuple[float, float, float] = (0.03, -0.02, -0.15)
    initial_rotation_deg: tuple[float, float, float] = (4.0, -6.0, 30.0)
    duration: float = 20.0
    camera_rate: float = 30.0
    physics_dt: float = 0.001
    latency_frames: int = 0
    interaction: Literal["current", "desired", "mean", "paper", "constant"] = "paper"
    depth_source: Literal["true", "estimated", "constant"] = "estimated"
    depth_rule: str | None = None
    depth_method: Literal["paper", "refine"] = "paper"
    rounding: bool = True
    noise_px: float = 0.0
    z_const: float = 0.3
    gain: GainConfig = GainConfig()
    kp: tuple[float, float, float, float, float, float] = (200.0, 200.0, 100.0, 20.0, 20.0, 20.0)
    ki: tuple[float, float, float, float, float, float] = (2000.0, 2000.0, 1000.0, 200.0, 200.0, 200.0)
    v_max: float = 0.25
    w_max_deg: float = 30.0
    continuity_rate: float | None = None
    damping_max: float = 0.05
    settle_px: float = 1.0
    settle_dwell_s: float = 0.5
    joint_limits: bool = False
    compare_rules: bool = True
    lens: LensConfig | None = None
    calibration: str | None = None
    calibration_method: Literal["TSAI", "PARK", "HORAUD", "ANDREFF", "DANIILIDIS"] = "ANDREFF"
    seed: Seed = 0
    dtype: Literal["float32", "float64"] = "float64"

    def __post_init__(self):
        if self.depth_rule in LEGACY_RULES:
            form, source = rule_pair(self.depth_rule)
            warnings.warn(
                f"config field 'depth_rule: {self.depth_rule}' is deprecated: it means"
                f" 'interaction: {form}' and 'depth_source: {source}'",
                FutureWarning,
                stacklevel=3,
            )
            object.__setattr__(self, "interaction", form)
            object.__setattr__(self, "depth_source", source)
            object.__setattr__(self, "depth_rule", None)

    def check(self, prefix: str = "") -> None:
        p = prefix
        require(
            self.depth_rule is None,
            p + "depth_rule",
            "null, or (deprecated) one of " + ", ".join(DEPTH_RULES),
            self.depth_rule,
        )
        require(
            0.05 <= self.desired_depth <= 1.0,
            p + "desired_depth",
            "a depth in [0.05, 1] m",
            self.desired_depth,
        )
        require(0 < self.duration <= 600, p + "duration", "a duration in (0, 600] s", self.duration)
        require(0 < self.physics_dt <= 0.01, p + "physics_dt", "a time step in (0, 0.01] s", self.physics_dt)
        require(
            0 < self.camera_rate <= 0.5 / self.physics_dt,
            p + "camera_rate",
            f"a rate in (0, {0.5 / self.physics_dt:g}] Hz (at most half the physics rate)",
            self.camera_rate,
        )
        require(self.latency_frames in (0, 1), p + "latency_frames", "0 or 1", self.latency_frames)
        require(self.noise_px >= 0, p + "noise_px", "a noise level >= 0 px", self.noise_px)
        require(self.z_const > 0, p + "z_const", "a positive depth [m]", self.z_const)
        for name in ("kp", "ki"):
            for i, g in enumerate(getattr(self, name)):
                require(g > 0, f"{p}{name}[{i}]", "a positive gain", g)
        require(self.v_max > 0, p + "v_max", "a positive speed [m/s]", self.v_max)
        require(self.w_max_deg > 0, p + "w_max_deg", "a positive rate [deg/s]", self.w_max_deg)
        require(
            self.continuity_rate is None or self.continuity_rate > 0,
            p + "continuity_rate",
            "a positive rate or null",
            self.continuity_rate,
        )
        require(self.damping_max >= 0, p + "damping_max", "a damping >= 0", self.damping_max)
        require(self.settle_px > 0, p + "settle_px", "a positive band [px]", self.settle_px)
        require(self.settle_dwell_s >= 0, p + "settle_dwell_s", "a dwell >= 0 s", self.settle_dwell_s)
        self.gain.check(p + "gain.")
        if self.lens is not None:
            self.lens.check(p + "lens.")
        require(
            self.calibration is None or Path(self.calibration).is_file(),
            p + "calibration",
            "null or an existing calibration.yaml (written by jaxservo calibrate)",
            self.calibration,
        )

    def vision(self, *, threshold: float = 0.0) -> VisionSettings:
        """The vision law of this scenario (both simulators)."""
        return VisionSettings(
            rate=self.camera_rate,
            threshold=threshold,
            settle_px=self.settle_px,
            settle_dwell_s=self.settle_dwell_s,
            v_max=self.v_max,
            w_max=math.radians(self.w_max_deg),
            depth_method=self.depth_method,
        )

    def settings(self) -> ArmSettings:
        """The arm's loop settings of this scenario."""
        return ArmSettings(vision=self.vision(), damping_max=self.damping_max)

    def frame_period(self, dt: float | None = None) -> float:
        """The camera frame period [s]: whole physics steps of ``dt`` (default
        ``physics_dt``, the arm's step) nearest ``1 / camera_rate``."""
        dt = self.physics_dt if dt is None else dt
        return self.settings().steps_per_frame(dt) * dt

    def frames(self, arm: Arm | None = None) -> int:
        """Camera frames in ``duration`` at the physics step of ``arm`` (default ``physics_dt``)."""
        return int(math.ceil(self.duration / self.frame_period(None if arm is None else arm.dt)))


#: The fields that define the desired and the initial camera pose (named
#: together when the pose cannot be reached or the target is not in view).
DESIRED_POSE_FIELDS = "desired_depth, desired_tilt_deg, desired_roll_deg"
INITIAL_POSE_FIELDS = "initial_offset, initial_rotation_deg"


class Scenario(NamedTuple):
    """A scenario built from a :class:`RunConfig`."""

    arm: Arm
    target: Target
    episode: ArmEpisode
    q_star: jax.Array  # (nv,) desired joint angles [rad]
    R_w_c_star: jax.Array  # desired camera pose
    t_w_c_star: jax.Array

    @property
    def T_w_c_star(self) -> Pose:
        """The desired camera pose in the world."""
        return Pose(self.R_w_c_star, self.t_w_c_star)

    @property
    def target_points_w(self) -> jax.Array:
        """The target's vertices in the world (4, 3) [m]."""
        return Pose(self.episode.R_w_o, self.episode.t_w_o) @ self.target.p_o


def camera_episode(sc: Scenario, T_w_c: Pose) -> Episode:
    """The free camera's episode of the scenario from the initial camera pose
    ``T_w_c``: the scenario's target pose and vision-law fields
    (:data:`jaxservo.vision_law.LAW_FIELDS`), the same in both simulators."""
    ep = sc.episode
    return Episode(
        R_w_c=T_w_c.R,
        t_w_c=T_w_c.t,
        R_w_o=ep.R_w_o,
        t_w_o=ep.t_w_o,
        **{f: getattr(ep, f) for f in LAW_FIELDS},
    )


#: The ``(interaction, depth_source)`` pairs ``compare_rules`` runs the
#: scenario's episode under: the six legacy rules' pairs.
COMPARED_RULES = tuple(LEGACY_RULES.values())


def rule_label(interaction: str, depth_source: str) -> str:
    """The label ``interaction/depth_source`` of a rule (tables, figures, summaries)."""
    return f"{interaction}/{depth_source}"


def _image(camera: Camera, p_w, T_w_c: Pose, rounding: bool):
    p_c = world_to_camera(T_w_c, p_w)
    uv = project(camera, p_c)
    return (quantize(uv) if rounding else uv), p_c[:, 2], bool(jnp.all(in_view(camera, p_c)))


#: :func:`jaxservo.solve_ik` compiled once per process and arm structure, shared
#: by every scenario built.
solve_ik_compiled = jax.jit(solve_ik, static_argnames=("iterations", "tol"))


@functools.partial(jax.jit, static_argnames=("frames", "settings"))
def rollout_batch(
    arm: Arm, target: Target, episodes: ArmEpisode, keys: jax.Array, *, frames: int, settings: ArmSettings
):
    """:func:`jaxservo.sim_arm.rollout` over a batch of episodes and keys (leading
    axis), compiled once per (shapes, ``frames``, ``settings``): the arm and the
    target are arguments, not constants, so every scenario of the same shapes
    shares one executable (and the persistent compilation cache)."""
    one = lambda ep, k: rollout(arm, target, ep, k, frames=frames, settings=settings)
    return jax.vmap(one)(episodes, keys)


def build_scenario(cfg: RunConfig, arm: Arm | None = None) -> Scenario:
    """The :class:`Scenario` of ``cfg``: the arm (built from the shipped MJCF unless
    ``arm`` is given), the target's vertices (object frame [m]), the episode
    (initial joint angles ``q0`` (nv,) [rad] from IK, the desired image
    ``uv_star`` (4, 2) [px] taught at the desired pose, desired depths
    ``z_star`` (4,) [m], gains, noise), the desired joint angles and camera pose
    ``(R_w_c*, t_w_c*)`` in the world. Poses that cannot be reached or from which
    the target is not in view raise :class:`ConfigError` naming the field."""
    if arm is None:
        arm = make_arm(load_mj_model(joint_limits=cfg.joint_limits, timestep=cfg.physics_dt))
    dtype = arm.q_min.dtype
    if cfg.lens is not None:
        arm = dataclasses.replace(
            arm, camera=dataclasses.replace(arm.camera, distortion=cfg.lens.distortion(dtype))
        )
    f = lambda x: jnp.asarray(x, dtype)
    idx, p_o, face = target_face(cfg.target)
    p_o = f(p_o)
    R_w_o, t_w_o = arm.R_w_o[idx], arm.t_w_o[idx]
    p_w = Pose(R_w_o, t_w_o) @ p_o
    R_s, t_s = look_at(
        t_w_o,
        R_w_o,
        f(cfg.desired_depth),
        f(np.deg2rad(cfg.desired_tilt_deg)),
        f(np.deg2rad(cfg.desired_roll_deg)),
    )
    q_star, ok, err = solve_ik_compiled(arm, R_s, t_s, f(HOME_Q))
    if not bool(ok):
        raise ConfigError(
            DESIRED_POSE_FIELDS,
            "a desired camera pose the arm reaches within its joint ranges",
            Note(f"an unreachable pose (inverse-kinematics residual {float(err):.2g})"),
        )
    uv_star, z_star, visible = _image(arm.camera, p_w, Pose(R_s, t_s), cfg.rounding)
    if not visible:
        raise ConfigError(
            DESIRED_POSE_FIELDS,
            "a desired pose from which the target's four vertices are in view",
            (cfg.desired_depth, cfg.desired_tilt_deg, cfg.desired_roll_deg),
        )
    R_off = so3_exp(f(np.deg2rad(cfg.initial_rotation_deg)))
    R_0, t_0 = R_s @ R_off, t_s + R_s @ f(cfg.initial_offset)
    # A fresh host array as the seed: a jit output's sharding would change the
    # lowered program (and its cache key) from the first call's.
    q0, ok, err = solve_ik_compiled(arm, R_0, t_0, f(np.asarray(q_star)))
    if not bool(ok):
        raise ConfigError(
            INITIAL_POSE_FIELDS,
            "an initial camera pose the arm reaches within its joint ranges",
            Note(f"an unreachable pose (inverse-kinematics residual {float(err):.2g})"),
        )
    if not _image(arm.camera, p_w, Pose(R_0, t_0), False)[2]:
        raise ConfigError(
            INITIAL_POSE_FIELDS,
            "an initial pose from which the target's four vertices are in view",
            (cfg.initial_offset, cfg.initial_rotation_deg),
        )
    episode = ArmEpisode(
        q0=q0,
        R_w_o=R_w_o,
        t_w_o=t_w_o,
        uv_star=uv_star,
        z_star=z_star,
        interaction=cfg.interaction,
        depth_source=cfg.depth_source,
        mu=None if cfg.continuity_rate is None else f(cfg.continuity_rate),
        gain=jax.tree.map(f, cfg.gain.gain()),
        pi=PIGains(f(cfg.kp), f(cfg.ki)),
        noise_px=f(cfg.noise_px),
        rounding=jnp.asarray(cfg.rounding),
        z_const=f(cfg.z_const),
        latency=jnp.asarray(cfg.latency_frames == 1),
        face_model=jax.tree.map(f, face),
        **_controller_model(cfg, arm),
    )
    return Scenario(arm, Target(p_o, jax.tree.map(f, face)), episode, q_star, R_s, t_s)


def _controller_model(cfg: RunConfig, arm: Arm) -> dict:
    """The camera and hand-eye transform the controller is told: the true ones, or
    ``cfg.calibration``'s (:func:`jaxservo.calibrate.load_calibration`)."""
    if cfg.calibration is None:
        return dict(camera_model=arm.camera, R_f_c_model=arm.R_f_c, t_f_c_model=arm.t_f_c)
    from jaxservo.calibrate import load_calibration  # I/O, and only here

    dtype = arm.q_min.dtype
    try:
        cam, R_f_c, t_f_c = load_calibration(cfg.calibration, cfg.calibration_method, dtype)
    except (OSError, KeyError, TypeError, ValueError, ConfigError) as e:
        raise ConfigError(
            "calibration", "a calibration.yaml written by jaxservo calibrate", Note(f"{cfg.calibration}: {e}")
        ) from None
    if (cam.width, cam.height) != (arm.camera.width, arm.camera.height):
        raise ConfigError(
            "calibration",
            f"a calibration of the {arm.camera.width} x {arm.camera.height} camera",
            Note(f"{cfg.calibration}: image size {cam.width} x {cam.height}"),
        )
    if R_f_c is None:  # intrinsics only: the true hand-eye transform
        R_f_c, t_f_c = arm.R_f_c, arm.t_f_c
    return dict(
        camera_model=cam, R_f_c_model=jnp.asarray(R_f_c, dtype), t_f_c_model=jnp.asarray(t_f_c, dtype)
    )


def episodes_from(sc: Scenario, offsets: jax.Array, rotations: jax.Array):
    """A batch of the scenario's episode from other initial camera poses.

    ``offsets`` (n, 3) [m] and ``rotations`` (n, 3) [rad] (rotation vectors) place
    the initial camera relative to the desired one, in the desired camera frame
    (as ``RunConfig.initial_offset`` and ``initial_rotation_deg``). Joint angles
    come from :func:`jaxservo.arm.solve_ik` (vmapped, seeded at the desired
    configuration). Returns ``(episodes, ok)``: ``ok`` (n,) says the pose was
    reached within the joint ranges and all four vertices are in view.
    """
    arm, T_s = sc.arm, sc.T_w_c_star
    p_w = sc.target_points_w

    def one(offset, rotation):
        T_0 = T_s @ Pose(so3_exp(rotation), offset)
        q0, ok, _ = solve_ik(arm, T_0.R, T_0.t, sc.q_star)
        return q0, ok & jnp.all(in_view(arm.camera, world_to_camera(T_0, p_w)))

    q0, ok = jax.vmap(one)(offsets, rotations)
    n = offsets.shape[0]
    eps = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), sc.episode)
    return eps._replace(q0=q0), ok


def velocity_settling_time(t, v_ee, *, v_tol: float = 1e-3, w_tol: float = 1e-2) -> float:
    """Time [s] from which the end-effector's speed stays below ``v_tol`` [m/s] and
    its angular speed below ``w_tol`` [rad/s] (``inf`` if it never does)."""
    moving = (np.linalg.norm(v_ee[:, :3], axis=1) > v_tol) | (np.linalg.norm(v_ee[:, 3:], axis=1) > w_tol)
    if moving[-1]:
        return math.inf
    idx = np.nonzero(moving)[0]
    return float(t[idx[-1] + 1]) if idx.size else 0.0


def summarize(r: ArmRollout, arm: Arm) -> dict:
    """The run's numbers (see ``summary.json``) from one episode's rollout (numpy)."""
    h = r.history
    rel = np.abs(h.z_est - h.z_true) / h.z_true
    tau_peak = h.tau_peak.max(axis=0)
    return {
        "final_pixel_error_px": float(r.final_pixel_error),
        "settled": bool(r.settled),
        "in_band_at_end": bool(r.in_band_at_end),
        "settling_time_s": float(r.settling_time),
        "velocity_settling_time_s": velocity_settling_time(h.t, h.v_ee),
        "initial_pixel_error_px": float(h.pixel_error[0]),
        "peak_camera_speed_m_s": float(np.linalg.norm(h.v_c[:, :3], axis=1).max()),
        "peak_camera_rate_deg_s": float(np.degrees(np.linalg.norm(h.v_c[:, 3:], axis=1).max())),
        "peak_ee_speed_m_s": float(np.linalg.norm(h.v_ee[:, :3], axis=1).max()),
        "peak_ee_rate_deg_s": float(np.degrees(np.linalg.norm(h.v_ee[:, 3:], axis=1).max())),
        "peak_torque_Nm": tau_peak.tolist(),
        "peak_torque_fraction_of_limit": (tau_peak / np.asarray(arm.tau_max)).tolist(),
        "torque_saturated_fraction": float(r.saturation),
        "depth_error": {
            "relative_rms": float(np.sqrt(np.mean(rel**2))),
            "relative_max": float(rel.max()),
            "relative_final": float(rel[-1].max()),
            "relative_p95": float(np.percentile(rel, 95)),
            "invalid_frames": int((~h.z_valid).sum()),
        },
        "flags": {
            "left_image": bool(r.left_image),
            "joint_limit": bool(r.joint_limit),
            "singular": bool(r.singular),
        },
        "min_manipulability": float(h.manipulability.min()),
    }


def run_scenario(cfg: RunConfig, progress: Callable[[str], None] = lambda s: None):
    """Run ``cfg``: returns ``(summary dict, rollout of the configured episode as
    numpy arrays)``. With ``compare_rules`` the episode runs once per depth rule
    in one vmapped batch, and ``summary["rules"]`` reports each."""
    t0 = time.perf_counter()
    sc = build_scenario(cfg)
    settings = cfg.settings()
    frames = cfg.frames(sc.arm)
    n = settings.steps_per_frame(sc.arm.dt)
    own = (cfg.interaction, cfg.depth_source)
    pairs = COMPARED_RULES + ((own,) if own not in COMPARED_RULES else ()) if cfg.compare_rules else (own,)
    rules = [rule_label(*p) for p in pairs]
    eps = jax.tree.map(lambda x: jnp.broadcast_to(x, (len(rules),) + jnp.shape(x)), sc.episode)
    eps = eps._replace(
        interaction=jnp.stack([form_index(f) for f, _ in pairs]),
        depth_source=jnp.stack([source_index(s) for _, s in pairs]),
    )
    key = jax.random.key(cfg.seed)
    keys = jax.vmap(lambda _: key)(jnp.arange(len(rules)))  # the same noise for every rule
    progress(f"compiling the rollout ({len(rules)} episode(s), {frames} frames x {n} physics steps)")
    t1 = time.perf_counter()
    compiled = rollout_batch.lower(sc.arm, sc.target, eps, keys, frames=frames, settings=settings).compile()
    t2 = time.perf_counter()
    progress(f"compiled in {t2 - t1:.1f} s; running")
    out = jax.tree.map(np.asarray, jax.block_until_ready(compiled(sc.arm, sc.target, eps, keys)))
    t3 = time.perf_counter()
    progress(f"ran {len(rules) * frames * n} physics steps in {t3 - t2:.2f} s")
    pick = lambda i: jax.tree.map(lambda x: x[i], out)
    main = pick(pairs.index(own))
    summary = {
        "scenario": {
            "camera_rate_effective_hz": 1.0 / (n * sc.arm.dt),
            "steps_per_frame": n,
            "image_size_px": [sc.arm.camera.width, sc.arm.camera.height],
            "frames": frames,
            "physics_dt_s": sc.arm.dt,
            "q0_rad": np.asarray(sc.episode.q0).tolist(),
            "q_star_rad": np.asarray(sc.q_star).tolist(),
            "uv_star_px": np.asarray(sc.episode.uv_star).tolist(),
            "z_star_m": np.asarray(sc.episode.z_star).tolist(),
        },
        **summarize(main, sc.arm),
        "paper_settling_time_s": 15.0,
        "timing_s": {"setup": t1 - t0, "compile": t2 - t1, "run": t3 - t2},
    }
    if cfg.compare_rules:
        summary["rules"] = {
            r: {
                k: v
                for k, v in summarize(pick(i), sc.arm).items()
                if k
                in (
                    "settled",
                    "in_band_at_end",
                    "settling_time_s",
                    "velocity_settling_time_s",
                    "final_pixel_error_px",
                    "flags",
                    "depth_error",
                )
            }
            for i, r in enumerate(rules)
        }
    return summary, main


def late_note(s: dict) -> str:
    """The note of a summary whose error is in the band at the end, but not for
    the dwell (``settle_dwell_s``)."""
    return (
        " (in the band only at the end: too late to tell)"
        if s.get("in_band_at_end") and not s["settled"]
        else ""
    )


def format_summary(summary: dict) -> str:
    """A short text table of a run's summary."""
    s = summary
    lines = [
        f"camera {s['scenario']['camera_rate_effective_hz']:.2f} Hz, {s['scenario']['steps_per_frame']} physics steps per frame",
        f"pixel error: {s['initial_pixel_error_px']:.1f} px -> {s['final_pixel_error_px']:.2f} px"
        f" (settled: {s['settled']}{late_note(s)}, in {s['settling_time_s']:.2f} s; end-effector at rest after"
        f" {s['velocity_settling_time_s']:.2f} s; paper: about {s['paper_settling_time_s']:.0f} s)",
        f"peak end-effector speed {s['peak_ee_speed_m_s'] * 1000:.1f} mm/s, rate {s['peak_ee_rate_deg_s']:.1f} deg/s",
        "peak torques [N m]: " + ", ".join(f"{t:.1f}" for t in s["peak_torque_Nm"]),
        f"depth error (relative): rms {s['depth_error']['relative_rms'] * 100:.3f} %,"
        f" max {s['depth_error']['relative_max'] * 100:.3f} %",
        "flags: " + ", ".join(f"{k}={v}" for k, v in s["flags"].items()),
    ]
    if "rules" in s:
        lines.append(
            f"{'rule':18s} {'settled':>8s} {'t_settle [s]':>12s} {'t_rest [s]':>11s} {'final [px]':>10s}"
        )
        for r, v in s["rules"].items():
            lines.append(
                f"{r:18s} {v['settled']!s:>8s} {v['settling_time_s']:12.2f} {v['velocity_settling_time_s']:11.2f}"
                f" {v['final_pixel_error_px']:10.2f}"
            )
    return "\n".join(lines)
