"""OpenCV (and, optionally, PoseLib) reference solvers, called one problem at a
time from NumPy.

These are the alternatives a user would reach for; tests and experiments use
them as independent oracles and as the speed baseline. Each returns depths in
the camera frame (z forward), in float64.
"""

from __future__ import annotations

import cv2
import numpy as np

P3P_FLAGS = {"P3P": cv2.SOLVEPNP_P3P, "AP3P": cv2.SOLVEPNP_AP3P}


def opencv_p3p(p_o: np.ndarray, uv: np.ndarray, K: np.ndarray, flag: str = "P3P") -> np.ndarray:
    """All solutions of ``cv2.solveP3P``: depths (k, 3) of the three object points
    ``p_o`` (3, 3) [m] seen at pixels ``uv`` (3, 2); k = 0 when it fails."""
    try:
        n, rvecs, tvecs = cv2.solveP3P(
            np.ascontiguousarray(p_o, np.float64),
            np.ascontiguousarray(uv, np.float64),
            K,
            None,
            flags=P3P_FLAGS[flag],
        )
    except cv2.error:
        return np.zeros((0, 3))
    out = []
    for r, t in zip(rvecs[:n], tvecs[:n], strict=True):
        R, _ = cv2.Rodrigues(r)
        out.append((p_o @ R.T + t.reshape(1, 3))[:, 2])
    return np.asarray(out).reshape(-1, 3)


def poselib_p3p(p_o: np.ndarray, uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """All solutions of PoseLib's ``poselib.p3p`` (Ding et al., "Revisiting the
    P3P Problem", CVPR 2023): depths (k, 3) of the three object points ``p_o``
    (3, 3) [m] seen at pixels ``uv`` (3, 2) through intrinsics ``K`` (3, 3); k = 0
    when it fails. The same contract as :func:`opencv_p3p`.

    ``poselib.p3p(x, X)`` takes unit bearing vectors ``x`` (3, 3) (it returns NaN
    poses for unnormalized rays, and no pose for other than three points) and
    returns ``CameraPose`` objects with ``p_c = R @ p_o + t``. PoseLib is an
    optional dependency (``pip install -e '.[bench]'``), imported here only."""
    try:
        import poselib
    except ImportError as e:
        raise ImportError("jaxservo.baselines.poselib_p3p needs PoseLib: pip install -e '.[bench]'") from e
    p_o = np.ascontiguousarray(p_o, np.float64)
    uv = np.asarray(uv, np.float64)
    K = np.asarray(K, np.float64)
    rays = np.empty((len(uv), 3))  # K^-1 [u, v, 1], K upper triangular
    rays[:, 1] = (uv[:, 1] - K[1, 2]) / K[1, 1]
    rays[:, 0] = (uv[:, 0] - K[0, 2] - K[0, 1] * rays[:, 1]) / K[0, 0]
    rays[:, 2] = 1.0
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    z = np.array([p_o @ pose.R[2] + pose.t[2] for pose in poselib.p3p(rays, p_o)]).reshape(-1, 3)
    return z[np.isfinite(z).all(axis=1)]


def opencv_face_from_p3p(
    p_o: np.ndarray, uv: np.ndarray, K: np.ndarray, flag: str = "P3P"
) -> tuple[np.ndarray, bool]:
    """A four-vertex face with ``cv2.solveP3P`` on vertices 1-3, the solution chosen
    by the reprojection of vertex 4 (the same rule jaxservo uses). Returns
    (depths (4,), ok)."""
    try:
        n, rvecs, tvecs = cv2.solveP3P(
            np.ascontiguousarray(p_o[:3], np.float64),
            np.ascontiguousarray(uv[:3], np.float64),
            K,
            None,
            flags=P3P_FLAGS[flag],
        )
    except cv2.error:
        n = 0
    best, best_err = None, np.inf
    for r, t in zip(rvecs[:n] if n else [], tvecs[:n] if n else [], strict=True):
        R, _ = cv2.Rodrigues(r)
        p_c = p_o @ R.T + t.reshape(1, 3)
        if np.any(p_c[:, 2] <= 0):
            continue
        uv4 = K[:2, :2] @ (p_c[3, :2] / p_c[3, 2]) + K[:2, 2]
        err = np.linalg.norm(uv4 - uv[3])
        if err < best_err:
            best, best_err = p_c[:, 2], err
    if best is None:
        return np.zeros(4), False
    return best, True


# solvePnP(SOLVEPNP_IPPE_SQUARE) wants the square's corners in this order, with
# side s: (-s/2, s/2, 0), (s/2, s/2, 0), (s/2, -s/2, 0), (-s/2, -s/2, 0). In the
# paper's labels (jaxservo.geometry) those are vertices 3, 4, 2, 1.
IPPE_ORDER = np.array([2, 3, 1, 0])


def opencv_ippe_square(side: float, uv: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, bool]:
    """``cv2.solvePnP(..., SOLVEPNP_IPPE_SQUARE)`` on a square of ``side`` [m] whose
    vertices 1-4 (paper labels) are at pixels ``uv`` (4, 2). Returns (depths (4,), ok)."""
    h = side / 2
    obj = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
    try:
        ok, r, t = cv2.solvePnP(
            obj, np.ascontiguousarray(uv[IPPE_ORDER], np.float64), K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
        )
    except cv2.error:
        return np.zeros(4), False
    if not ok:
        return np.zeros(4), False
    R, _ = cv2.Rodrigues(r)
    z = (obj @ R.T + t.reshape(1, 3))[:, 2]
    out = np.zeros(4)
    out[IPPE_ORDER] = z
    return out, bool(np.all(z > 0))
