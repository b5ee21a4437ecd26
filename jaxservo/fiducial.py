"""Fiducial targets: ArUco and AprilTag markers and marker boards, detected with
OpenCV's ``cv2.aruco`` and refined to sub-pixel by the square's edge fit
(:mod:`jaxservo.detect`). NumPy and OpenCV, no JAX (docs/fiducials.md).

Pixels follow :mod:`jaxservo.camera`: the centre of the top-left pixel is
(0, 0), ``u`` to the right, ``v`` down; pixel ``(u, v)`` is ``image[v, u]``.

**Labels.** OpenCV lists a marker's corners clockwise in an image of its front,
starting at the marker's top-left corner: ``c0`` top-left, ``c1`` top-right,
``c2`` bottom-right, ``c3`` bottom-left (the marker as printed). jaxservo's
labels (:func:`jaxservo.square`: 1 a corner, 2 and 3 its neighbours, 4
opposite; seen from the front the cycle 1 -> 2 -> 4 -> 3 has a negative
shoelace sum in ``(u, v)``) are

    vertex 1 = c0 (top-left), 2 = c3 (bottom-left), 3 = c1 (top-right),
    4 = c2 (bottom-right),

i.e. ``uv = corners[OPENCV_TO_LABEL]`` with :data:`OPENCV_TO_LABEL` = (0, 3, 1,
2). The marker's object frame (:func:`marker_points`) is then the square's:
origin at the marker's centre, ``x`` down the printed marker (c0 -> c3), ``y``
to its right (c0 -> c1), ``z = x cross y`` out of the printed face, towards a
viewer in front of it. OpenCV's single-marker frame (``x`` right, ``y`` up,
``z`` out) maps to it by ``(x, y, z) -> (-y, x, z)``; OpenCV's board frame
(``x`` right, ``y`` down, ``z`` into the board, origin at the top-left corner of
the first marker) by ``(x, y, z) -> (y, x, -z)`` (:func:`board_points`).

**Refinement** (:func:`detect_markers`). OpenCV finds the markers and their
corners (its contour polygon, or its own refinement, ``opencv_refinement``);
each side of the marker's outer black border is then measured as the square's
are: profiles across the edge (bilinear), normalized between an inside and an
outside level, the edge where the area under the profile says, a total-least-
squares line per side, adjacent lines intersected. Two things differ, because
the marker's inside is not uniform:

- the inside level is the median grey level at the marker's *deepest black*
  points: the points of the marker's known bit pattern (its dictionary and ID,
  border included) farthest from any white cell or the white outside
  (``cv2.distanceTransform`` on the pattern), mapped into the image through
  the homography of the current corners; never the centre, which may be white;
- inside the edge, the profile stops :data:`_WHITE_SIGMAS` blur sigmas short of
  the border's inner rim (one cell in, where a white data cell may start), and
  the cut is corrected for the tail left out (``detect._untruncate``); outside
  it stops as many sigmas short of the end of ``quiet_zone`` (the white margin
  around the marker), and the white level is the median of the profiles'
  outer ends, as the square's.

The blur's sigma is measured on the outer halves of the profiles
(:func:`jaxservo.detect.edge_lines` with ``width="outer"``: the inner half
may see a white cell) and the band widened
until it stops growing, as :func:`jaxservo.detect_square` does. A marker that
fails (too small, too little contrast, crooked edges, partly outside the image,
a black border thinner than 3 sigmas or a quiet zone narrower than 5.5 sigmas of
the measured blur) has ``ok = False``, NaN corners and a ``reason``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import cv2
import numpy as np

from jaxservo import detect
from jaxservo.fiducial_config import DICTIONARIES, OPENCV_REFINEMENTS
from jaxservo.fiducial_config import FiducialConfig as FiducialConfig  # re-exported: its old home
from jaxservo.geometry import Rectangle, square

#: Index of OpenCV's corner (c0 top-left, c1 top-right, c2 bottom-right, c3
#: bottom-left) for each of jaxservo's vertices 1-4: ``uv = corners[OPENCV_TO_LABEL]``.
OPENCV_TO_LABEL = (0, 3, 1, 2)

#: OpenCV's corner refinements, by :attr:`FiducialConfig.opencv_refinement`.
_OPENCV_REFINEMENT = {n: getattr(cv2.aruco, f"CORNER_REFINE_{n.upper()}") for n in OPENCV_REFINEMENTS}

#: The profile reaches this many blur sigmas plus a pixel beyond the edge (the square's).
_BAND_SIGMAS = detect._BAND_SIGMAS
#: Inside, the profile stops this many blur sigmas before the border's inner rim
#: (one cell in from the edge), where a white data cell's light is below 0.6 %
#: of the contrast; outside, as many before the end of the quiet zone.
_WHITE_SIGMAS = 2.5
#: The profile must reach at least this many blur sigmas outside the edge, where
#: the blurred edge is within 0.13 % of the white level (its median there).
_LEVEL_SIGMAS = 3.0
#: A marker whose black border is thinner than this many blur sigmas is refused:
#: its inner rim's white cells reach the edge and the black level (cells of 4.6-7
#: px under a sigma of 2 px gave corners off by up to 0.22 px).
_BORDER_SIGMAS = 3.0
#: Most passes that widen the band to the measured blur.
_PASSES = 4
#: The refined corners may move ``max_corner_shift_px`` plus this many blur
#: sigmas from OpenCV's corners.
_CORNER_SIGMAS = 1.5
#: Sub-cells per cell of the bit pattern for the inside level's distance transform.
_DT_SUB = 16
#: The inside level's points: those within this fraction of the deepest black
#: point's clearance (distance to white), at most :data:`_DEEP_POINTS` of them.
_DEEP_FRACTION = 0.85
_DEEP_POINTS = 96


class MarkerDetection(NamedTuple):
    """One marker found by :func:`detect_markers`.

    Attributes:
      id: the marker's ID in its dictionary.
      ok: the four corners were refined.
      uv: (4, 2) pixels of vertices 1-4 in label order (:data:`OPENCV_TO_LABEL`),
        NaN when not ``ok``.
      reason: why not ``ok`` ("" when ``ok``).
      opencv_uv: (4, 2) OpenCV's corners [px] in the same label order.
      line_rms_px: (4,) rms distance of each side's edge points to its line
        [px], sides c0-c1, c1-c2, c2-c3, c3-c0 (NaN when not refined).
      sigma_px: the blur's sigma measured on the edges [px] (NaN when not refined).
      contrast: grey-level difference between the white outside and the black border.
    """

    id: int
    ok: bool
    uv: np.ndarray
    reason: str
    opencv_uv: np.ndarray
    line_rms_px: np.ndarray = np.full(4, np.nan)
    sigma_px: float = float("nan")
    contrast: float = float("nan")


class BoardDetection(NamedTuple):
    """The matched points of a board (:func:`detect_board`).

    Attributes:
      object_points: (K, 3) board-frame points [m] (:func:`board_points`).
      image_points: (K, 2) their refined pixels.
      ids: (K,) the marker ID of each point.
      labels: (K,) its vertex label 1-4 on its marker.
      markers: every marker found (:class:`MarkerDetection`), on the board or not.
    """

    object_points: np.ndarray
    image_points: np.ndarray
    ids: np.ndarray
    labels: np.ndarray
    markers: list


# ----------------------------------------------------------------------------- markers


def dictionary(name) -> cv2.aruco.Dictionary:
    """The ``cv2.aruco`` predefined dictionary ``name`` (:data:`DICTIONARIES`), or
    ``name`` itself if it is a ``cv2.aruco.Dictionary``."""
    if isinstance(name, cv2.aruco.Dictionary):
        return name
    if not isinstance(name, str) or name not in DICTIONARIES:
        raise ValueError(
            f"unknown marker dictionary {name!r}: expected a cv2.aruco name such as "
            "'DICT_APRILTAG_36h11' or 'DICT_4X4_50'"
        )
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def _check_id(where: str, d: cv2.aruco.Dictionary, marker_id) -> int:
    n = int(d.bytesList.shape[0])
    if isinstance(marker_id, bool) or not isinstance(marker_id, int | np.integer) or not 0 <= marker_id < n:
        raise ValueError(f"{where}: id must be an integer in [0, {n}) for this dictionary, got {marker_id!r}")
    return int(marker_id)


def _check_border(where: str, border_bits) -> int:
    if isinstance(border_bits, bool) or not isinstance(border_bits, int | np.integer) or border_bits < 1:
        raise ValueError(f"{where}: border_bits must be a positive integer [cells], got {border_bits!r}")
    return int(border_bits)


def marker_cells(name, border_bits: int = 1) -> int:
    """Cells across a marker, its border included (``markerSize + 2 border_bits``)."""
    return dictionary(name).markerSize + 2 * _check_border("marker_cells", border_bits)


def marker_bits(name, marker_id: int, border_bits: int = 1) -> np.ndarray:
    """The marker's bit pattern (n, n) uint8, 1 white and 0 black, its black
    border included, row 0 at the top of the printed marker (OpenCV's)."""
    d = dictionary(name)
    marker_id = _check_id("marker_bits", d, marker_id)
    n = d.markerSize + 2 * _check_border("marker_bits", border_bits)
    img = cv2.aruco.generateImageMarker(d, marker_id, n, borderBits=int(border_bits))
    return (img > 127).astype(np.uint8)


def marker_image(name, id: int, pixels: int, border_bits: int = 1, *, quiet_px: int = 0) -> np.ndarray:
    """The marker ``id`` of dictionary ``name`` as a grey (P, P) uint8 image
    (OpenCV's ``generateImageMarker``: 0 black, 255 white), ``P = pixels + 2
    quiet_px`` with a white margin of ``quiet_px`` pixels (a texture for the
    MJCF). ``pixels`` should be a multiple of :func:`marker_cells` for cells of
    equal size (OpenCV resamples otherwise)."""
    d = dictionary(name)
    id = _check_id("marker_image", d, id)
    border_bits = _check_border("marker_image", border_bits)
    n = d.markerSize + 2 * border_bits
    for what, v, lo in (("pixels", pixels, n), ("quiet_px", quiet_px, 0)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < lo:
            raise ValueError(f"marker_image: {what} must be an integer >= {lo}, got {v!r}")
    img = cv2.aruco.generateImageMarker(d, id, int(pixels), borderBits=border_bits)
    if quiet_px:
        img = cv2.copyMakeBorder(img, *(4 * [int(quiet_px)]), cv2.BORDER_CONSTANT, value=255)
    return img


def _check_side(where: str, side) -> float:
    try:
        s = float(side)
    except (TypeError, ValueError):
        s = float("nan")
    if isinstance(side, bool) or not np.isfinite(s) or s <= 0:
        raise ValueError(f"{where}: side must be a positive length [m], got {side!r}")
    return s


def marker_face(side: float) -> Rectangle:
    """The marker as a face: ``jaxservo.square(side)``, ``side`` the outer side
    of its black border [m] (OpenCV's marker length). Its vertices 1-4 are the
    corners of :data:`OPENCV_TO_LABEL`, for :func:`jaxservo.depth_from_face`."""
    return square(_check_side("marker_face", side))


def marker_points(side: float) -> np.ndarray:
    """(4, 3) object points [m] of the marker's corners, vertices 1-4 in label
    order, in the marker frame of the module docstring (``x`` down the print,
    ``y`` right, ``z`` out of it; origin at the centre)."""
    return np.asarray(marker_face(side).vertices(), np.float64)


@functools.lru_cache(maxsize=256)
def _deep_points(bits_bytes: bytes, n: int) -> tuple[np.ndarray, float]:
    """Marker-plane points (M, 2) = (s, t) in [0, 1]^2 (``s`` right, ``t`` down,
    as printed) deepest in the black of the pattern, and their clearance (the
    distance to the nearest white, inside or outside the marker) in cells."""
    bits = np.frombuffer(bits_bytes, np.uint8).reshape(n, n)
    padded = np.pad(bits, 1, constant_values=1)  # the white quiet zone
    black = np.kron(1 - padded, np.ones((_DT_SUB, _DT_SUB), np.uint8))
    dist = cv2.distanceTransform(black, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    best = float(dist.max())
    rows, cols = np.nonzero(dist >= _DEEP_FRACTION * best)
    pick = np.linspace(0, len(rows) - 1, min(_DEEP_POINTS, len(rows))).round().astype(int)
    # sub-cell centres, minus the pad, in marker units
    s = ((cols[pick] + 0.5) / _DT_SUB - 1.0) / n
    t = ((rows[pick] + 0.5) / _DT_SUB - 1.0) / n
    return np.stack([s, t], axis=1), best / _DT_SUB


def _homography(cyc: np.ndarray) -> np.ndarray:
    """Marker plane (s, t) in [0, 1]^2 -> pixels, from the corners c0-c3 (4, 2)."""
    src = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float64)
    return cv2.getPerspectiveTransform(src.astype(np.float32), cyc.astype(np.float32)).astype(np.float64)


def _apply_h(H: np.ndarray, st: np.ndarray) -> np.ndarray:
    p = np.concatenate([st, np.ones((len(st), 1))], axis=1) @ H.T
    return p[:, :2] / p[:, 2:]


def _fine_pass(grey_f, cyc, sigma, deep, n_cells, cfg):
    """One pass of edge fits across the sides of ``cyc`` (c0-c3, (4, 2)) for a blur
    of ``sigma`` [px]. Returns ``(lines, rms, contrast, measured sigma)`` or a
    failure reason."""
    sides = np.linalg.norm(np.roll(cyc, -1, axis=0) - cyc, axis=1)
    side = float(sides.min())
    cell = side / n_cells
    reach = max(cfg.band_px, _BAND_SIGMAS * sigma + 1.0)
    r_in = max(1.0, min(reach, cfg.border_bits * cell - _WHITE_SIGMAS * sigma))
    if cfg.border_bits * cell < _BORDER_SIGMAS * sigma:
        return (
            f"the black border ({cfg.border_bits * cell:.1f} px) is thinner than {_BORDER_SIGMAS:g} blur "
            f"sigmas ({sigma:.2f} px): its black level cannot be measured"
        )
    quiet = cfg.quiet_zone * cell
    r_out = min(reach, quiet - _WHITE_SIGMAS * sigma)
    if r_out < max(1.0, _LEVEL_SIGMAS * sigma):
        return (
            f"the quiet zone ({quiet:.1f} px, quiet_zone {cfg.quiet_zone:g} cells) is too narrow "
            f"for a blur of sigma {sigma:.2f} px: its white level cannot be measured"
        )
    inside = float(np.median(detect._sample(grey_f, _apply_h(_homography(cyc), deep))))
    res = detect.edge_lines(
        grey_f,
        cyc,
        sigma,
        r_in=r_in,
        r_out=r_out,
        inside=inside,
        edge_margin=cfg.edge_margin,
        min_contrast=cfg.min_contrast,
        width="outer",  # a white data cell one cell in would widen the inner half
    )
    if isinstance(res, str) and res.startswith("partly outside"):
        return "the marker is " + res
    return res


def _refine_marker(grey_f, cyc, bits, cfg):
    """Sub-pixel corners c0-c3 (4, 2) of a marker from OpenCV's ``cyc``, with the
    rms (4,), sigma and contrast, or a failure reason."""
    n = bits.shape[0]
    side = float(np.linalg.norm(np.roll(cyc, -1, axis=0) - cyc, axis=1).min())
    if side < cfg.min_side_px:
        return None, f"side {side:.1f} px < min_side_px {cfg.min_side_px:g}"
    deep, _ = _deep_points(np.ascontiguousarray(bits).tobytes(), n)
    corners, sigma = cyc, 0.0
    for i in range(_PASSES):
        res = _fine_pass(grey_f, corners, sigma, deep, n, cfg)
        if isinstance(res, str):
            return None, res
        lines, rms, contrast, sigma_new = res
        corners = detect._intersect(lines)
        if isinstance(corners, str):
            return None, corners
        if i > 0 and sigma_new <= 1.05 * sigma:
            break
        sigma = max(sigma, sigma_new)
    rms = np.asarray(rms)
    if rms.max() > cfg.max_line_rms_px:
        return None, f"edge points off a straight line (rms {rms.max():.2f} px > {cfg.max_line_rms_px:g})"
    shift = float(np.linalg.norm(corners - cyc, axis=1).max())
    if shift > cfg.max_corner_shift_px + _CORNER_SIGMAS * sigma:
        return None, f"refined corners moved {shift:.1f} px from OpenCV's"
    return (corners, rms, sigma, float(np.median(contrast))), ""


def _check_image(where: str, image) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8 or not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        raise ValueError(f"{where}: image must be (H, W) or (H, W, 3) uint8, got {image.dtype} {image.shape}")
    if min(image.shape[:2]) < 8:
        raise ValueError(f"{where}: image must be at least 8 x 8 pixels, got {image.shape}")
    return image


def _check_cfg(where: str, cfg) -> None:
    if not isinstance(cfg, FiducialConfig):
        raise TypeError(f"{where}: cfg must be a FiducialConfig, got {type(cfg).__name__}")
    cfg.check()


def _detect(image, d: cv2.aruco.Dictionary, cfg: FiducialConfig) -> list[MarkerDetection]:
    grey = detect._grey(image)
    params = cv2.aruco.DetectorParameters()
    params.markerBorderBits = int(cfg.border_bits)
    params.cornerRefinementMethod = _OPENCV_REFINEMENT[cfg.opencv_refinement]
    corners, ids, _ = cv2.aruco.ArucoDetector(d, params).detectMarkers(grey)
    if ids is None:
        return []
    grey_f = detect._linear(grey, cfg.gamma)
    order = np.argsort(ids.reshape(-1), kind="stable")
    out = []
    for j in order:
        mid = int(ids.reshape(-1)[j])
        cyc = np.asarray(corners[j], np.float64).reshape(4, 2)
        cv_uv = cyc[list(OPENCV_TO_LABEL)]
        if not cfg.refine:
            out.append(MarkerDetection(mid, True, cv_uv.copy(), "", cv_uv))
            continue
        res, why = _refine_marker(grey_f, cyc, marker_bits(d, mid, cfg.border_bits), cfg)
        if res is None:
            out.append(MarkerDetection(mid, False, np.full((4, 2), np.nan), why, cv_uv))
            continue
        refined, rms, sigma, contrast = res
        out.append(
            MarkerDetection(mid, True, refined[list(OPENCV_TO_LABEL)], "", cv_uv, rms, sigma, contrast)
        )
    return out


def detect_markers(
    image: np.ndarray,
    cfg: FiducialConfig = FiducialConfig(),  # noqa: B008 (a frozen dataclass)
) -> list[MarkerDetection]:
    """The markers of ``cfg.dictionary`` in ``image`` ((H, W) grey or (H, W, 3)
    RGB, uint8), sorted by ID: one :class:`MarkerDetection` each, corners in
    label order (vertex 1 the marker's top-left corner, :data:`OPENCV_TO_LABEL`),
    refined to sub-pixel (module docstring) unless ``cfg.refine`` is False. A
    marker whose refinement fails is listed with ``ok = False``, NaN ``uv`` and
    its ``reason`` (OpenCV's corners stay in ``opencv_uv``).

    Raises ``ValueError`` for a bad image, :class:`jaxservo.config.ConfigError`
    for a bad ``cfg``."""
    image = _check_image("detect_markers", image)
    _check_cfg("detect_markers", cfg)
    return _detect(image, dictionary(cfg.dictionary), cfg)


# ----------------------------------------------------------------------------- boards


def grid_board(
    name, size: tuple[int, int], marker_length: float, separation: float, first_id: int = 0
) -> cv2.aruco.GridBoard:
    """A ``cv2.aruco.GridBoard`` of ``size`` = (columns, rows) markers of
    dictionary ``name``, side ``marker_length`` [m], ``separation`` [m] apart,
    IDs from ``first_id`` row by row."""
    d = dictionary(name)
    cols, rows = size
    for what, v in (("size[0]", cols), ("size[1]", rows)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise ValueError(f"grid_board: {what} must be a positive integer, got {v!r}")
    length = _check_side("grid_board", marker_length)
    try:
        sep = float(separation)
    except (TypeError, ValueError):
        sep = float("nan")
    if not np.isfinite(sep) or sep <= 0:
        raise ValueError(f"grid_board: separation must be a positive length [m], got {separation!r}")
    n = int(cols) * int(rows)
    if not 0 <= first_id or first_id + n > d.bytesList.shape[0]:
        raise ValueError(f"grid_board: ids {first_id}..{first_id + n - 1} exceed the dictionary's")
    ids = np.arange(first_id, first_id + n, dtype=np.int32)
    return cv2.aruco.GridBoard((int(cols), int(rows)), length, sep, d, ids)


def _board_ids_points(board) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(board, cv2.aruco.Board):
        raise TypeError(f"board must be a cv2.aruco.Board (e.g. GridBoard), got {type(board).__name__}")
    ids = np.asarray(board.getIds(), np.int64).reshape(-1)
    obj = np.asarray(board.getObjPoints(), np.float64).reshape(len(ids), 4, 3)
    # OpenCV's board frame (x right, y down, z into the board) -> jaxservo's (x
    # down, y right, z out), corners in label order.
    pts = obj[:, list(OPENCV_TO_LABEL)][..., [1, 0, 2]] * np.array([1.0, 1.0, -1.0])
    return ids, pts


def board_points(board) -> np.ndarray:
    """(4 M, 3) object points [m] of a ``cv2.aruco.Board``'s M markers (in the
    order of ``board.getIds()``), each marker's corners in label order 1-4, in
    jaxservo's board frame: OpenCV's with ``x`` and ``y`` swapped and ``z``
    flipped (``x`` down the board, ``y`` to its right, ``z`` out of its face;
    origin at OpenCV's, the top-left corner of the first marker). Each marker's
    four points form a face in jaxservo's label order (``P4 = P2 + P3 - P1``,
    normal ``(P2 - P1) x (P3 - P1)`` out of the board)."""
    return _board_ids_points(board)[1].reshape(-1, 3)


def detect_board(
    image: np.ndarray,
    board,
    cfg: FiducialConfig = FiducialConfig(),  # noqa: B008 (a frozen dataclass)
) -> BoardDetection:
    """The refined corners of the markers of ``board`` (a ``cv2.aruco.Board``)
    found in ``image`` and their object points (:func:`board_points`), matched:
    the markers are found with the board's own dictionary (``cfg.dictionary`` is
    not used); only ``ok`` markers whose ID is on the board, and seen once,
    contribute their four corners. Points are in the board's marker order, each
    marker's in label order."""
    image = _check_image("detect_board", image)
    _check_cfg("detect_board", cfg)
    ids, pts = _board_ids_points(board)
    d = board.getDictionary()
    if isinstance(board, cv2.aruco.GridBoard):
        cells = board.getMarkerSeparation() / board.getMarkerLength() * (d.markerSize + 2 * cfg.border_bits)
        cfg = dataclasses.replace(cfg, quiet_zone=min(cfg.quiet_zone, cells))
    markers = _detect(image, d, cfg)
    seen = {}
    for m in markers:
        seen.setdefault(m.id, []).append(m)
    obj, img, mid, lab = [], [], [], []
    for k, i in enumerate(ids):
        found = seen.get(int(i), [])
        if len(found) != 1 or not found[0].ok:
            continue
        obj.append(pts[k])
        img.append(found[0].uv)
        mid.append(np.full(4, i))
        lab.append(np.arange(1, 5))
    if not obj:
        return BoardDetection(np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0, int), np.zeros(0, int), markers)
    return BoardDetection(
        np.concatenate(obj), np.concatenate(img), np.concatenate(mid), np.concatenate(lab), markers
    )
