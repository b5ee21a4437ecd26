"""The vertex detector's settings (``detector:``), checked without OpenCV (the
detector itself is :func:`jaxservo.detect.detect_square`)."""

from __future__ import annotations

import dataclasses

from jaxservo.config import require


@dataclasses.dataclass(frozen=True)
class DetectorConfig:
    """Settings of :func:`detect_square`.

    Attributes:
      min_area_px: smallest square image area [px^2].
      border_px: candidates closer than this to the image border are refused [px]
        (the failure is then :data:`PARTLY_OUTSIDE`).
      min_contrast: smallest grey-level difference between inside and outside.
      band_px: half-length of the cross-edge profile [px] (capped at a fifth of the side).
      edge_margin: fraction of each side left out at either end (near the vertices).
      max_line_rms_px: largest rms distance of a side's edge points to its line [px].
      max_corner_shift_px: largest distance from the polygon's corner to the refined vertex [px].
      marker_fraction: where the vertex-1 marker lies, from vertex 1 towards the
        centre, as a fraction of the half-diagonal; ``None``: no marker.
      marker_radius_fraction: the marker's radius as a fraction of the side (for
        the sampling window).
      gamma: the camera's output gamma (:class:`jaxservo.sensor.SensorModel`'s):
        grey levels ``y`` are linearized to ``255 (y / 255) ** gamma`` before the
        edge fit, which assumes levels proportional to light (1: linear). A
        gamma of 2.2 left uncorrected moves the vertices by 0.14 px (median)
        when sharp and 0.78 px under a blur of sigma 1.5 px (docs/vision.md).
      saturation: the grey level (as in the image, before ``gamma``) at which the
        camera clips. Where a side's ground, just beyond its band, is at this
        level (within half a grey level), it is saturated and the grey level is
        not linear in the dark coverage there: the side's edge is then fitted,
        on its pixels, by a step blurred by a Gaussian and the pixel box and
        clipped at this level, instead of by its area cut. At exposure 1.3 (the
        ground, 1.3 x 230, clipped after the blur) the area cut moved the
        vertices by 0.12 px (median) when sharp and 0.63 px under a blur of
        sigma 1.5 px; the fit, by 0.003 and 0.004 px. ``None``: every side by its
        area cut.
    """

    min_area_px: float = 200.0
    border_px: float = 3.0
    min_contrast: float = 40.0
    band_px: float = 4.0
    edge_margin: float = 0.15
    max_line_rms_px: float = 0.35
    max_corner_shift_px: float = 3.0
    marker_fraction: float | None = 0.45
    marker_radius_fraction: float = 0.075
    gamma: float = 1.0
    saturation: float | None = 255.0

    def check(self, prefix: str = "") -> None:
        p = prefix
        require(self.min_area_px > 0, p + "min_area_px", "a positive area [px^2]", self.min_area_px)
        require(self.border_px >= 0, p + "border_px", "a margin >= 0 [px]", self.border_px)
        require(
            0 < self.min_contrast < 255, p + "min_contrast", "a grey level in (0, 255)", self.min_contrast
        )
        require(self.band_px >= 1, p + "band_px", "a half-length >= 1 px", self.band_px)
        require(0 <= self.edge_margin < 0.5, p + "edge_margin", "a fraction in [0, 0.5)", self.edge_margin)
        require(
            self.max_line_rms_px > 0, p + "max_line_rms_px", "a positive distance [px]", self.max_line_rms_px
        )
        require(
            self.max_corner_shift_px > 0,
            p + "max_corner_shift_px",
            "a positive distance [px]",
            self.max_corner_shift_px,
        )
        require(
            self.marker_fraction is None or 0 < self.marker_fraction < 1,
            p + "marker_fraction",
            "a fraction in (0, 1), or null for no marker",
            self.marker_fraction,
        )
        require(
            0 < self.marker_radius_fraction < 0.25,
            p + "marker_radius_fraction",
            "a fraction in (0, 0.25)",
            self.marker_radius_fraction,
        )
        require(0.2 <= self.gamma <= 5, p + "gamma", "in [0.2, 5] (1: linear levels)", self.gamma)
        require(
            self.saturation is None or self.min_contrast < self.saturation <= 255,
            p + "saturation",
            "a grey level in (min_contrast, 255], or null for no clipped-edge fit",
            self.saturation,
        )
