"""Camera and hand-eye calibration from rendered views of a ChArUco board
(issue 18), as a lab would do it, against the true values used for rendering.

1. Intrinsics: the world camera ``probe`` (the eye's intrinsics, and the lens
   of :class:`LensConfig` if any, :class:`jaxservo.render.Renderer`) views the
   board (:mod:`jaxservo.scene`) from ``views`` random poses
   (:func:`sample_view_poses`); :func:`detect_charuco` finds its corners
   (``cv2.aruco.CharucoDetector``: ids make partial views usable and the
   board's orientation unambiguous); :func:`calibrate_intrinsics` runs
   ``cv2.calibrateCameraExtended`` (K, distortion, their standard deviations,
   the RMS reprojection error).
2. Hand-eye: the arm's camera ``eye`` views the fixed board at ``hand_eye.views``
   joint configurations (inverse kinematics on MuJoCo C of random looks at the
   board, :func:`hand_eye_configurations`); each board pose in the camera comes from
   ``cv2.solvePnP`` with the calibrated intrinsics and the flange pose from MuJoCo
   C's ``mj_kinematics`` (site ``flange``); ``cv2.calibrateHandEye`` with every
   method (:data:`HAND_EYE_METHODS`) gives ``T_f_c``, the camera (z forward, y
   down) in the flange frame, compared with the MJCF's (:func:`hand_eye`).

Frames: ``w`` world, ``f`` flange, ``c`` camera (OpenCV's = the paper's), ``b``
board (:mod:`jaxservo.scene`). Lengths in metres unless a name says ``mm``.
NumPy / OpenCV / OpenGL: I/O, not part of the compiled core.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from jaxservo.board_config import Board
from jaxservo.calibrate_config import HAND_EYE_METHODS, CalibrateConfig, HandEyeConfig
from jaxservo.distortion import Distortion
from jaxservo.lens_config import LensConfig


class CalibrationError(RuntimeError):
    """Too few usable views (the board was not seen often enough) to calibrate."""


#: Names of ``cv2.calibrateCameraExtended``'s first standard deviations.
INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


def _rendered_distortion(lens: LensConfig) -> Distortion | None:
    """The lens, or ``None`` if every coefficient is zero (MuJoCo's pinhole,
    rendered without resampling)."""
    return None if lens == LensConfig() else lens.distortion()


# --------------------------------------------------------------------------- geometry


def _rot(axis_angle) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(axis_angle, np.float64).reshape(3, 1))[0]


def sample_view_poses(
    cfg: CalibrateConfig, camera, R_w_b: np.ndarray, t_w_b: np.ndarray, rng: np.random.Generator
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``cfg.views`` random camera poses ``(R_w_c, t_w_c)`` looking at the board:
    its centre at depth ``U(depth_range)`` on the ray of a pixel uniform in the
    central ``centre_fraction`` of the image (``camera``: a
    :class:`jaxservo.Camera`, its pinhole ``K``), the board tilted by ``U(0,
    max_tilt)`` about a random in-plane axis and turned by ``U(-pi, pi)``."""
    w, h = cfg.board.size
    c_b = np.array([w / 2, h / 2, 0.0])
    fx, fy, cx, cy = (float(x) for x in (camera.fx, camera.fy, camera.cx, camera.cy))
    lo = 0.5 - cfg.centre_fraction / 2
    out = []
    for _ in range(cfg.views):
        z = rng.uniform(*cfg.depth_range)
        fu, fv = rng.uniform(lo, 1 - lo, size=2)
        u, v = fu * camera.width - 0.5, fv * camera.height - 0.5
        ray = np.array([(u - cx) / fx, (v - cy) / fy, 1.0])
        phi, tilt = rng.uniform(-math.pi, math.pi), rng.uniform(0, math.radians(cfg.max_tilt_deg))
        spin = rng.uniform(-math.pi, math.pi)
        R_c_b = _rot(tilt * np.array([math.cos(phi), math.sin(phi), 0.0])) @ _rot([0.0, 0.0, spin])
        t_c_b = z * ray - R_c_b @ c_b  # the board's centre at z * ray
        R_w_c = R_w_b @ R_c_b.T
        out.append((R_w_c, t_w_b - R_w_c @ t_c_b))
    return out


# --------------------------------------------------------------------------- detection


def detect_charuco(image: np.ndarray, board: Board, detector=None) -> tuple[np.ndarray, np.ndarray]:
    """ChArUco corners of an RGB or grey ``image``: ``(ids (n,) int, uv (n, 2) px)``,
    sub-pixel (``cv2.aruco.CharucoDetector``, which refines them with
    ``cornerSubPix``); ``n = 0`` if the board is not found. ``detector``: a
    ``cv2.aruco.CharucoDetector`` of ``board.opencv()`` to reuse."""
    import cv2

    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    detector = detector or cv2.aruco.CharucoDetector(board.opencv())
    corners, ids, _, _ = detector.detectBoard(grey)
    if ids is None or len(ids) == 0:
        return np.zeros((0,), int), np.zeros((0, 2))
    return ids.reshape(-1).astype(int), corners.reshape(-1, 2).astype(np.float64)


def render_board_views(
    renderer, board: Board, poses, progress: Callable[[str], None] | None = None
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Detections :func:`detect_charuco` of the probe camera's images at ``poses``
    (``(R_w_c, t_w_c)`` each), in order."""
    import cv2

    det = cv2.aruco.CharucoDetector(board.opencv())
    out = []
    for i, (R, t) in enumerate(poses):
        out.append(detect_charuco(renderer.render_at(R, t), board, det))
        if progress and ((i + 1) % 10 == 0 or i + 1 == len(poses)):
            progress(f"intrinsics: {i + 1}/{len(poses)} views rendered")
    return out


# --------------------------------------------------------------------------- intrinsics


def calibrate_intrinsics(
    detections, board: Board, image_size: tuple[int, int], *, min_corners: int = 8, fix_k3: bool = True
) -> dict:
    """``cv2.calibrateCameraExtended`` on the views with at least ``min_corners``
    corners. ``image_size = (width, height)`` [px].

    Returns a dict: ``K`` (3, 3), ``dist`` (5,) OpenCV's ``(k1, k2, p1, p2, k3)``,
    ``std`` (the standard deviations of :data:`INTRINSIC_NAMES`, by name), ``rms``
    [px], ``per_view_rms`` (n,), ``used`` (indices of the views used), and each
    used view's board pose ``R_c_b`` (n, 3, 3), ``t_c_b`` (n, 3).
    """
    import cv2

    corners = board.corners()
    used = [i for i, (ids, _) in enumerate(detections) if len(ids) >= min_corners]
    if len(used) < 3:
        raise CalibrationError(f"{len(used)} views with >= {min_corners} board corners; need 3")
    obj = [corners[detections[i][0]].astype(np.float32) for i in used]
    img = [detections[i][1].astype(np.float32).reshape(-1, 1, 2) for i in used]
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, K, dist, rvecs, tvecs, std_in, _, per_view = cv2.calibrateCameraExtended(
        obj, img, tuple(image_size), None, None, flags=flags, criteria=crit
    )
    std = std_in.reshape(-1)
    return {
        "K": K,
        "dist": dist.reshape(-1)[:5],
        "std": {n: float(std[i]) for i, n in enumerate(INTRINSIC_NAMES)},
        "rms": float(rms),
        "per_view_rms": per_view.reshape(-1),
        "used": used,
        "R_c_b": np.stack([_rot(r) for r in rvecs]),
        "t_c_b": np.stack([np.asarray(t).reshape(3) for t in tvecs]),
    }


def intrinsic_errors(result: dict, camera) -> dict:
    """Calibrated minus true values of :data:`INTRINSIC_NAMES` (``camera``: a
    :class:`jaxservo.Camera`, its distortion or zeros), and in units of OpenCV's
    standard deviations (``*_sigmas``)."""
    K, dist = result["K"], result["dist"]
    est = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *dist[:5]]
    true_dist = np.zeros(5) if camera.distortion is None else camera.distortion.to_opencv()[:5]
    true = [float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy), *true_dist]
    out = {}
    for n, e, t in zip(INTRINSIC_NAMES, est, true, strict=True):
        s = result["std"][n]
        out[n] = float(e - t)
        out[n + "_sigmas"] = float((e - t) / s) if s > 0 else 0.0
    return out


# --------------------------------------------------------------------------- hand-eye


def hand_eye_configurations(
    cfg: HandEyeConfig, m, R_w_b: np.ndarray, t_w_b: np.ndarray, board: Board, rng: np.random.Generator
) -> np.ndarray:
    """Joint angles ``(n, nq)`` [rad] at which the eye camera looks at the board's
    centre (:func:`jaxservo.arm.look_at`'s poses: random depth, tilt about the board's
    x and y, roll), by :func:`camera_ik` on MuJoCo C from :data:`jaxservo.arm.HOME_Q`;
    the poses it does not reach are dropped. ``m``: the arm's ``MjModel``."""
    from jaxservo.arm import HOME_Q

    w, h = board.size
    centre = t_w_b + R_w_b @ np.array([w / 2, h / 2, 0.0])
    n = cfg.views
    depth = rng.uniform(*cfg.depth_range, size=n)
    tilt = rng.uniform(-1, 1, size=(n, 2)) * math.radians(cfg.max_tilt_deg)
    roll = rng.uniform(-1, 1, size=n) * math.radians(cfg.max_roll_deg)
    # look_at's target frame: origin at the board's centre, +z towards the camera
    R_w_o = R_w_b @ np.diag([1.0, -1.0, -1.0])
    out = []
    for k in range(n):
        R_o_c = _rot([tilt[k, 0], tilt[k, 1], 0.0]) @ np.diag([1.0, -1.0, -1.0]) @ _rot([0.0, 0.0, roll[k]])
        t_o_c = -depth[k] * R_o_c[:, 2]
        q, ok = camera_ik(m, R_w_o @ R_o_c, centre + R_w_o @ t_o_c, np.asarray(HOME_Q))
        if ok:
            out.append(q)
    return np.asarray(out).reshape(-1, m.nq)


def camera_ik(
    m, R_w_c: np.ndarray, t_w_c: np.ndarray, q_seed: np.ndarray, *, site: str = "eye_site", iterations=100
) -> tuple[np.ndarray, bool]:
    """Joint angles ``q`` (nq,) [rad] that put the camera site (MuJoCo frame: the
    paper's camera is ``diag(1, -1, -1)`` of it) at ``(R_w_c, t_w_c)``: damped
    least squares on MuJoCo C's ``mj_jacSite`` from ``q_seed``. ``ok``: the pose
    error is below 1e-9 (m and rad) and ``q`` within the joint ranges."""
    import mujoco

    d = mujoco.MjData(m)
    sid = m.site(site).id
    R_goal = np.asarray(R_w_c, np.float64) @ np.diag([1.0, -1.0, -1.0])
    q = np.array(q_seed, np.float64)
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    err = np.ones(6)
    for _ in range(iterations):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        R = d.site_xmat[sid].reshape(3, 3)
        rvec = _log_rotation(R_goal @ R.T)
        err = np.concatenate([t_w_c - d.site_xpos[sid], rvec])
        if np.linalg.norm(err) < 1e-12:
            break
        mujoco.mj_jacSite(m, d, jacp, jacr, sid)
        J = np.concatenate([jacp, jacr])
        lam2 = 1e-8 + 1e-2 * float(err @ err)
        dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(6), err)
        q += min(1.0, 0.5 / max(np.abs(dq).max(), 1e-12)) * dq
    lo, hi = m.jnt_range[:, 0], m.jnt_range[:, 1]
    ok = bool(np.linalg.norm(err) < 1e-9 and np.all(q >= lo) and np.all(q <= hi))
    return q, ok


def _log_rotation(R: np.ndarray) -> np.ndarray:
    """The rotation vector (3,) [rad] of ``R`` (3, 3) (``cv2.Rodrigues``)."""
    import cv2

    return cv2.Rodrigues(np.asarray(R, np.float64))[0].reshape(3)


def hand_eye_truth(m, flange: str = "flange", eye: str = "eye_site") -> tuple[np.ndarray, np.ndarray]:
    """The model's ``(R_f_c, t_f_c)``: the camera (paper frame) in the flange frame."""
    import mujoco

    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    f, e = m.site(flange).id, m.site(eye).id
    R_w_f = d.site_xmat[f].reshape(3, 3)
    R_w_c = d.site_xmat[e].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
    return R_w_f.T @ R_w_c, R_w_f.T @ (d.site_xpos[e] - d.site_xpos[f])


def flange_poses(m, qs: np.ndarray, site: str = "flange") -> tuple[np.ndarray, np.ndarray]:
    """The flange site's pose ``(R_w_f (n, 3, 3), t_w_f (n, 3))`` at joint angles ``qs``
    (n, nq), by MuJoCo C's ``mj_kinematics``."""
    import mujoco

    d = mujoco.MjData(m)
    sid = m.site(site).id
    R, t = [], []
    for q in qs:
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        R.append(d.site_xmat[sid].reshape(3, 3).copy())
        t.append(d.site_xpos[sid].copy())
    return np.stack(R), np.stack(t)


def board_poses_pnp(detections, board: Board, K: np.ndarray, dist: np.ndarray, min_corners: int = 8):
    """Board poses ``(R_c_b, t_c_b)`` by ``cv2.solvePnP`` (iterative, from the IPPE
    solution) per detection, and the mask of views with at least ``min_corners``."""
    import cv2

    corners = board.corners()
    Rs, ts, ok = [], [], []
    for ids, uv in detections:
        good = len(ids) >= min_corners
        R, t = np.eye(3), np.zeros(3)
        if good:
            obj, img = corners[ids], uv.reshape(-1, 1, 2)
            good, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
            if good:
                good, rvec, tvec = cv2.solvePnP(
                    obj, img, K, dist, rvec, tvec, useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE
                )
                R, t = _rot(rvec), tvec.reshape(3)
        Rs.append(R)
        ts.append(t)
        ok.append(bool(good))
    return np.stack(Rs), np.stack(ts), np.asarray(ok)


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """The angle [deg] of ``R_a^T R_b``."""
    c = (np.trace(np.asarray(R_a).T @ np.asarray(R_b)) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def hand_eye(R_w_f, t_w_f, R_c_b, t_c_b, R_f_c_true=None, t_f_c_true=None) -> dict:
    """``cv2.calibrateHandEye`` with every method of :data:`HAND_EYE_METHODS`:
    ``{method: {"R_f_c" (3, 3), "t_f_c" (3,) [m]}}`` (the camera in the flange
    frame), plus ``translation_error_mm`` and ``rotation_error_deg`` against the
    truth when it is given. Inputs: ``n`` flange poses in the world and board poses
    in the camera."""
    import cv2

    out = {}
    for name in HAND_EYE_METHODS:
        R, t = cv2.calibrateHandEye(
            list(R_w_f), list(t_w_f), list(R_c_b), list(t_c_b), method=getattr(cv2, "CALIB_HAND_EYE_" + name)
        )
        res = {"R_f_c": np.asarray(R), "t_f_c": np.asarray(t).reshape(3)}
        if R_f_c_true is not None:
            res["translation_error_mm"] = float(1e3 * np.linalg.norm(res["t_f_c"] - np.asarray(t_f_c_true)))
            res["rotation_error_deg"] = rotation_error_deg(R, R_f_c_true)
        out[name] = res
    return out


# --------------------------------------------------------------------------- the job


def run_calibration(cfg: CalibrateConfig, progress: Callable[[str], None] | None = None) -> dict:
    """The experiment of :class:`CalibrateConfig`: a plain dict of numbers (the
    contents of ``calibration.yaml``): the calibrated and true intrinsics and
    distortion, OpenCV's standard deviations, the RMS reprojection error, the
    errors, and the hand-eye transform per method with its errors."""
    from jaxservo.render import Renderer
    from jaxservo.scene import board_model, board_pose

    say = progress or (lambda s: None)
    rng = np.random.default_rng(cfg.seed)
    board = cfg.board
    m = board_model(board)
    R_w_b, t_w_b = board_pose(m, board)
    lens = _rendered_distortion(cfg.lens)
    with Renderer(m, lens=lens, supersample=cfg.supersample) as r:
        cam = r.camera
        poses = sample_view_poses(cfg, cam, R_w_b, t_w_b, rng)
        dets = render_board_views(r, board, poses, say)
        res = calibrate_intrinsics(
            dets, board, (cam.width, cam.height), min_corners=cfg.min_corners, fix_k3=cfg.fix_k3
        )
        errors = intrinsic_errors(res, cam)
        say(f"intrinsics: {len(res['used'])}/{cfg.views} views used, RMS {res['rms']:.4f} px")
        out = {
            "intrinsics": {
                "image_size": [cam.width, cam.height],
                "views": cfg.views,
                "views_used": len(res["used"]),
                "corners": int(sum(len(dets[i][0]) for i in res["used"])),
                "rms_px": res["rms"],
                "K": res["K"].tolist(),
                "dist_coeffs": res["dist"].tolist(),
                "std": res["std"],
                "true": {
                    "K": np.asarray(cam.K, np.float64).tolist(),
                    "dist_coeffs": (np.zeros(5) if lens is None else lens.to_opencv()[:5]).tolist(),
                },
                "error": errors,
            }
        }
        if cfg.hand_eye.views:
            qs = hand_eye_configurations(cfg.hand_eye, m, R_w_b, t_w_b, board, rng)
            import cv2

            det = cv2.aruco.CharucoDetector(board.opencv())
            he_dets = [detect_charuco(r.render(q), board, det) for q in qs]
            R_c_b, t_c_b, ok = board_poses_pnp(he_dets, board, res["K"], res["dist"], cfg.min_corners)
            R_w_f, t_w_f = flange_poses(m, qs[ok])
            R_true, t_true = hand_eye_truth(m)
            say(f"hand-eye: {int(ok.sum())}/{cfg.hand_eye.views} views used")
            if ok.sum() < 3:
                raise CalibrationError(f"hand-eye: {int(ok.sum())} arm poses see the board; need 3")
            he = hand_eye(R_w_f, t_w_f, R_c_b[ok], t_c_b[ok], R_true, t_true)
            out["hand_eye"] = {
                "views": cfg.hand_eye.views,
                "views_used": int(ok.sum()),
                "methods": {
                    k: {
                        "R_f_c": v["R_f_c"].tolist(),
                        "t_f_c": v["t_f_c"].tolist(),
                        "translation_error_mm": v["translation_error_mm"],
                        "rotation_error_deg": v["rotation_error_deg"],
                    }
                    for k, v in he.items()
                },
                "true": {"R_f_c": R_true.tolist(), "t_f_c": t_true.tolist()},
            }
    return out


def load_calibration(path, method: str = "TSAI", dtype=None):
    """The controller's model from a ``calibration.yaml`` of ``jaxservo calibrate``:
    ``(camera, R_f_c (3, 3), t_f_c (3,) [m])``, the calibrated :class:`jaxservo.Camera`
    (``K``, the lens as a :class:`jaxservo.Distortion`) and the hand-eye transform of
    ``method`` (one of :data:`HAND_EYE_METHODS`; ``None, None`` if the file has no
    hand-eye result), all cast to ``dtype`` if given (else float64). For an arm episode:
    ``episode._replace(camera_model=camera, R_f_c_model=R_f_c, t_f_c_model=t_f_c)``."""
    from jaxservo.camera import Camera
    from jaxservo.config import read_yaml

    data = read_yaml(path)
    i = data["intrinsics"]
    K = np.asarray(i["K"], np.float64)
    w, h = (int(x) for x in i["image_size"])
    cam = Camera(
        K[0, 0], K[1, 1], K[0, 2], K[1, 2], w, h, distortion=Distortion.from_opencv(i["dist_coeffs"])
    )
    if dtype is not None:
        cam = cam.astype(dtype)
    if "hand_eye" not in data:
        return cam, None, None
    if method not in HAND_EYE_METHODS:
        raise ValueError(f"load_calibration: method must be one of {HAND_EYE_METHODS}, got {method!r}")
    he = data["hand_eye"]["methods"][method]
    ft = np.float64 if dtype is None else dtype
    return cam, np.asarray(he["R_f_c"], ft), np.asarray(he["t_f_c"], ft)


def format_calibration(res: dict) -> str:
    """A text summary of :func:`run_calibration`."""
    i = res["intrinsics"]
    e = i["error"]
    lines = [
        f"Intrinsics from {i['views_used']}/{i['views']} views ({i['corners']} corners),"
        f" RMS reprojection {i['rms_px']:.4f} px",
        f"{'':6} {'estimate':>14} {'true':>14} {'error':>11} {'std':>10} {'err/std':>8}",
    ]
    K, Kt = np.asarray(i["K"]), np.asarray(i["true"]["K"])
    est = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *i["dist_coeffs"]]
    true = [Kt[0, 0], Kt[1, 1], Kt[0, 2], Kt[1, 2], *i["true"]["dist_coeffs"]]
    for n, a, b in zip(INTRINSIC_NAMES, est, true, strict=True):
        lines.append(f"{n:6} {a:14.6f} {b:14.6f} {e[n]:11.2e} {i['std'][n]:10.2e} {e[n + '_sigmas']:8.2f}")
    if "hand_eye" in res:
        h = res["hand_eye"]
        lines += ["", f"Hand-eye T_flange_camera from {h['views_used']}/{h['views']} arm poses"]
        lines.append(f"{'method':12} {'t error [mm]':>13} {'R error [deg]':>14}")
        for k, v in h["methods"].items():
            lines.append(f"{k:12} {v['translation_error_mm']:13.4f} {v['rotation_error_deg']:14.5f}")
    return "\n".join(lines)
