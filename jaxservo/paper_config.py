"""The configuration of ``jaxservo depth-tables`` (:mod:`jaxservo.paper`),
checked without JAX."""

from __future__ import annotations

import dataclasses
import typing
from typing import Literal

from jaxservo.config import Seed, require

if typing.TYPE_CHECKING:
    from jaxservo.camera import Camera

#: Table VII's depth ranges (experiments 1, 2, 3) [m].
PAPER_DEPTH_RANGES = ((0.34, 0.39), (0.24, 0.29), (0.59, 0.64))


@dataclasses.dataclass(frozen=True)
class DepthTablesConfig:
    """The depth-tables study. Saved with its results.

    Attributes:
      focal_px: focal length [px] (fx = fy); default: the FLEA3 preset's 2264.15.
      width, height: image size [px]; the principal point is the image centre.
      side: the square's side [m].
      depth_ranges: [min, max] depth of the square's centre [m], one per experiment.
      poses_per_range: Monte Carlo poses per depth range.
      max_tilt_deg: largest tilt of the square away from fronto-parallel [deg].
      rounding: round pixels to integers (the paper's simulation).
      noise_px: standard deviation of extra Gaussian pixel noise [px].
      newton_start: the paper's naive Newton start for Tables I-VI [m].
      seed: PRNG seed; results are deterministic given the config.
      dtype: float32 or float64.
      chunk: problems per compiled batch (bounds memory).
    """

    focal_px: float = 12e-3 / 5.3e-6
    width: int = 1280
    height: int = 1024
    side: float = 0.02
    depth_ranges: tuple[tuple[float, float], ...] = PAPER_DEPTH_RANGES
    poses_per_range: int = 5000
    max_tilt_deg: float = 30.0
    rounding: bool = True
    noise_px: float = 0.0
    newton_start: float = 0.5
    seed: Seed = 0
    dtype: Literal["float32", "float64"] = "float64"
    chunk: int = 4096

    def check(self, prefix: str = "") -> None:
        p = prefix
        require(self.focal_px > 0, p + "focal_px", "a positive focal length in pixels", self.focal_px)
        for name in ("width", "height"):
            n = getattr(self, name)
            require(1 <= n <= 100_000, p + name, "an image size in [1, 100000] px", n)
        require(self.side > 0, p + "side", "a positive side length in metres", self.side)
        require(
            len(self.depth_ranges) > 0, p + "depth_ranges", "at least one [min, max] range", self.depth_ranges
        )
        for i, (lo, hi) in enumerate(self.depth_ranges):
            require(0 < lo <= hi, f"{p}depth_ranges[{i}]", "0 < min <= max (metres)", [lo, hi])
        require(
            1 <= self.poses_per_range <= 10**7,
            p + "poses_per_range",
            "an integer in [1, 10**7]",
            self.poses_per_range,
        )
        require(
            0 <= self.max_tilt_deg < 90, p + "max_tilt_deg", "an angle in [0, 90) degrees", self.max_tilt_deg
        )
        require(self.noise_px >= 0, p + "noise_px", "a non-negative pixel noise", self.noise_px)
        require(self.newton_start > 0, p + "newton_start", "a positive depth in metres", self.newton_start)
        require(1 <= self.chunk <= 2**20, p + "chunk", "an integer in [1, 2**20]", self.chunk)

    def camera(self) -> Camera:
        """The camera of the tables, in ``dtype``."""
        import jax.numpy as jnp

        from jaxservo.camera import Camera

        dt = jnp.dtype(self.dtype)
        f = jnp.asarray(self.focal_px, dt)
        c = lambda n: jnp.asarray((n - 1) / 2, dt)  # noqa: E731
        return Camera(f, f, c(self.width), c(self.height), self.width, self.height)
