"""The camera sensor of a config (``sensor:``), checked without OpenCV (it is
applied by :func:`jaxservo.sensor.apply_sensor`)."""

from __future__ import annotations

import dataclasses

from jaxservo.config import Seed, require


@dataclasses.dataclass(frozen=True)
class SensorModel:
    """The sensor of :func:`apply_sensor`; the default is ideal (the image unchanged).

    Attributes:
      exposure: irradiance scale (1: as rendered; above 1 saturates the bright levels).
      defocus_px: radius of the defocus disc [px] (0: in focus).
      blur_sigma_px: standard deviation of a Gaussian point spread [px] (0: none).
      exposure_time_s: exposure time [s] for the motion blur of :func:`apply_sensor`'s
        ``motion_px_per_s`` (0: none).
      full_well_e: electrons at full scale; photon (shot) noise is Poisson in them
        (0: no photon noise).
      read_noise_e: standard deviation of the read noise [electrons] (needs
        ``full_well_e`` > 0).
      gamma: output gamma (``y = x ** (1 / gamma)``; 1: linear).
      jpeg_quality: JPEG quality 1-100, or 0 for no compression.
      seed: seed of the noise (with the frame number).
    """

    exposure: float = 1.0
    defocus_px: float = 0.0
    blur_sigma_px: float = 0.0
    exposure_time_s: float = 0.0
    full_well_e: float = 0.0
    read_noise_e: float = 0.0
    gamma: float = 1.0
    jpeg_quality: int = 0
    seed: Seed = 0

    def check(self, prefix: str = "") -> None:
        """Ranges (the config loader has checked the types; NaN fails every range)."""
        p = prefix
        require(0 < self.exposure <= 100, p + "exposure", "in (0, 100]", self.exposure)
        for name, hi in (("defocus_px", 20.0), ("blur_sigma_px", 20.0), ("exposure_time_s", 1.0)):
            v = getattr(self, name)
            require(0 <= v <= hi, p + name, f"a value in [0, {hi:g}]", v)
        require(
            self.full_well_e == 0 or 10 <= self.full_well_e <= 1e7,
            p + "full_well_e",
            "0 (no photon noise) or electrons in [10, 1e7]",
            self.full_well_e,
        )
        require(0 <= self.read_noise_e <= 1e4, p + "read_noise_e", "electrons in [0, 1e4]", self.read_noise_e)
        require(
            self.read_noise_e == 0 or self.full_well_e > 0,
            p + "read_noise_e",
            "0 unless full_well_e > 0 (read noise is in electrons)",
            self.read_noise_e,
        )
        require(0.2 <= self.gamma <= 5, p + "gamma", "in [0.2, 5]", self.gamma)
        require(
            0 <= self.jpeg_quality <= 100,
            p + "jpeg_quality",
            "an integer in [0, 100] (0: no JPEG)",
            self.jpeg_quality,
        )

    @property
    def ideal(self) -> bool:
        """True when :func:`apply_sensor` returns the image unchanged."""
        return self == dataclasses.replace(SensorModel(), seed=self.seed)
