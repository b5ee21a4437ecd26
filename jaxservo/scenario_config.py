"""The configuration of the paper's arm scenario (``jaxservo run``, and the
``scenario:`` of a study, a tuning or a vision job), checked without JAX; its
episodes are built by :mod:`jaxservo.scenario`."""

from __future__ import annotations

import dataclasses
import math
import typing
import warnings
from pathlib import Path
from typing import Literal

from jaxservo.config import Seed, require
from jaxservo.lens_config import LensConfig
from jaxservo.rules import DEPTH_RULES, LEGACY_RULES, rule_pair

if typing.TYPE_CHECKING:
    from jaxservo.arm import Arm
    from jaxservo.ibvs import Gain
    from jaxservo.sim_arm import ArmSettings
    from jaxservo.vision_law import VisionSettings


@dataclasses.dataclass(frozen=True)
class GainConfig:
    """Vision gain ``lambda(x) = (l0 - linf) exp(-l0_slope x / (l0 - linf)) + linf``;
    ``l0 = linf`` is a constant gain (the paper's P-type loop)."""

    l0: float = 0.5
    linf: float = 0.5
    l0_slope: float = 0.0

    def check(self, prefix: str = "") -> None:
        require(self.linf > 0, prefix + "linf", "a positive gain", self.linf)
        require(self.l0 >= self.linf, prefix + "l0", "a gain >= linf", self.l0)
        require(self.l0_slope >= 0, prefix + "l0_slope", "a slope >= 0", self.l0_slope)

    def gain(self) -> Gain:
        """The :class:`jaxservo.Gain` of this config."""
        from jaxservo.ibvs import Gain

        return Gain(self.l0, self.linf, self.l0_slope)


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """One arm scenario: the paper's experiment by default. Saved with its results.

    Attributes:
      target: ``square`` (the paper's 2 cm square) or ``cuboid`` (its top face).
      desired_depth: camera-to-target distance at the desired pose [m].
      desired_tilt_deg: tilt of the desired viewing direction about the target's
        x and y axes [deg]; desired_roll_deg: about the optical axis.
      initial_offset: initial camera position in the desired camera frame [m]
        (negative z: farther from the target).
      initial_rotation_deg: rotation vector of the initial camera relative to the
        desired one, in the desired camera frame [deg].
      duration: episode length [s].
      camera_rate: vision rate [Hz]; physics_dt: physics step [s].
      latency_frames: 0, or 1 for a one-frame vision latency.
      interaction: the form of ``L_hat``, one of :data:`jaxservo.INTERACTION_FORMS`
        (``paper``: the paper's ``L(s, (Z* + Z) / 2)``).
      depth_source: the depths ``Z`` in it, one of :data:`jaxservo.DEPTH_SOURCES`
        (``estimated``: the depth solver's).
      depth_rule: deprecated (one release): a legacy rule name of
        :data:`jaxservo.ibvs.LEGACY_RULES`, which sets ``interaction`` and
        ``depth_source`` to its pair (docs/model.md section 2) and is then null.
      depth_method: ``paper`` (two triplets) or ``refine`` (least squares).
      rounding, noise_px: integer pixels; Gaussian pixel noise [px].
      z_const: the ``constant`` depth source's depth [m].
      gain: the vision gain.
      kp, ki: PI gains of the six joints [N m s/rad], [N m/rad].
      v_max, w_max_deg: camera twist saturation [m/s], [deg/s].
      continuity_rate: the continuity term's rate ``mu`` [1/s] (a per-episode
        value, ``episode.mu``), or null.
      damping_max: the arm's largest damping of its camera Jacobian's inverse
        (:class:`jaxservo.ArmSettings`; the arm backend only).
      settle_px: settling band on the largest vertex pixel error [px].
      settle_dwell_s: settling dwell [s]: an episode settled when the error
        stayed inside the band for at least this long up to its end (so an
        error that only enters the band in the last frames is not settled;
        :func:`jaxservo.vision_law.settling`).
      joint_limits: enforce joint limits as constraints (not differentiable)
        instead of flagging them.
      compare_rules: also run the same episode under each rule of
        :data:`COMPARED_RULES` (one vmapped batch) and report each one's settling.
      lens: the camera's lens distortion (null: the ideal pinhole of the MJCF's
        camera). Images are projected through it, and the controller, which is
        told the same lens unless a study factor says otherwise, undistorts.
      calibration: null (the controller is told the true camera and hand-eye
        transform), or the path (from the working directory) of a
        ``calibration.yaml`` written by ``jaxservo calibrate``: the controller's
        intrinsics, lens and hand-eye transform are then the calibrated ones.
      calibration_method: which of the file's hand-eye results to use (one of
        :data:`jaxservo.calibrate.HAND_EYE_METHODS`).
      seed: PRNG seed of the pixel noise.
      dtype: float32 or float64.
    """

    target: Literal["square", "cuboid"] = "square"
    desired_depth: float = 0.30
    desired_tilt_deg: tuple[float, float] = (0.0, 0.0)
    desired_roll_deg: float = 0.0
    initial_offset: tuple[float, float, float] = (0.03, -0.02, -0.15)
    initial_rotation_deg: tuple[float, float, float] = (4.0, -6.0, 30.0)
    duration: float = 20.0
    camera_rate: float = 30.0
    physics_dt: float = 0.001
    latency_frames: int = 0
    interaction: Literal["current", "desired", "mean", "paper", "constant"] = "paper"
    depth_source: Literal["true", "estimated", "constant"] = "estimated"
    depth_rule: str | None = None
    depth_method: Literal["paper", "refine"] = "paper"
    rounding: bool = True
    noise_px: float = 0.0
    z_const: float = 0.3
    gain: GainConfig = GainConfig()
    kp: tuple[float, float, float, float, float, float] = (200.0, 200.0, 100.0, 20.0, 20.0, 20.0)
    ki: tuple[float, float, float, float, float, float] = (2000.0, 2000.0, 1000.0, 200.0, 200.0, 200.0)
    v_max: float = 0.25
    w_max_deg: float = 30.0
    continuity_rate: float | None = None
    damping_max: float = 0.05
    settle_px: float = 1.0
    settle_dwell_s: float = 0.5
    joint_limits: bool = False
    compare_rules: bool = True
    lens: LensConfig | None = None
    calibration: str | None = None
    calibration_method: Literal["TSAI", "PARK", "HORAUD", "ANDREFF", "DANIILIDIS"] = "ANDREFF"
    seed: Seed = 0
    dtype: Literal["float32", "float64"] = "float64"

    def __post_init__(self):
        if self.depth_rule in LEGACY_RULES:
            form, source = rule_pair(self.depth_rule)
            warnings.warn(
                f"config field 'depth_rule: {self.depth_rule}' is deprecated: it means"
                f" 'interaction: {form}' and 'depth_source: {source}'",
                FutureWarning,
                stacklevel=3,
            )
            object.__setattr__(self, "interaction", form)
            object.__setattr__(self, "depth_source", source)
            object.__setattr__(self, "depth_rule", None)

    def check(self, prefix: str = "") -> None:
        p = prefix
        require(
            self.depth_rule is None,
            p + "depth_rule",
            "null, or (deprecated) one of " + ", ".join(DEPTH_RULES),
            self.depth_rule,
        )
        require(
            0.05 <= self.desired_depth <= 1.0,
            p + "desired_depth",
            "a depth in [0.05, 1] m",
            self.desired_depth,
        )
        require(0 < self.duration <= 600, p + "duration", "a duration in (0, 600] s", self.duration)
        require(0 < self.physics_dt <= 0.01, p + "physics_dt", "a time step in (0, 0.01] s", self.physics_dt)
        require(
            0 < self.camera_rate <= 0.5 / self.physics_dt,
            p + "camera_rate",
            f"a rate in (0, {0.5 / self.physics_dt:g}] Hz (at most half the physics rate)",
            self.camera_rate,
        )
        require(self.latency_frames in (0, 1), p + "latency_frames", "0 or 1", self.latency_frames)
        require(self.noise_px >= 0, p + "noise_px", "a noise level >= 0 px", self.noise_px)
        require(self.z_const > 0, p + "z_const", "a positive depth [m]", self.z_const)
        for name in ("kp", "ki"):
            for i, g in enumerate(getattr(self, name)):
                require(g > 0, f"{p}{name}[{i}]", "a positive gain", g)
        require(self.v_max > 0, p + "v_max", "a positive speed [m/s]", self.v_max)
        require(self.w_max_deg > 0, p + "w_max_deg", "a positive rate [deg/s]", self.w_max_deg)
        require(
            self.continuity_rate is None or self.continuity_rate > 0,
            p + "continuity_rate",
            "a positive rate or null",
            self.continuity_rate,
        )
        require(self.damping_max >= 0, p + "damping_max", "a damping >= 0", self.damping_max)
        require(self.settle_px > 0, p + "settle_px", "a positive band [px]", self.settle_px)
        require(self.settle_dwell_s >= 0, p + "settle_dwell_s", "a dwell >= 0 s", self.settle_dwell_s)
        self.gain.check(p + "gain.")
        if self.lens is not None:
            self.lens.check(p + "lens.")
        require(
            self.calibration is None or Path(self.calibration).is_file(),
            p + "calibration",
            "null or an existing calibration.yaml (written by jaxservo calibrate)",
            self.calibration,
        )

    def vision(self, *, threshold: float = 0.0) -> VisionSettings:
        """The vision law of this scenario (both simulators)."""
        from jaxservo.vision_law import VisionSettings

        return VisionSettings(
            rate=self.camera_rate,
            threshold=threshold,
            settle_px=self.settle_px,
            settle_dwell_s=self.settle_dwell_s,
            v_max=self.v_max,
            w_max=math.radians(self.w_max_deg),
            depth_method=self.depth_method,
        )

    def settings(self) -> ArmSettings:
        """The arm's loop settings of this scenario."""
        from jaxservo.sim_arm import ArmSettings

        return ArmSettings(vision=self.vision(), damping_max=self.damping_max)

    def frame_period(self, dt: float | None = None) -> float:
        """The camera frame period [s]: whole physics steps of ``dt`` (default
        ``physics_dt``, the arm's step) nearest ``1 / camera_rate``."""
        dt = self.physics_dt if dt is None else dt
        return self.settings().steps_per_frame(dt) * dt

    def frames(self, arm: Arm | None = None) -> int:
        """Camera frames in ``duration`` at the physics step of ``arm`` (default ``physics_dt``)."""
        return int(math.ceil(self.duration / self.frame_period(None if arm is None else arm.dt)))
