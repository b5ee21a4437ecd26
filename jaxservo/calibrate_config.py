"""The configuration of ``jaxservo calibrate`` (:mod:`jaxservo.calibrate`): the
rendered lens, the probe views and the hand-eye views, checked without OpenCV."""

from __future__ import annotations

import dataclasses

from jaxservo.board_config import Board
from jaxservo.config import Seed, require
from jaxservo.lens_config import LensConfig

#: ``cv2.calibrateHandEye``'s methods, by name (``cv2.CALIB_HAND_EYE_<NAME>``).
HAND_EYE_METHODS = ("TSAI", "PARK", "HORAUD", "ANDREFF", "DANIILIDIS")


def _check_rendered_lens(lens: LensConfig, prefix: str) -> None:
    """The rendered lens: the five coefficients ``cv2.calibrateCamera`` estimates by
    default, in the ranges a real lens has (the rational ``k4-k6`` must be 0)."""
    lens.check(prefix)
    for name in ("k1", "k2", "k3"):
        v = getattr(lens, name)
        require(abs(v) <= 1.0, prefix + name, "a coefficient in [-1, 1]", v)
    for name in ("p1", "p2"):
        v = getattr(lens, name)
        require(abs(v) <= 0.05, prefix + name, "a coefficient in [-0.05, 0.05]", v)
    for name in ("k4", "k5", "k6"):
        v = getattr(lens, name)
        require(v == 0, prefix + name, "0 (calibration estimates k1, k2, p1, p2, k3)", v)


@dataclasses.dataclass(frozen=True)
class HandEyeConfig:
    """Hand-eye views: the eye camera looks at the board's centre from ``views``
    random poses (inverse kinematics).

    Attributes:
      views: joint configurations (0: no hand-eye calibration).
      depth_range: [min, max] distance of the camera from the board's centre [m].
      max_tilt_deg: largest tilt of the viewing direction from the board normal [deg]
        (about the board's x and y, each uniform in [-max, max]).
      max_roll_deg: largest turn about the optical axis [deg].
    """

    views: int = 12
    depth_range: tuple[float, float] = (0.3, 0.45)
    max_tilt_deg: float = 25.0
    max_roll_deg: float = 60.0

    def check(self, prefix: str = "") -> None:
        p = prefix
        require(
            self.views == 0 or 3 <= self.views <= 200, p + "views", "0 or an integer in [3, 200]", self.views
        )
        lo, hi = self.depth_range
        require(0.15 <= lo <= hi <= 1.0, p + "depth_range", "0.15 <= min <= max <= 1 m", [lo, hi])
        require(
            0 <= self.max_tilt_deg <= 45, p + "max_tilt_deg", "an angle in [0, 45] deg", self.max_tilt_deg
        )
        require(
            0 <= self.max_roll_deg <= 180, p + "max_roll_deg", "an angle in [0, 180] deg", self.max_roll_deg
        )


@dataclasses.dataclass(frozen=True)
class CalibrateConfig:
    """``jaxservo calibrate``: intrinsics and hand-eye from rendered board views.

    Attributes:
      board: the ChArUco board (:class:`jaxservo.scene.Board`).
      lens: the rendered lens (all zero: MuJoCo's pinhole).
      views: probe views of the board for the intrinsics.
      depth_range: [min, max] distance of the camera from the board's centre [m].
      max_tilt_deg: largest tilt of the board from fronto-parallel [deg] (random axis).
      centre_fraction: the board's centre projects into this central fraction of
        the image (larger: corners reach the image's edges, which constrains the lens).
      min_corners: a view with fewer detected corners is dropped.
      fix_k3: estimate ``k1, k2, p1, p2`` only (``cv2.CALIB_FIX_K3``); else ``k3`` too.
      supersample: the renderer's supersampling (1-4).
      hand_eye: the hand-eye views (:class:`HandEyeConfig`).
      seed: seed of the poses (NumPy).
    """

    board: Board = Board()
    lens: LensConfig = LensConfig(k1=-0.25, k2=0.12, p1=8e-4, p2=-5e-4)
    views: int = 20
    depth_range: tuple[float, float] = (0.3, 0.55)
    max_tilt_deg: float = 40.0
    centre_fraction: float = 0.7
    min_corners: int = 8
    fix_k3: bool = True
    supersample: int = 2
    hand_eye: HandEyeConfig = HandEyeConfig()
    seed: Seed = 0

    def check(self, prefix: str = "") -> None:
        p = prefix
        self.board.check(p + "board.")
        _check_rendered_lens(self.lens, p + "lens.")
        require(4 <= self.views <= 500, p + "views", "an integer in [4, 500]", self.views)
        lo, hi = self.depth_range
        require(0.1 <= lo <= hi <= 2.0, p + "depth_range", "0.1 <= min <= max <= 2 m", [lo, hi])
        require(
            0 <= self.max_tilt_deg <= 60, p + "max_tilt_deg", "an angle in [0, 60] deg", self.max_tilt_deg
        )
        require(
            0 <= self.centre_fraction <= 1,
            p + "centre_fraction",
            "a fraction in [0, 1]",
            self.centre_fraction,
        )
        n = (self.board.squares_x - 1) * (self.board.squares_y - 1)
        require(
            6 <= self.min_corners <= n,
            p + "min_corners",
            f"an integer in [6, {n}] (the board's corners)",
            self.min_corners,
        )
        require(self.supersample in (1, 2, 3, 4), p + "supersample", "1, 2, 3 or 4", self.supersample)
        self.hand_eye.check(p + "hand_eye.")
