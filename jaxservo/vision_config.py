"""The configuration of the image-in-the-loop jobs (``jaxservo vision depth``
and ``vision servo``): the target printed on the plate (a square, a marker or
a marker board), the detector, the sensor and the lens, checked without JAX,
MuJoCo or OpenCV (the jobs are :mod:`jaxservo.vision`'s)."""

from __future__ import annotations

import dataclasses
import typing
from typing import Literal

from jaxservo.config import Seed, require
from jaxservo.detect_config import DetectorConfig
from jaxservo.fiducial_config import DICTIONARY_SIZES, FiducialConfig
from jaxservo.lens_config import LensConfig
from jaxservo.paper_config import PAPER_DEPTH_RANGES
from jaxservo.scenario_config import RunConfig
from jaxservo.sensor_config import SensorModel

if typing.TYPE_CHECKING:
    import numpy as np

#: The targets the depth job can render and detect (faces of four vertices).
DepthTargetKind = Literal["square", "marker"]
#: The targets the servo job can render and detect: a face, or a marker board.
TargetKind = Literal["square", "marker", "board"]


def _require_int(value, lo: int, hi: int, field: str, expected: str) -> None:
    """:func:`jaxservo.config.require` of an integer (not a bool) in ``[lo, hi]``."""
    require(
        not isinstance(value, bool) and isinstance(value, int) and lo <= value <= hi, field, expected, value
    )


@dataclasses.dataclass(frozen=True)
class MarkerTargetConfig:
    """The fiducial marker printed on the target when ``target_kind`` is
    ``marker`` (:func:`jaxservo.scene.marker_target_model`): its outer black
    border is the 2 cm square.

    Attributes:
      id: the marker's ID in ``detector.dictionary``; only this one is the target.
      texels_per_cell: texture texels per cell of the marker's pattern.
      detector: the marker detector's settings (:class:`jaxservo.fiducial.FiducialConfig`);
        its ``dictionary`` and ``border_bits`` are those of the printed marker too.
    """

    id: int = 0
    texels_per_cell: int = 16
    detector: FiducialConfig = FiducialConfig()

    def check(self, prefix: str = "") -> None:
        p = prefix
        self.detector.check(p + "detector.")
        n = DICTIONARY_SIZES[self.detector.dictionary][1]
        _require_int(
            self.id, 0, n - 1, p + "id", f"an integer in [0, {n}) (the IDs of {self.detector.dictionary})"
        )
        _require_int(self.texels_per_cell, 1, 64, p + "texels_per_cell", "an integer in [1, 64]")


@dataclasses.dataclass(frozen=True)
class BoardTargetConfig:
    """The marker board printed on the target when ``target_kind`` is ``board``
    (:func:`jaxservo.scene.board_target_model`): a ``cv2.aruco.GridBoard`` of
    ``columns x rows`` markers centred on the target frame, servoed on all its
    ``4 columns rows`` corners (depths by :func:`jaxservo.depth_from_plane`).

    Attributes:
      columns, rows: markers across and down the print.
      marker_mm: side of a marker's outer black border [mm].
      separation_mm: gap between markers [mm]; a whole number of the marker's
        cells (``marker_mm / (bits + 2)``, 1.25 mm for 10 mm AprilTag 36h11).
      first_id: ID of the first marker (the others follow, row by row).
      texels_per_cell: texture texels per marker cell.
      detector: the marker detector's settings (:class:`jaxservo.fiducial.FiducialConfig`);
        its ``dictionary`` and ``border_bits`` are those of the printed board too.
    """

    columns: int = 2
    rows: int = 2
    marker_mm: float = 10.0
    separation_mm: float = 5.0
    first_id: int = 0
    texels_per_cell: int = 16
    detector: FiducialConfig = FiducialConfig()

    def check(self, prefix: str = "") -> None:
        p = prefix
        self.detector.check(p + "detector.")
        for name in ("columns", "rows"):
            _require_int(getattr(self, name), 1, 8, p + name, "an integer in [1, 8]")
        require(self.columns * self.rows >= 2, p + "rows", "at least 2 markers (columns x rows)", self.rows)
        require(2.0 <= self.marker_mm <= 50.0, p + "marker_mm", "a side in [2, 50] mm", self.marker_mm)
        cells = DICTIONARY_SIZES[self.detector.dictionary][0] + 2  # fiducial.marker_cells(..., 1)
        sep = self.separation_mm / self.marker_mm * cells
        require(
            0 < self.separation_mm <= 2 * self.marker_mm and abs(sep - round(sep)) < 1e-9 and round(sep) >= 1,
            p + "separation_mm",
            f"a whole number (>= 1) of marker cells of {self.marker_mm / cells:g} mm, at most 2 markers",
            self.separation_mm,
        )
        n = DICTIONARY_SIZES[self.detector.dictionary][1]
        last = n - self.columns * self.rows
        _require_int(
            self.first_id,
            0,
            last,
            p + "first_id",
            f"an integer in [0, {last}] (IDs of {self.detector.dictionary})",
        )
        _require_int(self.texels_per_cell, 1, 64, p + "texels_per_cell", "an integer in [1, 64]")

    def board(self):
        """The ``cv2.aruco.GridBoard``."""
        from jaxservo import fiducial

        return fiducial.grid_board(
            self.detector.dictionary,
            (self.columns, self.rows),
            self.marker_mm * 1e-3,
            self.separation_mm * 1e-3,
            self.first_id,
        )

    def points(self) -> np.ndarray:
        """(4 M, 3) the board's points in the target frame [m] (:func:`jaxservo.scene.board_target_points`)."""
        from jaxservo.scene import board_target_points

        return board_target_points(self.board())


@dataclasses.dataclass(frozen=True)
class VisionDepthConfig:
    """Tables VII-VIII from rendered images. Saved with its results.

    Attributes:
      depth_ranges: [min, max] depth of the square's centre [m], one per experiment.
      poses_per_range: random poses per range.
      max_tilt_deg: largest tilt away from fronto-parallel [deg] (random axis);
        the square also turns by a uniform angle about its normal.
      centre_fraction: the square's centre projects into this central fraction
        of the image.
      detector: the vertex detector's settings.
      supersample: render at this many times the resolution and average
        (:class:`jaxservo.render.Renderer`); 1: the renderer's 4x multisampling alone.
      lens: the camera's lens (null: the MJCF's pinhole): rendered through it
        (:class:`jaxservo.render.Renderer`), detected through it
        (:class:`LensDetector`) and modelled by the depth solver.
      sensor: the sensor applied to every rendered image (:class:`jaxservo.SensorModel`;
        the default is ideal), its noise seeded per image.
      seed: PRNG seed of the poses.
      target_kind: ``square`` (the MJCF's, found by ``detector``) or ``marker``
        (the fiducial ``marker`` printed on it, found by its own detector).
      marker: the marker (:class:`MarkerTargetConfig`), used when ``target_kind`` is ``marker``.
    """

    depth_ranges: tuple[tuple[float, float], ...] = PAPER_DEPTH_RANGES
    poses_per_range: int = 200
    max_tilt_deg: float = 30.0
    centre_fraction: float = 0.6
    detector: DetectorConfig = DetectorConfig()
    supersample: int = 2
    lens: LensConfig | None = None
    sensor: SensorModel = SensorModel()
    seed: Seed = 0
    target_kind: DepthTargetKind = "square"
    marker: MarkerTargetConfig = MarkerTargetConfig()

    def check(self, prefix: str = "") -> None:
        p = prefix
        _check_target(self, p, ("square", "marker"))
        if self.lens is not None:
            self.lens.check(p + "lens.")
        self.sensor.check(p + "sensor.")
        require(len(self.depth_ranges) > 0, p + "depth_ranges", "at least one range", self.depth_ranges)
        for i, (lo, hi) in enumerate(self.depth_ranges):
            require(0.1 <= lo <= hi <= 1.5, f"{p}depth_ranges[{i}]", "0.1 <= min <= max <= 1.5 m", [lo, hi])
        require(
            1 <= self.poses_per_range <= 10**5,
            p + "poses_per_range",
            "an integer in [1, 10**5]",
            self.poses_per_range,
        )
        require(0 <= self.max_tilt_deg < 60, p + "max_tilt_deg", "an angle in [0, 60) deg", self.max_tilt_deg)
        require(
            0 < self.centre_fraction <= 0.8,
            p + "centre_fraction",
            "a fraction in (0, 0.8]",
            self.centre_fraction,
        )
        self.detector.check(p + "detector.")
        require(self.supersample in (1, 2, 3, 4), p + "supersample", "1, 2, 3 or 4", self.supersample)


def _check_target(cfg, p: str, kinds: tuple[str, ...]) -> None:
    require(cfg.target_kind in kinds, p + "target_kind", " or ".join(kinds), cfg.target_kind)
    cfg.marker.check(p + "marker.")
    if hasattr(cfg, "board"):
        cfg.board.check(p + "board.")


@dataclasses.dataclass(frozen=True)
class VisionServoConfig:
    """One arm episode with rendered images in the loop. Saved with its results.

    Attributes:
      scenario: the arm scenario (the paper's by default). ``rounding`` and
        ``noise_px`` apply only to the batched MJX run it is compared with; the
        image loop measures by detection.
      detector: the vertex detector's settings.
      supersample: as :class:`VisionDepthConfig`'s.
      sensor: the sensor applied to every rendered frame (:class:`jaxservo.SensorModel`),
        its noise seeded per frame, its motion blur from the image's motion
        since the previous frame. The lens is ``scenario.lens``.
      compare_mjx: also run the scenario's batched MJX rollout and compare.
      strip_frames: camera frames in the image strip (``strip.png``).
      video: write ``camera.mp4`` (every frame, detected and desired vertices drawn).
      video_scale: the video's size relative to the camera image.
      target_kind, marker: the target, as :class:`VisionDepthConfig`'s, or
        ``board``: the marker board ``board`` (:class:`BoardTargetConfig`),
        servoed on all its corners; then ``compare_mjx`` must be false (the
        batched MJX scenarios servo on a face's four vertices).
      board: the board, used when ``target_kind`` is ``board``.
    """

    scenario: RunConfig = RunConfig(compare_rules=False)
    detector: DetectorConfig = DetectorConfig()
    supersample: int = 2
    sensor: SensorModel = SensorModel()
    compare_mjx: bool = True
    strip_frames: int = 8
    video: bool = True
    video_scale: float = 0.5
    target_kind: TargetKind = "square"
    marker: MarkerTargetConfig = MarkerTargetConfig()
    board: BoardTargetConfig = BoardTargetConfig()

    def check(self, prefix: str = "") -> None:
        p = prefix
        _check_target(self, p, ("square", "marker", "board"))
        require(
            not (self.target_kind == "board" and self.compare_mjx),
            p + "compare_mjx",
            "false with target_kind board (the batched MJX scenarios servo on a face's four vertices)",
            self.compare_mjx,
        )
        self.scenario.check(p + "scenario.")
        require(
            self.scenario.target == "square",
            p + "scenario.target",
            "square (the face of the rendered target, square or marker)",
            self.scenario.target,
        )
        require(self.scenario.dtype == "float64", p + "scenario.dtype", "float64", self.scenario.dtype)
        self.detector.check(p + "detector.")
        self.sensor.check(p + "sensor.")
        require(self.supersample in (1, 2, 3, 4), p + "supersample", "1, 2, 3 or 4", self.supersample)
        require(1 <= self.strip_frames <= 32, p + "strip_frames", "1 to 32 frames", self.strip_frames)
        require(0.1 <= self.video_scale <= 1.0, p + "video_scale", "a scale in [0.1, 1]", self.video_scale)
