"""The configuration of ``jaxservo compare-opencv`` (:mod:`jaxservo.compare`),
checked without JAX."""

from __future__ import annotations

import dataclasses
from typing import Literal

from jaxservo.config import Seed, require


@dataclasses.dataclass(frozen=True)
class CompareConfig:
    """The OpenCV comparison. Saved with its results.

    Attributes:
      poses: random square poses (in view) per pixel mode.
      depth_range: [min, max] depth of the square's centre [m].
      max_tilt_deg: largest tilt away from fronto-parallel [deg].
      side: the square's side [m].
      wrong_root_threshold: a chosen solution whose worst relative depth error
        exceeds this is counted as a wrong root.
      seed: PRNG seed.
      dtype: jaxservo's float type.
    """

    poses: int = 10_000
    depth_range: tuple[float, float] = (0.2, 0.7)
    max_tilt_deg: float = 60.0
    side: float = 0.02
    wrong_root_threshold: float = 0.05
    seed: Seed = 1
    dtype: Literal["float32", "float64"] = "float64"

    def check(self, prefix: str = "") -> None:
        p = prefix
        require(1 <= self.poses <= 10**6, p + "poses", "an integer in [1, 10**6]", self.poses)
        lo, hi = self.depth_range
        require(0 < lo <= hi, p + "depth_range", "0 < min <= max (metres)", list(self.depth_range))
        require(
            0 <= self.max_tilt_deg < 90, p + "max_tilt_deg", "an angle in [0, 90) degrees", self.max_tilt_deg
        )
        require(self.side > 0, p + "side", "a positive side length in metres", self.side)
        require(
            self.wrong_root_threshold > 0,
            p + "wrong_root_threshold",
            "a positive fraction",
            self.wrong_root_threshold,
        )
