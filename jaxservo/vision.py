"""The image in the loop (paper section IV-B): depth from detected vertices in
rendered images, and a closed-loop episode driven by them.

- :func:`run_vision_depth` places the 2 cm square at the paper's three depth
  ranges with random tilts, renders it (:mod:`jaxservo.render`), detects its
  vertices (:mod:`jaxservo.detect`) and estimates depths from triplets (1, 2, 3)
  and (1, 2, 4) (Tables VII-VIII). The same poses are also solved from the
  rounded projection (the measurement model of the batched studies) and from
  the exact projection, so the detection error and the rounding model are
  compared on the same problems.
- :func:`servo_from_images` runs one arm episode on MuJoCo C whose camera
  frames are rendered and detected; jaxservo's compiled depth estimation and
  control (:func:`jaxservo.sim_arm.arm_vision_step`) act on the detected vertices.
  The desired image is taught from a rendered image at the desired pose, as a
  real robot would be taught.

The target is the MJCF's 2 cm black square (``target_kind: square``, found by
:func:`jaxservo.detect_square`) or an ArUco / AprilTag marker of the same 2 cm
printed on it (``target_kind: marker``, :class:`MarkerTargetConfig`: the model
of :func:`jaxservo.scene.marker_target_model`, found by
:func:`jaxservo.fiducial.detect_markers`, :func:`detect_marker_target`); both
give vertices 1-4 of :func:`jaxservo.square` ``(0.02)`` in the same target frame.

Rendering and detection are NumPy / OpenGL, not JAX: these functions are the
reference against which the batched, jit-compiled studies are checked, not a
part of them.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import cv2
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxservo import fiducial
from jaxservo.arm import load_mj_model
from jaxservo.arm_c import c_camera_jacobian, c_frame_physics
from jaxservo.camera import Camera, denormalize, project, rotation_mujoco_to_camera, undistort_pixels
from jaxservo.config import ConfigError
from jaxservo.depth import two_triplet_depths
from jaxservo.detect import Detection, DetectorConfig, detect_square
from jaxservo.geometry import PlanarPoints, square
from jaxservo.joint_control import PIGains, pi_init
from jaxservo.paper import PAPER_TABLE_VIII_PERCENT
from jaxservo.render import Renderer
from jaxservo.sampling import sample_face_pose
from jaxservo.scenario import build_scenario, late_note, run_scenario
from jaxservo.scene import board_target_model, marker_target_model
from jaxservo.sensor import apply_sensor
from jaxservo.sim_arm import arm_vision_step
from jaxservo.stats import error_summary
from jaxservo.transforms import Pose, world_to_camera
from jaxservo.vision_config import (  # noqa: F401 (re-exported: their old home)
    BoardTargetConfig,
    DepthTargetKind,
    MarkerTargetConfig,
    TargetKind,
    VisionDepthConfig,
    VisionServoConfig,
)
from jaxservo.vision_law import settling, vision_init

#: The sampled face faces the camera at R_c_o = I with its normal away from it;
#: the MJCF target's normal (+z) points at the camera: turn by pi about x.
_FLIP = np.diag([1.0, -1.0, -1.0])
#: Standard deviation of the rounding error per coordinate (uniform on +-0.5 px).
ROUNDING_RMS_PX = math.sqrt(1.0 / 12.0)


# --------------------------------------------------------------------------- through a lens


class LensDetector:
    """:func:`jaxservo.detect_square` (or the detector ``detect``) for a camera
    with a lens: the image is undistorted with the camera's own model
    (``cv2.initUndistortRectifyMap``, the same ``K``), the square detected there
    (its sides are straight only there), and its vertices mapped back through
    the lens to pixels of the distorted image, which the controller undistorts
    again. For a pinhole camera it is the detector itself.

    ``detect(image, reference=None) -> Detection``: the detector (default
    :func:`jaxservo.detect_square` with ``cfg``), e.g. :func:`detect_marker_target`
    with its config bound."""

    def __init__(
        self,
        camera: Camera,
        cfg: DetectorConfig,
        detect: Callable[..., Detection] | None = None,
    ):
        self.camera, self.cfg = camera, cfg
        self._detect = (
            detect
            if detect is not None
            else (lambda im, reference=None: detect_square(im, cfg, reference=reference))
        )
        self._maps = None
        if camera.distortion is not None:
            K = np.asarray(camera.K, np.float64)
            dist = np.asarray(camera.dist_coeffs, np.float64)
            size = (camera.width, camera.height)
            self._maps = cv2.initUndistortRectifyMap(K, dist, None, K, size, cv2.CV_32FC1)
            self._pinhole = dataclasses.replace(camera, distortion=None)

    def __call__(self, image: np.ndarray, reference: np.ndarray | None = None) -> Detection:
        if self._maps is None:
            return self._detect(image, reference=reference)
        flat = cv2.remap(image, *self._maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if reference is not None:  # to pixels of the undistorted image
            xy, _ = undistort_pixels(self.camera, jnp.asarray(reference, jnp.float64))
            reference = np.asarray(denormalize(self._pinhole, xy))
        det = self._detect(flat, reference=reference)
        if not det.ok:
            return det
        xy = (det.uv - np.asarray([self.camera.cx, self.camera.cy])) / np.asarray(
            [self.camera.fx, self.camera.fy]
        )
        return det._replace(uv=np.asarray(denormalize(self.camera, jnp.asarray(xy))))


# --------------------------------------------------------------------------- the target


def detect_marker_target(
    image: np.ndarray,
    cfg: MarkerTargetConfig = MarkerTargetConfig(),  # noqa: B008 (a frozen dataclass)
    *,
    reference: np.ndarray | None = None,
) -> Detection:
    """The marker ``cfg.id`` found by :func:`jaxservo.fiducial.detect_markers` as a
    :class:`jaxservo.detect.Detection`: its refined corners in label order (the
    marker's pattern labels them: ``reference`` is not needed and not used), or
    ``ok = False``, NaN ``uv`` and a ``reason`` when the marker is not found,
    found more than once or not refined."""
    del reference  # the ID and the pattern fix the labels
    found = [d for d in fiducial.detect_markers(image, cfg.detector) if d.id == cfg.id]
    if len(found) != 1:
        what = "not found" if not found else f"found {len(found)} times"
        return Detection(
            False, np.full((4, 2), np.nan), f"marker {cfg.id} of {cfg.detector.dictionary} {what}"
        )
    d = found[0]
    if not d.ok:
        return Detection(False, np.full((4, 2), np.nan), f"marker {cfg.id}: {d.reason}")
    return Detection(True, np.asarray(d.uv, np.float64), "", "marker", np.asarray(d.line_rms_px), d.contrast)


def detect_board_target(
    image: np.ndarray,
    cfg: BoardTargetConfig = BoardTargetConfig(),  # noqa: B008 (a frozen dataclass)
    *,
    reference: np.ndarray | None = None,
) -> Detection:
    """Every corner of the board ``cfg`` (:func:`jaxservo.fiducial.detect_board`)
    as a :class:`jaxservo.detect.Detection` of ``4 M`` points in the order of
    :meth:`BoardTargetConfig.points`, or ``ok = False``, NaN ``uv`` and a
    ``reason`` naming the markers not found (the servo's feature vector needs
    them all)."""
    del reference  # the IDs and the patterns fix the labels
    board = cfg.board()
    ids = np.asarray(board.getIds()).reshape(-1)
    found = fiducial.detect_board(image, board, cfg.detector)
    uv = np.full((4 * len(ids), 2), np.nan)
    have = set()
    for k, i in enumerate(ids):
        sel = found.ids == i
        if sel.sum() == 4:
            uv[4 * k : 4 * k + 4] = found.image_points[sel][np.argsort(found.labels[sel])]
            have.add(int(i))
    missing = [int(i) for i in ids if int(i) not in have]
    if missing:
        return Detection(False, np.full_like(uv, np.nan), f"board markers {missing} not found or not refined")
    return Detection(True, uv, "", "board", np.full(4, np.nan), float("nan"))


def target_detector(
    camera: Camera,
    target_kind: str,
    detector: DetectorConfig,
    marker: MarkerTargetConfig,
    board: BoardTargetConfig | None = None,
):
    """The :class:`LensDetector` of a vision job's target on ``camera``."""
    if target_kind == "marker":
        return LensDetector(camera, detector, lambda im, reference=None: detect_marker_target(im, marker))
    if target_kind == "board":
        board = BoardTargetConfig() if board is None else board
        return LensDetector(camera, detector, lambda im, reference=None: detect_board_target(im, board))
    return LensDetector(camera, detector)


def target_model(
    target_kind: str,
    marker: MarkerTargetConfig = MarkerTargetConfig(),  # noqa: B008 (a frozen dataclass)
    board: BoardTargetConfig | None = None,
    *,
    joint_limits: bool = False,
    timestep: float | None = None,
) -> mujoco.MjModel:
    """The model a vision job renders: the shipped MJCF (``square``),
    :func:`jaxservo.scene.marker_target_model` of ``marker`` (``marker``) or
    :func:`jaxservo.scene.board_target_model` of ``board`` (``board``)."""
    if target_kind == "board":
        board = BoardTargetConfig() if board is None else board
        return board_target_model(
            board.board(), texels_per_cell=board.texels_per_cell, joint_limits=joint_limits, timestep=timestep
        )
    if target_kind == "marker":
        return marker_target_model(
            marker.detector.dictionary,
            marker.id,
            border_bits=marker.detector.border_bits,
            texels_per_cell=marker.texels_per_cell,
            joint_limits=joint_limits,
            timestep=timestep,
        )
    return load_mj_model(joint_limits=joint_limits, timestep=timestep)


def _motion_px_per_s(uv_now: np.ndarray, uv_before: np.ndarray | None, dt: float) -> np.ndarray | None:
    """The image velocity (2,) [px/s] over the exposure: the mean motion of the
    exact vertices (4, 2) since the previous frame."""
    if uv_before is None:
        return None
    return np.mean(uv_now - uv_before, axis=0) / dt


# --------------------------------------------------------------------------- depth experiment


def target_poses(cfg: VisionDepthConfig, arm, key, depth_range) -> tuple[np.ndarray, np.ndarray]:
    """``poses_per_range`` random poses ``(R_c_o (n, 3, 3), t_c_o (n, 3))`` of the
    MJCF square (normal towards the camera) in one depth range."""
    one = lambda k: sample_face_pose(  # noqa: E731
        k,
        arm.camera,
        depth_range=depth_range,
        max_tilt=math.radians(cfg.max_tilt_deg),
        centre_fraction=cfg.centre_fraction,
    )
    R, t = jax.vmap(one)(jax.random.split(key, cfg.poses_per_range))
    return np.asarray(R) @ _FLIP, np.asarray(t)


def _two_triplet_solver(camera, face):
    def solve(uv):
        r = two_triplet_depths(camera, uv, face)
        return r.result.z, r.result.valid, r.relative_difference

    return jax.jit(jax.vmap(solve))


def _depth_rows(z, valid, rel, z_true) -> dict:
    err = (z / z_true - 1)[valid]
    d = rel[valid]
    return {
        "valid_rate": float(valid.mean()),
        "depth_error": error_summary(err),
        "depth_error_mean": float(err.mean()) if err.size else float("nan"),
        "triplet_difference": {
            "vertex_1": error_summary(d[:, 0]),
            "vertex_2": error_summary(d[:, 1]),
            "max": float(d.max()) if d.size else float("nan"),
            "fraction_above_paper_max": float(np.mean(d.max(axis=1) > 0.0122)) if d.size else float("nan"),
        },
    }


def _pixel_rows(e: np.ndarray) -> dict:
    """Statistics of pixel errors ``e`` (n, 4, 2)."""
    vertex = np.linalg.norm(e, axis=-1)
    return {
        "rms_per_coordinate_px": float(np.sqrt(np.mean(e**2))) if e.size else float("nan"),
        "mean_px": e.reshape(-1, 2).mean(axis=0).tolist() if e.size else [float("nan")] * 2,
        "vertex_error_px": error_summary(vertex),
    }


def run_vision_depth(
    cfg: VisionDepthConfig,
    renderer: Renderer,
    arm,
    progress: Callable[[str], None] | None = None,
    on_image: Callable[[int, int, np.ndarray, Detection, np.ndarray], None] | None = None,
) -> dict:
    """The experiment of :class:`VisionDepthConfig` (see the module docstring).

    ``arm``: :func:`jaxservo.make_arm` of the renderer's model (its camera and
    target pose); the renderer's model must show ``cfg.target_kind``'s target
    (:func:`target_model`). ``on_image(range, pose, image, detection, uv_true)`` sees every
    rendered image. Returns a dict of numbers per depth range.
    """
    cam = arm.camera
    if cfg.lens is not None:
        cam = dataclasses.replace(cam, distortion=cfg.lens.distortion(jnp.float64))
    detect = target_detector(cam, cfg.target_kind, cfg.detector, cfg.marker)
    face = square(0.02)
    p_o = np.asarray(face.vertices(), np.float64)
    R_w_o, t_w_o = np.asarray(arm.R_w_o[0], np.float64), np.asarray(arm.t_w_o[0], np.float64)
    solve = _two_triplet_solver(cam, face)
    key = jax.random.PRNGKey(cfg.seed)
    out = []
    for e, (lo, hi) in enumerate(cfg.depth_ranges):
        R_c_o, t_c_o = target_poses(cfg, arm, jax.random.fold_in(key, e), (lo, hi))
        p_c = np.einsum("nij,kj->nki", R_c_o, p_o) + t_c_o[:, None, :]
        uv_true = np.asarray(jax.vmap(lambda p: project(cam, p))(jnp.asarray(p_c)))
        det_uv = np.full_like(uv_true, np.nan)
        ok = np.zeros(len(p_c), bool)
        reasons: dict[str, int] = {}
        t0 = time.perf_counter()
        for i in range(len(p_c)):
            R_w_c = R_w_o @ R_c_o[i].T
            image = renderer.render_at(R_w_c, t_w_o - R_w_c @ t_c_o[i])
            image = apply_sensor(image, cfg.sensor, frame=e * len(p_c) + i)
            det = detect(image)
            ok[i] = det.ok
            if det.ok:
                det_uv[i] = det.uv
            else:
                reasons[det.reason] = reasons.get(det.reason, 0) + 1
            if on_image is not None:
                on_image(e, i, image, det, uv_true[i])
            if progress and ((i + 1) % 50 == 0 or i + 1 == len(p_c)):
                rate = (i + 1) / (time.perf_counter() - t0)
                progress(
                    f"range {e + 1}/{len(cfg.depth_ranges)} [{lo}, {hi}] m: {i + 1}/{len(p_c)} images, {rate:.0f}/s"
                )
        z_true = p_c[..., 2]
        rounded = np.round(uv_true)
        rows = {}
        for name, uv in (("detected", det_uv[ok]), ("rounded", rounded[ok]), ("exact", uv_true[ok])):
            z, valid, rel = (np.asarray(x) for x in solve(jnp.asarray(uv)))
            rows[name] = _depth_rows(z, valid, rel, z_true[ok])
        det_err = det_uv[ok] - uv_true[ok]
        rnd_err = rounded[ok] - uv_true[ok]
        det_px, rnd_px = _pixel_rows(det_err), _pixel_rows(rnd_err)
        ratio = lambda a, b: a / b if b > 0 else float("inf")  # noqa: E731
        out.append(
            {
                "depth_range": [lo, hi],
                "poses": int(len(p_c)),
                "detected": int(ok.sum()),
                "failures": reasons,
                "pixel_error": {
                    "detection": det_px,
                    "rounding_model": rnd_px,
                    "rounding_over_detection_rms": ratio(
                        rnd_px["rms_per_coordinate_px"], det_px["rms_per_coordinate_px"]
                    ),
                },
                "depth": rows,
                "rounding_over_detection_depth_rms": ratio(
                    rows["rounded"]["depth_error"].get("rms", float("nan")),
                    rows["detected"]["depth_error"].get("rms", float("nan")),
                ),
                "rounding_over_detection_triplet_difference_median": ratio(
                    rows["rounded"]["triplet_difference"]["vertex_1"].get("median", float("nan")),
                    rows["detected"]["triplet_difference"]["vertex_1"].get("median", float("nan")),
                ),
            }
        )
    return {"experiments": out, "paper_table_viii_percent": PAPER_TABLE_VIII_PERCENT}


def format_vision_depth(res: dict) -> str:
    """Text tables of :func:`run_vision_depth`."""
    lines = [
        "Vertex detection in rendered images against the projected truth (pixels)",
        "",
        f"{'range [m]':13} {'found':>9} | {'det rms/coord':>13} {'bias u, v':>15} {'p99':>6} {'max':>6}"
        f" | {'round rms':>9} {'max':>6} | {'round/det':>9}",
    ]
    lines.append("-" * len(lines[-1]))
    for ex in res["experiments"]:
        d, r = ex["pixel_error"]["detection"], ex["pixel_error"]["rounding_model"]
        lo, hi = ex["depth_range"]
        lines.append(
            f"[{lo:.2f}, {hi:.2f}]  {ex['detected']:>4}/{ex['poses']:<4} | {d['rms_per_coordinate_px']:13.4f}"
            f" {d['mean_px'][0]:+7.4f},{d['mean_px'][1]:+7.4f} {d['vertex_error_px'].get('p99', float('nan')):6.3f}"
            f" {d['vertex_error_px'].get('max', float('nan')):6.3f} | {r['rms_per_coordinate_px']:9.4f}"
            f" {r['vertex_error_px'].get('max', float('nan')):6.3f} | {ex['pixel_error']['rounding_over_detection_rms']:9.1f}"
        )
    lines += [
        "",
        "Depth from triplets (1,2,3) and (1,2,4) (relative, %): detected vertices, the rounding model, exact pixels",
        "",
        f"{'range [m]':13} {'input':9} | {'valid':>6} {'rms':>7} {'bias':>7} {'max':>7} | {'diff v1 med':>11}"
        f" {'v2 med':>7} {'max':>7} {'>1.22%':>7}",
    ]
    lines.append("-" * len(lines[-1]))
    for ex in res["experiments"]:
        lo, hi = ex["depth_range"]
        for name in ("detected", "rounded", "exact"):
            row = ex["depth"][name]
            de, td = row["depth_error"], row["triplet_difference"]
            lines.append(
                f"[{lo:.2f}, {hi:.2f}]  {name:9} | {100 * row['valid_rate']:5.1f}% {100 * de.get('rms', float('nan')):7.4f}"
                f" {100 * row['depth_error_mean']:+7.4f} {100 * de.get('max', float('nan')):7.4f} |"
                f" {100 * td['vertex_1'].get('median', float('nan')):11.4f} {100 * td['vertex_2'].get('median', float('nan')):7.4f}"
                f" {100 * td['max']:7.4f} {100 * td['fraction_above_paper_max']:6.1f}%"
            )
    pv = res["paper_table_viii_percent"]
    lines.append(f"paper Table VIII, vertex 1: {pv['vertex_1']} %, vertex 2: {pv['vertex_2']} % (max 1.22 %)")
    return "\n".join(lines)


# --------------------------------------------------------------------------- closed loop


class _Compiled:
    """The jaxservo vision functions the image loop calls, compiled once per process."""

    first = staticmethod(jax.jit(vision_init, static_argnames="settings"))
    step = staticmethod(jax.jit(arm_vision_step, static_argnames=("settings", "frame_dt")))


def _c_camera_pose(d, site: int) -> Pose:
    R_mj = d.site_xmat[site].reshape(3, 3)
    return Pose(np.asarray(rotation_mujoco_to_camera(jnp.asarray(R_mj))), d.site_xpos[site].copy())


def servo_from_images(
    cfg: VisionServoConfig,
    renderer: Renderer,
    progress: Callable[[str], None] | None = None,
    on_frame: Callable[[int, np.ndarray, Detection, np.ndarray], None] | None = None,
) -> tuple[dict, dict]:
    """Run the episode of ``cfg.scenario`` with rendered, detected images.

    ``renderer`` must render the model of the scenario (the shipped MJCF, or
    :func:`target_model` of ``cfg.target_kind``).
    ``on_frame(k, image, detection, uv_star)`` sees every camera frame.
    Returns ``(summary, history)``: the summary's numbers and per-frame NumPy
    arrays (``t``, ``uv`` detected, ``uv_exact`` projected truth, ``detected``,
    ``pixel_error``, ``true_pixel_error``, ``q``, ``v_c``, ``z_est``, ``z_true``).
    A frame whose detection fails stops the arm (zero joint-velocity reference)
    and is counted; a failed first or desired image raises :class:`ConfigError`.
    """
    sc_cfg = cfg.scenario
    sc = build_scenario(sc_cfg)
    arm, episode = sc.arm, sc.episode
    m = load_mj_model(joint_limits=sc_cfg.joint_limits, timestep=sc_cfg.physics_dt)
    settings = sc_cfg.settings()
    n = settings.steps_per_frame(arm.dt)
    frame_dt = n * arm.dt
    frames = sc_cfg.frames(arm)
    board = cfg.target_kind == "board"
    p_o = jnp.asarray(cfg.board.points()) if board else sc.target.p_o
    p_w = np.asarray(Pose(episode.R_w_o, episode.t_w_o) @ p_o)
    d = mujoco.MjData(m)
    eye = arm.eye_site

    def true_points():
        """Kinematics of ``d`` (for the Jacobian too) and the target's points in the true camera frame (n, 3)."""
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        return np.asarray(world_to_camera(_c_camera_pose(d, eye), jnp.asarray(p_w)))

    detect = target_detector(episode.camera_model, cfg.target_kind, cfg.detector, cfg.marker, cfg.board)
    sensed = [0]  # frames through the sensor so far (each its own noise)

    def sense(image, motion=None):
        sensed[0] += 1
        return apply_sensor(image, cfg.sensor, frame=sensed[0] - 1, motion_px_per_s=motion)

    def view(q, reference):
        d.qpos[:] = q
        p_c = true_points()
        image = sense(renderer.render(d.qpos))
        return image, detect(image, reference=reference), p_c

    q_star = np.asarray(sc.q_star, np.float64)
    image, det_star, p_c_star = view(q_star, np.asarray(episode.uv_star))
    if not det_star.ok:
        raise ConfigError(
            "scenario.desired_depth",
            f"a desired view in which the {cfg.target_kind} is detected",
            det_star.reason,
        )
    uv_star_projected = np.asarray(episode.uv_star)
    if board:  # the board's points, their true desired depths and projection
        episode = episode._replace(face_model=PlanarPoints(p_o), z_star=jnp.asarray(p_c_star[:, 2]))
        uv_star_projected = np.asarray(project(episode.camera_model, jnp.asarray(p_c_star)))
        if sc_cfg.rounding:
            uv_star_projected = np.round(uv_star_projected)
    episode = episode._replace(uv_star=jnp.asarray(det_star.uv))

    q0 = np.asarray(episode.q0, np.float64)
    d.qvel[:] = 0.0
    image, det, p_c = view(q0, None)
    if not det.ok:
        raise ConfigError(
            "scenario.initial_offset",
            f"an initial view in which the {cfg.target_kind} is detected",
            det.reason,
        )
    state = _Compiled.first(episode, settings.vision, jnp.asarray(det.uv), jnp.asarray(p_c[:, 2]))
    gains = PIGains(np.asarray(episode.pi.kp), np.asarray(episode.pi.ki))
    pi = pi_init(m.nv, np.float64, xp=np)
    tau_max = np.asarray(arm.tau_max)
    R_f_c, t_f_c = np.asarray(episode.R_f_c_model), np.asarray(episode.t_f_c_model)
    cam = arm.camera
    hist = {k: [] for k in ("t", "uv", "uv_exact", "detected", "q", "v_c", "z_est", "z_true")}
    uv_prev = det.uv
    uv_exact_prev = None
    t0 = time.perf_counter()
    timing = {"render": 0.0, "detect": 0.0, "control": 0.0, "physics": 0.0}
    for k in range(frames):
        p_c = true_points()
        uv_exact = np.asarray(project(cam, jnp.asarray(p_c)))
        ta = time.perf_counter()
        image = sense(renderer.render(d.qpos), _motion_px_per_s(uv_exact, uv_exact_prev, frame_dt))
        uv_exact_prev = uv_exact
        tb = time.perf_counter()
        det = detect(image, reference=uv_prev)
        tc = time.perf_counter()
        if det.ok:
            J_c = c_camera_jacobian(m, d, arm.flange_site, arm.flange_body, R_f_c, t_f_c)
            qd_ref, _, out, state = _Compiled.step(
                episode, settings, state, jnp.asarray(det.uv), jnp.asarray(p_c[:, 2]), J_c, frame_dt
            )
            qd_ref, v_c, z_est = np.asarray(qd_ref), np.asarray(out.v_c), np.asarray(out.z_est)
            uv_prev = det.uv
        else:
            qd_ref, v_c, z_est = np.zeros(m.nv), np.zeros(6), np.full(len(p_w), np.nan)
        td = time.perf_counter()
        for name, v in (
            ("t", k * frame_dt),
            ("uv", det.uv),
            ("uv_exact", uv_exact),
            ("detected", det.ok),
            ("q", d.qpos.copy()),
            ("v_c", v_c),
            ("z_est", z_est),
            ("z_true", p_c[:, 2]),
        ):
            hist[name].append(v)
        if on_frame is not None:
            on_frame(k, image, det, np.asarray(episode.uv_star))
        pi = c_frame_physics(m, d, gains, pi, qd_ref, tau_max, n)
        te = time.perf_counter()
        for name, dt in (
            ("render", tb - ta),
            ("detect", tc - tb),
            ("control", td - tc),
            ("physics", te - td),
        ):
            timing[name] += dt
        if progress and ((k + 1) % 60 == 0 or k + 1 == frames):
            progress(f"frame {k + 1}/{frames}, {(k + 1) / (time.perf_counter() - t0):.1f} frames/s")
    h = {k: np.asarray(v) for k, v in hist.items()}
    uv_star = np.asarray(episode.uv_star)
    h["pixel_error"] = np.where(
        h["detected"], np.linalg.norm(h["uv"] - uv_star, axis=-1).max(axis=-1), np.inf
    )
    h["true_pixel_error"] = np.linalg.norm(h["uv_exact"] - uv_star, axis=-1).max(axis=-1)
    st = settling(
        jnp.asarray(h["pixel_error"]), settings.vision.settle_px, frame_dt, settings.vision.settle_dwell_s
    )
    det_err = (h["uv"] - h["uv_exact"])[h["detected"]]
    summary = {
        "frames": frames,
        "frame_dt_s": frame_dt,
        "detection_failures": int((~h["detected"]).sum()),
        "desired_image": {
            "detected_px": uv_star.tolist(),
            "projected_px": uv_star_projected.tolist() if not sc_cfg.rounding else None,
            "rounded_projection_px": uv_star_projected.tolist() if sc_cfg.rounding else None,
            "detected_minus_projection_max_px": float(np.abs(uv_star - uv_star_projected).max()),
        },
        "initial_pixel_error_px": float(h["pixel_error"][0]),
        "final_pixel_error_px": float(h["pixel_error"][-1]),
        "final_true_pixel_error_px": float(h["true_pixel_error"][-1]),
        "settled": bool(st.settled),
        "in_band_at_end": bool(st.in_band_at_end),
        "settling_time_s": float(st.time),
        "detection_error_px": {
            "rms_per_coordinate": float(np.sqrt(np.mean(det_err**2))) if det_err.size else float("nan"),
            "max_vertex": float(np.linalg.norm(det_err, axis=-1).max()) if det_err.size else float("nan"),
        },
        "timing_s": {**timing, "total": time.perf_counter() - t0},
    }
    return summary, h


def compare_with_mjx(cfg: VisionServoConfig, summary: dict, h: dict, progress=None):
    """The scenario's batched MJX rollout beside the image loop, twice: with the
    scenario's measurement model (rounding and noise as configured: the
    studies' model of the image) and with exact projections. For each: settling,
    final errors and the largest differences of the image and joint
    trajectories. Returns ``(numbers by run, ArmHistory by run as NumPy
    arrays)``; the runs are ``configured`` and ``exact``."""
    runs = {
        "configured": cfg.scenario,
        "exact": dataclasses.replace(cfg.scenario, rounding=False, noise_px=0.0),
    }
    out, histories = {}, {}
    for name, sc_cfg in runs.items():
        mjx_summary, main = run_scenario(sc_cfg, progress or (lambda s: None))
        mh = histories[name] = main.history
        k = min(len(mh.t), len(h["t"]))
        ok = h["detected"][:k]
        d_uv = np.linalg.norm(h["uv"][:k][ok] - mh.uv[:k][ok], axis=-1).max(axis=-1)
        d_exact = np.linalg.norm(h["uv_exact"][:k] - mh.uv_exact[:k], axis=-1).max(axis=-1)
        out[name] = {
            "rounding": sc_cfg.rounding,
            "noise_px": sc_cfg.noise_px,
            "mjx_settled": mjx_summary["settled"],
            "mjx_settling_time_s": mjx_summary["settling_time_s"],
            "settling_time_difference_s": summary["settling_time_s"] - mjx_summary["settling_time_s"],
            "mjx_final_pixel_error_px": mjx_summary["final_pixel_error_px"],
            "mjx_final_true_pixel_error_px": float(mh.true_pixel_error[-1]),
            "max_image_difference_px": float(d_exact.max()),
            "max_measured_image_difference_px": float(d_uv.max()) if d_uv.size else float("nan"),
            "max_joint_difference_rad": float(np.abs(h["q"][:k] - mh.q[:k]).max()),
            "final_joint_difference_rad": float(np.abs(h["q"][k - 1] - mh.q[k - 1]).max()),
        }
    return out, histories


def format_servo(summary: dict) -> str:
    """A short text summary of :func:`servo_from_images` (and the MJX comparison)."""
    s = summary
    lines = [
        f"image loop: {s['frames']} frames, {s['detection_failures']} failed detections;"
        f" detection error rms {s['detection_error_px']['rms_per_coordinate']:.3f} px per coordinate,"
        f" max {s['detection_error_px']['max_vertex']:.3f} px",
        f"desired image taught from a rendered image: {s['desired_image']['detected_minus_projection_max_px']:.3f} px"
        " from the projection used by the MJX run at most",
        f"pixel error {s['initial_pixel_error_px']:.1f} px -> {s['final_pixel_error_px']:.3f} px (true image:"
        f" {s['final_true_pixel_error_px']:.3f} px); settled: {s['settled']}{late_note(s)}, in {s['settling_time_s']:.2f} s",
        "time: " + ", ".join(f"{k} {v:.1f} s" for k, v in s["timing_s"].items()),
    ]
    for c in s.get("mjx", {}).values():
        model = ("rounded" if c["rounding"] else "exact") + " projections"
        if c["noise_px"]:
            model += f", noise {c['noise_px']} px"
        lines += [
            f"batched MJX run ({model}):"
            f" settled {c['mjx_settled']} in {c['mjx_settling_time_s']:.2f} s (images {c['settling_time_difference_s']:+.2f} s),"
            f" final {c['mjx_final_pixel_error_px']:.3f} px measured, {c['mjx_final_true_pixel_error_px']:.3f} px true",
            f"  largest differences, images against it: true image {c['max_image_difference_px']:.2f} px,"
            f" measured {c['max_measured_image_difference_px']:.2f} px, joints {c['max_joint_difference_rad']:.2e} rad"
            f" (final {c['final_joint_difference_rad']:.2e} rad)",
        ]
    return "\n".join(lines)
