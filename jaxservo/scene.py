"""The shipped scene with a ChArUco calibration board, or with a fiducial
marker as the target (issue 18).

:func:`board_model` loads the shipped MJCF (:func:`jaxservo.arm.model_path`)
as an ``mujoco.MjSpec``, adds a ChArUco board (a chessboard whose white squares
hold ArUco markers: OpenCV's ``cv2.aruco.CharucoBoard``) as the texture of a
thin box geom ``board`` of the world body, and compiles it. The cameras ``eye``
and ``probe`` and everything else are kept.

Board frame ``b`` (OpenCV's): origin at the chessboard's top-left outer corner,
x along the rows, y down the columns of the printed image, z into the board
(the camera looks at the printed face along +z). Its corners are
``Board.corners()`` (OpenCV's ``getChessboardCorners``, ids in row-major order).
The board's pose ``(R_w_b, t_w_b)`` is set at build time or later with
:func:`set_board_pose` on a model (before a :class:`jaxservo.render.Renderer`
copies it). Units: metres.

:func:`marker_target_model` instead prints an ArUco / AprilTag marker
(:mod:`jaxservo.fiducial`) on the target: the 2 cm ``square`` geom gets the
marker as its texture (its outer black border is the square's outline, so the
target frame, the vertices and :func:`jaxservo.square` ``(0.02)`` are
unchanged), the white ``marker`` dot is removed and the white plate around it
is the marker's quiet zone. The print is turned so that OpenCV's corner c0 (the
printed top-left) is vertex 1, c3 vertex 2 and c1 vertex 3
(:data:`jaxservo.fiducial.OPENCV_TO_LABEL`): ``x`` of the target frame runs
down the print, ``y`` to its right (tests/test_marker_scene.py checks it on
rendered images).
"""

from __future__ import annotations

import cv2
import mujoco
import numpy as np

from jaxservo import fiducial
from jaxservo.arm import load_mj_model, model_path
from jaxservo.board_config import Board as Board  # re-exported: its old home

#: Geom name of the board.
BOARD_GEOM = "board"
#: The printed face's frame in the geom's frame: the box's +z face is printed;
#: MuJoCo maps the texture's row 0 to the face's +y edge, so b = (x, -y, -z) of g.
_R_G_B = np.diag([1.0, -1.0, -1.0])


def _quat(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, np.float64).reshape(-1))
    return q


def _geom_pose(board: Board, R_w_b, t_w_b) -> tuple[np.ndarray, np.ndarray]:
    """The box geom's ``(pos, quat)`` for the board frame's pose in the world."""
    R_w_b, t_w_b = np.asarray(R_w_b, np.float64), np.asarray(t_w_b, np.float64)
    w, h = board.size
    # the geom's centre: the chessboard's centre, half a thickness behind the face
    c_b = np.array([w / 2, h / 2, board.thickness_mm * 0.5e-3])
    return t_w_b + R_w_b @ c_b, _quat(R_w_b @ _R_G_B.T)


def _grey_material(spec, name: str, img: np.ndarray):
    """A matte material ``name`` textured once (no repeat) with the grey image
    ``img`` (H, W) uint8, as a 2D RGB texture of the same name; returns the material."""
    tex = spec.add_texture()
    tex.name = name
    tex.type = mujoco.mjtTexture.mjTEXTURE_2D
    tex.width, tex.height, tex.nchannel = img.shape[1], img.shape[0], 3
    tex.data = np.repeat(img[:, :, None], 3, axis=2).tobytes()
    mat = spec.add_material()
    mat.name = name
    mat.specular, mat.shininess, mat.reflectance = 0.0, 0.0, 0.0
    mat.texrepeat = [1.0, 1.0]
    mat.texuniform = False
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = name
    return mat


def board_model(
    board: Board = Board(),  # noqa: B008 (a frozen dataclass)
    R_w_b=None,
    t_w_b=None,
    *,
    path=None,
    joint_limits: bool = False,
) -> mujoco.MjModel:
    """The shipped model (or the MJCF at ``path``) plus the ``board`` geom.

    ``(R_w_b (3, 3), t_w_b (3,) [m])``: the board frame in the world (default: face
    up on the table, 1 cm above it, centred on the paper's target). Loaded with
    :func:`jaxservo.arm.load_mj_model`'s options (joint limits off by default).
    The board is in geom group 1 (seen by both cameras), without contacts."""
    if R_w_b is None:
        R_w_b = np.diag([1.0, -1.0, -1.0])  # face up: z into the board is world -z
    if t_w_b is None:
        w, h = board.size
        t_w_b = np.array([0.45 - w / 2, 0.1 + h / 2, 0.01])
    spec = mujoco.MjSpec.from_file(str(path or model_path()))
    img = board.image()
    _grey_material(spec, "charuco", img)
    pos, quat = _geom_pose(board, R_w_b, t_w_b)
    pad = board.margin_squares * board.square_mm * 1e-3
    w, h = board.size
    geom = spec.worldbody.add_geom()
    geom.name = BOARD_GEOM
    geom.type = mujoco.mjtGeom.mjGEOM_BOX
    geom.size = [w / 2 + pad, h / 2 + pad, board.thickness_mm * 0.5e-3]
    geom.pos, geom.quat = pos, quat
    geom.material = "charuco"
    geom.group = 1
    geom.contype = geom.conaffinity = 0
    m = spec.compile()
    ref = load_mj_model(path, joint_limits=joint_limits)
    m.opt.disableflags = ref.opt.disableflags
    return m


def set_board_pose(m: mujoco.MjModel, board: Board, R_w_b, t_w_b) -> None:
    """Move the ``board`` geom of ``m`` (in place) so the board frame is at
    ``(R_w_b (3, 3), t_w_b (3,) [m])`` in the world."""
    g = m.geom(BOARD_GEOM).id
    m.geom_pos[g], m.geom_quat[g] = _geom_pose(board, R_w_b, t_w_b)


def board_pose(m: mujoco.MjModel, board: Board) -> tuple[np.ndarray, np.ndarray]:
    """The board frame's pose ``(R_w_b, t_w_b)`` in the world of ``m``."""
    g = m.geom(BOARD_GEOM).id
    R_w_g = np.zeros(9)
    mujoco.mju_quat2Mat(R_w_g, m.geom_quat[g])
    R_w_b = R_w_g.reshape(3, 3) @ _R_G_B
    w, h = board.size
    c_b = np.array([w / 2, h / 2, board.thickness_mm * 0.5e-3])
    return R_w_b, m.geom_pos[g] - R_w_b @ c_b


# ----------------------------------------------------------------------------- marker target

#: Geom names of the shipped target: the 2 cm square and its white label dot.
SQUARE_GEOM = "square"
MARKER_DOT_GEOM = "marker"


def marker_texture(dictionary: str, marker_id: int, *, border_bits: int = 1, texels_per_cell: int = 16):
    """The marker as the ``square`` geom's texture, ``(P, P)`` uint8 (0 black, 255
    white), ``P = texels_per_cell * fiducial.marker_cells(dictionary, border_bits)``,
    without a quiet zone (the plate is).

    MuJoCo puts the texture on the box's +z face with its columns along the
    geom's +x and its row 0 at the face's +y edge. The print's rows must run
    along the target's +x (c0 -> c3) and its columns along +y (c0 -> c1), so the
    print is turned a quarter turn counter-clockwise: ``texture[r, c] =
    print[c, P - 1 - r]``."""
    n = fiducial.marker_cells(dictionary, border_bits)
    if isinstance(texels_per_cell, bool) or not isinstance(texels_per_cell, int | np.integer):
        raise ValueError(f"marker_texture: texels_per_cell must be an integer, got {texels_per_cell!r}")
    if not 1 <= texels_per_cell <= 128:
        raise ValueError(f"marker_texture: texels_per_cell must be in [1, 128], got {texels_per_cell!r}")
    printed = fiducial.marker_image(dictionary, marker_id, int(texels_per_cell) * n, border_bits)
    return np.ascontiguousarray(np.rot90(printed))


def _print_on_square(spec, sq, name: str, img: np.ndarray, path, joint_limits: bool, timestep):
    """Texture the ``square`` geom ``sq`` of ``spec`` with the print ``img`` (its
    white as white as the plate around it), remove the ``marker`` dot, and compile
    with :func:`jaxservo.arm.load_mj_model`'s options: the end of both target models."""
    mat = _grey_material(spec, name, img)
    plate = spec.material("plate")
    mat.rgba = plate.rgba if plate is not None else [1.0, 1.0, 1.0, 1.0]
    sq.material = name
    dot = spec.geom(MARKER_DOT_GEOM)
    if dot is not None:
        spec.delete(dot)
    m = spec.compile()
    ref = load_mj_model(path, joint_limits=joint_limits, timestep=timestep)
    m.opt.disableflags = ref.opt.disableflags
    m.opt.timestep = ref.opt.timestep
    return m


def marker_target_model(
    dictionary: str = "DICT_APRILTAG_36h11",
    marker_id: int = 0,
    *,
    border_bits: int = 1,
    texels_per_cell: int = 16,
    path=None,
    joint_limits: bool = False,
    timestep: float | None = None,
) -> mujoco.MjModel:
    """The shipped model (or the MJCF at ``path``, which must have the ``square``
    and ``marker`` geoms) with the marker ``marker_id`` of ``dictionary`` printed
    on the square (module docstring; :func:`marker_texture`) and the ``marker``
    dot removed. Bodies, joints, cameras and the target site are unchanged, so
    :func:`jaxservo.make_arm` of it is that of the shipped model. Loaded with
    :func:`jaxservo.arm.load_mj_model`'s options."""
    img = marker_texture(dictionary, marker_id, border_bits=border_bits, texels_per_cell=texels_per_cell)
    spec = mujoco.MjSpec.from_file(str(path or model_path()))
    sq = spec.geom(SQUARE_GEOM)
    if sq is None or sq.type != mujoco.mjtGeom.mjGEOM_BOX or abs(sq.size[0] - sq.size[1]) > 1e-12:
        raise ValueError(f"marker_target_model: the model has no square box geom {SQUARE_GEOM!r}")
    return _print_on_square(spec, sq, "fiducial", img, path, joint_limits, timestep)


# ----------------------------------------------------------------------------- board target


def _grid_board_geometry(board) -> tuple[int, int, int, int]:
    """``(columns, rows, cells per marker, cells between markers)`` of a square-cell
    ``cv2.aruco.GridBoard`` whose separation is a whole number of marker cells."""
    if not isinstance(board, cv2.aruco.GridBoard):
        raise TypeError(f"board must be a cv2.aruco.GridBoard, got {type(board).__name__}")
    cols, rows = board.getGridSize()
    cells = board.getDictionary().markerSize + 2
    sep = board.getMarkerSeparation() / board.getMarkerLength() * cells
    if abs(sep - round(sep)) > 1e-9 or round(sep) < 1:
        raise ValueError(
            "board_target_model: the separation must be a whole number (>= 1) of the marker's"
            f" {cells} cells (marker length / {cells}), got {sep:g} cells"
        )
    return int(cols), int(rows), cells, int(round(sep))


def board_target_points(board) -> np.ndarray:
    """(4 M, 3) points [m] of the M markers of ``board`` (a ``cv2.aruco.GridBoard``)
    in the *target* frame of :func:`board_target_model`: :func:`jaxservo.fiducial.board_points`
    moved so that the board's centre is the target frame's origin (``z = 0`` on the
    printed face; ``x`` down the print, ``y`` to its right, as the marker target's)."""
    cols, rows, cells, sep = _grid_board_geometry(board)
    p = fiducial.board_points(board)
    L = board.getMarkerLength()
    size = np.array([rows * L + (rows - 1) * sep * L / cells, cols * L + (cols - 1) * sep * L / cells, 0.0])
    return p - size / 2


def board_target_model(
    board,
    *,
    texels_per_cell: int = 16,
    path=None,
    joint_limits: bool = False,
    timestep: float | None = None,
) -> mujoco.MjModel:
    """The shipped model (or the MJCF at ``path``) with the marker board ``board``
    (a ``cv2.aruco.GridBoard``, its separation a whole number of marker cells)
    printed on the target instead of the 2 cm square: the ``square`` geom grows to
    the board's size, centred on the target frame, textured with OpenCV's image of
    the board (turned as :func:`marker_texture` turns a marker), and the
    ``marker`` dot is removed. The target frame and site are unchanged; the
    points are :func:`board_target_points`. Loaded with
    :func:`jaxservo.arm.load_mj_model`'s options."""
    cols, rows, cells, sep = _grid_board_geometry(board)
    if isinstance(texels_per_cell, bool) or not isinstance(texels_per_cell, int | np.integer):
        raise ValueError(f"board_target_model: texels_per_cell must be an integer, got {texels_per_cell!r}")
    if not 1 <= texels_per_cell <= 64:
        raise ValueError(f"board_target_model: texels_per_cell must be in [1, 64], got {texels_per_cell!r}")
    t = int(texels_per_cell)
    h_cells, w_cells = rows * cells + (rows - 1) * sep, cols * cells + (cols - 1) * sep
    printed = board.generateImage((w_cells * t, h_cells * t), marginSize=0, borderBits=1)
    img = np.ascontiguousarray(np.rot90(printed))
    spec = mujoco.MjSpec.from_file(str(path or model_path()))
    sq = spec.geom(SQUARE_GEOM)
    if sq is None or sq.type != mujoco.mjtGeom.mjGEOM_BOX:
        raise ValueError(f"board_target_model: the model has no box geom {SQUARE_GEOM!r}")
    L = board.getMarkerLength()
    # the geom's x is the print's rows (target x), its y the print's columns
    sq.size = [h_cells * L / cells / 2, w_cells * L / cells / 2, sq.size[2]]
    return _print_on_square(spec, sq, "board_target", img, path, joint_limits, timestep)
