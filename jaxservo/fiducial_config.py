"""The fiducial detector's settings (``detector:`` of a marker or board target)
and the names and sizes of ``cv2.aruco``'s predefined dictionaries, checked
without OpenCV (the detector is :mod:`jaxservo.fiducial`)."""

from __future__ import annotations

import dataclasses

from jaxservo.config import require

#: ``cv2.aruco``'s predefined dictionaries (OpenCV 4.14), by name: (cells across
#: a marker's pattern, without its border; the number of markers). A test checks
#: them against the installed OpenCV's.
DICTIONARY_SIZES = {
    "DICT_4X4_100": (4, 100),
    "DICT_4X4_1000": (4, 1000),
    "DICT_4X4_250": (4, 250),
    "DICT_4X4_50": (4, 50),
    "DICT_5X5_100": (5, 100),
    "DICT_5X5_1000": (5, 1000),
    "DICT_5X5_250": (5, 250),
    "DICT_5X5_50": (5, 50),
    "DICT_6X6_100": (6, 100),
    "DICT_6X6_1000": (6, 1000),
    "DICT_6X6_250": (6, 250),
    "DICT_6X6_50": (6, 50),
    "DICT_7X7_100": (7, 100),
    "DICT_7X7_1000": (7, 1000),
    "DICT_7X7_250": (7, 250),
    "DICT_7X7_50": (7, 50),
    "DICT_APRILTAG_16H5": (4, 30),
    "DICT_APRILTAG_16h5": (4, 30),
    "DICT_APRILTAG_25H9": (5, 35),
    "DICT_APRILTAG_25h9": (5, 35),
    "DICT_APRILTAG_36H10": (6, 2320),
    "DICT_APRILTAG_36H11": (6, 587),
    "DICT_APRILTAG_36h10": (6, 2320),
    "DICT_APRILTAG_36h11": (6, 587),
    "DICT_ARUCO_MIP_36H12": (6, 250),
    "DICT_ARUCO_MIP_36h12": (6, 250),
    "DICT_ARUCO_ORIGINAL": (5, 1024),
}
#: The names of ``cv2.aruco``'s predefined dictionaries (``DICT_4X4_50`` ...
#: ``DICT_APRILTAG_36h11``), as :class:`FiducialConfig`'s ``dictionary`` takes them.
DICTIONARIES = tuple(sorted(DICTIONARY_SIZES))
#: OpenCV's corner refinements (``cv2.aruco.CORNER_REFINE_<NAME>``), by
#: :attr:`FiducialConfig.opencv_refinement`.
OPENCV_REFINEMENTS = ("none", "subpix", "contour", "apriltag")


@dataclasses.dataclass(frozen=True)
class FiducialConfig:
    """Settings of :func:`detect_markers` and :func:`detect_board`.

    Attributes:
      dictionary: the ``cv2.aruco`` predefined dictionary, by name
        (:data:`DICTIONARIES`: ``DICT_APRILTAG_36h11``, ``DICT_4X4_50``, ...).
      border_bits: the marker's black border, in cells (OpenCV's ``markerBorderBits``).
      opencv_refinement: OpenCV's own corner refinement before the edge fit:
        ``none`` (its contour polygon), ``subpix``, ``contour`` or ``apriltag``.
      refine: apply the edge fit (False: OpenCV's corners, labelled, as they are).
      min_side_px: markers with a shorter side are refused [px].
      min_contrast: smallest grey-level difference between the black border and
        the white around it.
      band_px: smallest half-length of the cross-edge profile [px].
      edge_margin: fraction of each side left out at either end (near the corners).
      quiet_zone: the white margin around each marker [cells of the marker]
        (OpenCV asks for at least one); the profiles outside stay
        :data:`jaxservo.fiducial._WHITE_SIGMAS` blur sigmas within it, and a marker whose margin
        is narrower than 5.5 sigmas is refused (its white level could not be
        measured). The default suits ``marker_image(..., quiet_px=2 pixels //
        marker_cells(...))``. :func:`detect_board` takes the smaller of this
        and a ``GridBoard``'s separation.
      max_line_rms_px: largest rms distance of a side's edge points to its line [px].
      max_corner_shift_px: largest distance from OpenCV's corner to the refined
        one [px] (plus 1.5 measured blur sigmas).
      gamma: the camera's output gamma, linearized before the fit (as
        :class:`jaxservo.DetectorConfig`'s; 1: linear).
    """

    dictionary: str = "DICT_APRILTAG_36h11"
    border_bits: int = 1
    opencv_refinement: str = "none"
    refine: bool = True
    min_side_px: float = 24.0
    min_contrast: float = 40.0
    band_px: float = 4.0
    edge_margin: float = 0.15
    quiet_zone: float = 2.0
    max_line_rms_px: float = 0.35
    max_corner_shift_px: float = 3.0
    gamma: float = 1.0

    def check(self, prefix: str = "") -> None:
        p = prefix
        require(
            isinstance(self.dictionary, str) and self.dictionary in DICTIONARIES,
            p + "dictionary",
            "a cv2.aruco dictionary name such as 'DICT_APRILTAG_36h11' or 'DICT_4X4_50'",
            self.dictionary,
        )
        require(
            1 <= self.border_bits <= 4, p + "border_bits", "an integer in [1, 4] [cells]", self.border_bits
        )
        require(
            isinstance(self.opencv_refinement, str) and self.opencv_refinement in OPENCV_REFINEMENTS,
            p + "opencv_refinement",
            "one of " + ", ".join(map(repr, OPENCV_REFINEMENTS)),
            self.opencv_refinement,
        )
        require(self.min_side_px >= 8, p + "min_side_px", "a side >= 8 px", self.min_side_px)
        require(
            0 < self.min_contrast < 255, p + "min_contrast", "a grey level in (0, 255)", self.min_contrast
        )
        require(self.band_px >= 1, p + "band_px", "a half-length >= 1 px", self.band_px)
        require(0 <= self.edge_margin < 0.5, p + "edge_margin", "a fraction in [0, 0.5)", self.edge_margin)
        require(0 < self.quiet_zone <= 100, p + "quiet_zone", "a margin in (0, 100] [cells]", self.quiet_zone)
        require(
            self.max_line_rms_px > 0, p + "max_line_rms_px", "a positive distance [px]", self.max_line_rms_px
        )
        require(
            self.max_corner_shift_px > 0,
            p + "max_corner_shift_px",
            "a positive distance [px]",
            self.max_corner_shift_px,
        )
        require(0.2 <= self.gamma <= 5, p + "gamma", "in [0.2, 5] (1: linear levels)", self.gamma)
