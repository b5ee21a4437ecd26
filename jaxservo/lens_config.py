"""The lens of a config (``lens:``): OpenCV's distortion coefficients, checked
without JAX (:meth:`LensConfig.distortion` makes the JAX model)."""

from __future__ import annotations

import dataclasses
import typing

from jaxservo.config import require

if typing.TYPE_CHECKING:
    from jaxservo.distortion import Distortion


@dataclasses.dataclass(frozen=True)
class LensConfig:
    """The camera's lens distortion (OpenCV's Brown-Conrady model, coefficient
    order and meaning as ``cv2.projectPoints``'s ``distCoeffs``; docs/model.md
    section 1): radial ``k1, k2, k3``, tangential ``p1, p2``, rational ``k4, k5, k6``."""

    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0
    k4: float = 0.0
    k5: float = 0.0
    k6: float = 0.0

    def check(self, prefix: str = "") -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            require(abs(v) <= 10.0, prefix + f.name, "a coefficient in [-10, 10]", v)

    def distortion(self, dtype=None) -> Distortion:
        """The :class:`jaxservo.Distortion` of these coefficients (in ``dtype``, if given)."""
        from jaxservo.distortion import Distortion

        d = Distortion(**dataclasses.asdict(self))
        return d if dtype is None else d.astype(dtype)
