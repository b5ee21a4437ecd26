"""A ChArUco calibration board (``board:``), checked without OpenCV (its
OpenCV board and printed image are made on demand; its scene is
:func:`jaxservo.scene.board_model`)."""

from __future__ import annotations

import dataclasses
import typing

from jaxservo.config import require
from jaxservo.fiducial_config import DICTIONARIES

if typing.TYPE_CHECKING:
    import numpy as np


@dataclasses.dataclass(frozen=True)
class Board:
    """A ChArUco board (a config section too).

    Attributes:
      squares_x, squares_y: chessboard squares along x and y.
      square_mm: side of a square [mm].
      marker_mm: side of an ArUco marker inside a white square [mm].
      dictionary: OpenCV's predefined ArUco dictionary (``cv2.aruco.DICT_*`` name).
      margin_squares: white border around the chessboard [squares].
      texels_per_square: texture resolution (each square is exactly this many texels,
        so its corners are texel boundaries).
      thickness_mm: the box's thickness [mm].
    """

    squares_x: int = 7
    squares_y: int = 5
    square_mm: float = 25.0
    marker_mm: float = 18.0
    dictionary: str = "DICT_4X4_50"
    margin_squares: float = 0.5
    texels_per_square: int = 96
    thickness_mm: float = 2.0

    def check(self, prefix: str = "") -> None:
        p = prefix
        for name in ("squares_x", "squares_y"):
            v = getattr(self, name)
            require(3 <= v <= 20, p + name, "an integer in [3, 20]", v)
        require(1.0 <= self.square_mm <= 200.0, p + "square_mm", "a length in [1, 200] mm", self.square_mm)
        require(
            0.2 * self.square_mm <= self.marker_mm < self.square_mm,
            p + "marker_mm",
            "a length in [0.2, 1) x square_mm",
            self.marker_mm,
        )
        require(self.dictionary in DICTIONARIES, p + "dictionary", "an OpenCV DICT_* name", self.dictionary)
        require(0.0 <= self.margin_squares <= 3.0, p + "margin_squares", "in [0, 3]", self.margin_squares)
        require(
            16 <= self.texels_per_square <= 256,
            p + "texels_per_square",
            "an integer in [16, 256]",
            self.texels_per_square,
        )
        require(0.1 <= self.thickness_mm <= 20.0, p + "thickness_mm", "in [0.1, 20] mm", self.thickness_mm)

    @property
    def size(self) -> tuple[float, float]:
        """The chessboard's width and height [m] (without the margin)."""
        s = self.square_mm * 1e-3
        return self.squares_x * s, self.squares_y * s

    def opencv(self):
        """The ``cv2.aruco.CharucoBoard`` (lengths in metres)."""
        aruco = _aruco()
        dictionary = aruco.getPredefinedDictionary(getattr(aruco, self.dictionary))
        return aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_mm * 1e-3, self.marker_mm * 1e-3, dictionary
        )

    def corners(self) -> np.ndarray:
        """The inner chessboard corners ``((squares_x - 1) (squares_y - 1), 3)`` [m] in
        the board frame, row-major (their ChArUco ids)."""
        import numpy as np

        return np.asarray(self.opencv().getChessboardCorners(), np.float64).reshape(-1, 3)

    def image(self) -> np.ndarray:
        """The printed face, ``(H, W)`` uint8, row 0 at the board's y = -margin: the
        chessboard of ``texels_per_square`` texels a square plus a white margin."""
        import numpy as np

        n = self.texels_per_square
        img = self.opencv().generateImage(
            (self.squares_x * n, self.squares_y * n), marginSize=0, borderBits=1
        )
        pad = int(round(self.margin_squares * n))
        return np.pad(img, pad, constant_values=255)


def _aruco():
    import cv2

    return cv2.aruco
