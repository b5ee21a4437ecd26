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
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxservo._chunks import map_chunks, n_chunks, split
from jaxservo._export import kept_outputs, kept_program
from jaxservo.arm import HOME_Q, Arm, load_mj_model, look_at, make_arm, solve_ik, target_face
from jaxservo.camera import Camera, in_view, project, quantize
from jaxservo.config import ConfigError, Note
from jaxservo.geometry import Target
from jaxservo.ibvs import DEPTH_SOURCES, INTERACTION_FORMS, LEGACY_RULES
from jaxservo.joint_control import PIGains
from jaxservo.lens_config import LensConfig as LensConfig  # re-exported: its old home
from jaxservo.scenario_config import GainConfig as GainConfig  # re-exported: its old home
from jaxservo.scenario_config import RunConfig
from jaxservo.sim_arm import ArmEpisode, ArmRollout, ArmSettings, rollout
from jaxservo.sim_camera import Episode
from jaxservo.transforms import Pose, so3_exp, world_to_camera
from jaxservo.vision_law import LAW_FIELDS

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
    return (quantize(uv) if rounding else uv), p_c[:, 2], jnp.all(in_view(camera, p_c))


def _setup(arm: Arm, depth, tilt, roll, rotation, offset, q_home, solves, *, target: str, rounding: bool):
    """The numbers of :func:`build_scenario` in one program: the target's face and
    pose, the desired camera pose (:func:`jaxservo.arm.look_at`) and the initial one
    (``rotation`` (3,) [rad], ``offset`` (3,) [m] in the desired camera frame),
    both poses' inverse kinematics (a scan of two :func:`jaxservo.arm.solve_ik`
    solves, compiled once: the desired one from ``q_home``, the initial one from
    its solution), the desired image and both poses' visibility. The config's
    numbers are arguments: one program (and persistent-cache entry) for every
    scenario of the same ``target`` and ``rounding``."""
    dtype = arm.q_min.dtype
    idx, p_o, face = target_face(target)
    p_o = jnp.asarray(p_o, dtype)
    R_w_o, t_w_o = arm.R_w_o[idx], arm.t_w_o[idx]
    p_w = Pose(R_w_o, t_w_o) @ p_o
    R_s, t_s = look_at(t_w_o, R_w_o, depth, tilt, roll)
    R_0, t_0 = R_s @ so3_exp(rotation), t_s + R_s @ offset

    R, t = jnp.stack([R_s, R_0]), jnp.stack([t_s, t_0])
    nv = q_home.shape[0]

    def ik(i, c):
        q, qs, oks, errs = c
        q, ok, err = solve_ik(arm, R[i], t[i], q)
        return q, qs.at[i].set(q), oks.at[i].set(ok), errs.at[i].set(err)

    # A loop whose trip count (2, an argument) XLA cannot see: not unrolled, so the
    # solver is compiled once (a scan of two was unrolled: 2.6x the compile time).
    init = (q_home, jnp.zeros((2, nv), q_home.dtype), jnp.zeros(2, bool), jnp.zeros(2, q_home.dtype))
    _, q, ok, err = jax.lax.fori_loop(0, solves, ik, init)
    uv_star, z_star, visible = _image(arm.camera, p_w, Pose(R_s, t_s), rounding)
    visible_0 = _image(arm.camera, p_w, Pose(R_0, t_0), False)[2]
    return dict(
        p_o=p_o,
        face=jax.tree.map(lambda x: jnp.asarray(x, dtype), face),
        R_w_o=R_w_o,
        t_w_o=t_w_o,
        R_s=R_s,
        t_s=t_s,
        q=q,
        ok=ok,
        err=err,
        uv_star=uv_star,
        z_star=z_star,
        visible=jnp.stack([visible, visible_0]),
    )


@functools.cache
def setup_program():
    """:func:`_setup` jitted (made on first use, not at import): the one XLA
    program :func:`build_scenario` runs, compiled once per process and arm
    structure, shared by every scenario built."""
    return jax.jit(_setup, static_argnames=("target", "rounding"))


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


def _scenario_arm(cfg: RunConfig, arm: Arm | None) -> Arm:
    """The arm of ``cfg`` (the shipped MJCF unless ``arm`` is given), with its lens."""
    if arm is None:
        arm = make_arm(load_mj_model(joint_limits=cfg.joint_limits, timestep=cfg.physics_dt))
    if cfg.lens is not None:
        dtype = arm.q_min.dtype
        arm = dataclasses.replace(
            arm, camera=dataclasses.replace(arm.camera, distortion=cfg.lens.distortion(dtype))
        )
    return arm


def _setup_args(cfg: RunConfig, arm: Arm) -> tuple[tuple, dict]:
    """The setup program's arguments (host values) and static settings."""
    host = lambda x: np.asarray(x, arm.q_min.dtype)  # noqa: E731
    args = (
        arm,
        host(cfg.desired_depth),
        host(np.deg2rad(cfg.desired_tilt_deg)),
        host(np.deg2rad(cfg.desired_roll_deg)),
        host(np.deg2rad(cfg.initial_rotation_deg)),
        host(cfg.initial_offset),
        host(HOME_Q),
        np.int32(2),  # solves: both poses (a traced count: see _setup)
    )
    return args, dict(target=cfg.target, rounding=bool(cfg.rounding))


def build_scenario(cfg: RunConfig, arm: Arm | None = None) -> Scenario:
    """The :class:`Scenario` of ``cfg``: the arm (built from the shipped MJCF unless
    ``arm`` is given), the target's vertices (object frame [m]), the episode
    (initial joint angles ``q0`` (nv,) [rad] from IK, the desired image
    ``uv_star`` (4, 2) [px] taught at the desired pose, desired depths
    ``z_star`` (4,) [m], gains, noise), the desired joint angles and camera pose
    ``(R_w_c*, t_w_c*)`` in the world. Poses that cannot be reached or from which
    the target is not in view raise :class:`ConfigError` naming the field."""
    arm = _scenario_arm(cfg, arm)
    # Host values in and out: no eager XLA program per operation.
    args, static = _setup_args(cfg, arm)
    # Remembered for the same arguments (jaxservo._export.kept_outputs): a warm
    # process loads neither the program nor its executable.
    out = kept_outputs("setup", lambda *a: setup_program()(*a, **static), args, tuple(static.items()))
    if out is None:
        out = jax.device_get(setup_program()(*args, **static))
    if not out["ok"][0]:
        raise ConfigError(
            DESIRED_POSE_FIELDS,
            "a desired camera pose the arm reaches within its joint ranges",
            Note(f"an unreachable pose (inverse-kinematics residual {float(out['err'][0]):.2g})"),
        )
    if not out["visible"][0]:
        raise ConfigError(
            DESIRED_POSE_FIELDS,
            "a desired pose from which the target's four vertices are in view",
            (cfg.desired_depth, cfg.desired_tilt_deg, cfg.desired_roll_deg),
        )
    if not out["ok"][1]:
        raise ConfigError(
            INITIAL_POSE_FIELDS,
            "an initial camera pose the arm reaches within its joint ranges",
            Note(f"an unreachable pose (inverse-kinematics residual {float(out['err'][1]):.2g})"),
        )
    if not out["visible"][1]:
        raise ConfigError(
            INITIAL_POSE_FIELDS,
            "an initial pose from which the target's four vertices are in view",
            (cfg.initial_offset, cfg.initial_rotation_deg),
        )
    return _assemble(cfg, arm, out)


def _assemble(cfg: RunConfig, arm: Arm, out: dict) -> Scenario:
    """The :class:`Scenario` of the setup program's host results ``out``. The
    arrays kept are fresh device arrays (a jit output's sharding would change
    the lowered programs that take them, and their cache keys)."""
    dev = lambda x: jax.device_put(np.asarray(x, arm.q_min.dtype))  # noqa: E731
    face = jax.tree.map(dev, out["face"])
    episode = ArmEpisode(
        q0=dev(out["q"][1]),
        R_w_o=dev(out["R_w_o"]),
        t_w_o=dev(out["t_w_o"]),
        uv_star=dev(out["uv_star"]),
        z_star=dev(out["z_star"]),
        interaction=jax.device_put(np.int32(_index("interaction", INTERACTION_FORMS, cfg.interaction))),
        depth_source=jax.device_put(np.int32(_index("depth_source", DEPTH_SOURCES, cfg.depth_source))),
        mu=None if cfg.continuity_rate is None else dev(cfg.continuity_rate),
        gain=jax.tree.map(dev, cfg.gain.gain()),
        pi=PIGains(dev(cfg.kp), dev(cfg.ki)),
        noise_px=dev(cfg.noise_px),
        rounding=jax.device_put(np.asarray(cfg.rounding)),
        z_const=dev(cfg.z_const),
        latency=jax.device_put(np.asarray(cfg.latency_frames == 1)),
        face_model=face,
        **_controller_model(cfg, arm),
    )
    return Scenario(
        arm, Target(dev(out["p_o"]), face), episode, dev(out["q"][0]), dev(out["R_s"]), dev(out["t_s"])
    )


def _index(kind: str, names: tuple[str, ...], value) -> int:
    """:func:`jaxservo.ibvs.form_index` / ``source_index`` on the host (a Python int)."""
    if isinstance(value, str):
        if value not in names:
            raise ValueError(f"{kind} must be one of {names}, got {value!r}")
        return names.index(value)
    return int(value)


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


def _same_key_data(seed: int, n: int) -> np.ndarray:
    """The key data of ``n`` copies of ``jax.random.key(seed)`` (``jax.random.key_data``,
    a host array). With the default threefry PRNG it is ``(seed >> 32, seed &
    0xFFFFFFFF)``, made on the host (no eager XLA program)."""
    if jax.config.jax_default_prng_impl == "threefry2x32" and 0 <= seed < 2**32:
        data = np.array([seed >> 32, seed & 0xFFFFFFFF], np.uint32)
    else:
        data = np.asarray(jax.random.key_data(jax.random.key(seed)))
    return np.repeat(data[None], n, axis=0)


def _rollout_entry(arm: Arm, target: Target, eps: ArmEpisode, key_data: np.ndarray, *, frames, settings):
    """The kept program of :func:`_compiled_rollout`: ``(kind, fun, args, parts)``."""

    def fun(a, t, e, kd):
        return rollout_batch(a, t, e, jax.random.wrap_key_data(kd), frames=frames, settings=settings)

    return "rollout", fun, (arm, target, eps, key_data), (frames, settings)


def _compiled_rollout(arm: Arm, target: Target, eps: ArmEpisode, key_data: np.ndarray, *, frames, settings):
    """:func:`rollout_batch` compiled for arguments shaped as these (``key_data``:
    of the keys, :func:`_same_key_data`), as ``call(eps, key_data) -> ArmRollout``
    on a batch of that shape; through the persistent cache's traced program
    where there is one (:func:`jaxservo._export.kept_program`)."""

    run = kept_program(*_rollout_entry(arm, target, eps, key_data, frames=frames, settings=settings))
    if run is not None:
        return lambda e, kd: run(arm, target, e, kd)
    keys = jax.random.wrap_key_data(key_data)
    c = rollout_batch.lower(arm, target, eps, keys, frames=frames, settings=settings).compile()
    return lambda e, kd: c(arm, target, e, jax.random.wrap_key_data(kd))


def _rule_batch(cfg: RunConfig, sc: Scenario):
    """``(pairs, episodes, key data)``: the (interaction, depth source) pairs that
    ``cfg`` runs (the compared rules and its own, or its own alone) and their
    batch of the scenario's episode, built on the host (no eager XLA program
    per field), with the same noise for every rule."""
    own = (cfg.interaction, cfg.depth_source)
    pairs = COMPARED_RULES + ((own,) if own not in COMPARED_RULES else ()) if cfg.compare_rules else (own,)
    eps = jax.tree.map(lambda x: np.repeat(np.asarray(x)[None], len(pairs), axis=0), sc.episode)
    eps = eps._replace(
        interaction=np.array([_index("interaction", INTERACTION_FORMS, f) for f, _ in pairs], np.int32),
        depth_source=np.array([_index("depth_source", DEPTH_SOURCES, s) for _, s in pairs], np.int32),
    )
    return pairs, eps, _same_key_data(cfg.seed, len(pairs))


def prepare_run(cfg: RunConfig) -> None:
    """Trace and compile :func:`run_scenario`'s rollout program ahead of its
    setup, on a placeholder scenario of the same shapes (the setup program's
    abstract results as zeros), through :func:`jaxservo._export.kept_program`:
    ``jaxservo run`` calls it in a thread while its preflight runs the setup, so
    the rollout's tracing and XLA compile run beside the setup's, and the run
    finds the rollout's executable compiled (kept_program's per-entry lock makes
    the run wait for a compile in flight instead of starting its own). Nothing
    runs here; without a persistent cache it does nothing."""
    if not jax.config.jax_compilation_cache_dir:
        return
    arm = _scenario_arm(cfg, None)
    args, static = _setup_args(cfg, arm)
    shapes = jax.eval_shape(lambda *a: setup_program()(*a, **static), *args)
    sc = _assemble(cfg, arm, jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), shapes))
    _, eps, key_data = _rule_batch(cfg, sc)
    chunk = split((eps, key_data), n_chunks(len(key_data)))[0]
    kept_program(*_rollout_entry(arm, sc.target, *chunk, frames=cfg.frames(arm), settings=cfg.settings()))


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
    pairs, eps, key_data = _rule_batch(cfg, sc)
    rules = [rule_label(*p) for p in pairs]
    k = n_chunks(len(rules))
    progress(
        f"compiling the rollout ({len(rules)} episode(s) in {k} chunk(s) at once,"
        f" {frames} frames x {n} physics steps)"
    )
    t1 = time.perf_counter()
    stamp = {}

    def compile_chunk(chunk):
        call = _compiled_rollout(sc.arm, sc.target, *chunk, frames=frames, settings=settings)
        stamp["compiled"] = time.perf_counter()
        progress(f"compiled in {stamp['compiled'] - t1:.1f} s; running")
        return lambda c: call(*c)

    # The rules' episodes in chunks, one per core, at once (jaxservo._chunks).
    out = map_chunks(compile_chunk, (eps, key_data), workers=k)
    t2, t3 = stamp["compiled"], time.perf_counter()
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
