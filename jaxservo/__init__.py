"""jaxservo: differentiable image-based visual servoing in JAX.

Depth of feature points from a known geometric model (the paper's equations
(17)-(19)), a pinhole camera model with optional Brown-Conrady lens distortion
(OpenCV's, ``Distortion``), known object models, the IBVS law, a
batched free-flying camera, the paper's eye-in-hand arm in MJX, and Monte Carlo
studies over both (``StudyConfig``, ``run_study``), gain tuning by gradient
descent through the rollout (``TuneConfig``, ``run_tune``), and rendered images
with OpenCV vertex detection in the loop (``Renderer``, ``detect_square``,
``run_vision_depth``, ``servo_from_images``) through a sensor model
(``SensorModel``, ``apply_sensor``), fiducial targets (ArUco and AprilTag
markers and boards: ``detect_markers``, ``detect_board``), lens distortion in
rendered images, and camera and hand-eye calibration from rendered views of a
ChArUco board (``CalibrateConfig``, ``run_calibration``, ``load_calibration``). Every numerical
function is pure and written for one problem; batch it with ``jax.vmap`` and
compile it with ``jax.jit`` yourself.
"""

import importlib
import typing

if typing.TYPE_CHECKING:  # the real imports, for static tools; at run time see __getattr__
    from jaxservo.arm import (
        Arm,
        camera_jacobian,
        joint_velocity,
        load_mj_model,
        make_arm,
        manipulability,
        solve_ik,
    )
    from jaxservo.board_config import Board
    from jaxservo.calibrate import (
        CalibrationError,
        calibrate_intrinsics,
        detect_charuco,
        hand_eye,
        load_calibration,
        run_calibration,
    )
    from jaxservo.calibrate_config import HAND_EYE_METHODS, CalibrateConfig
    from jaxservo.camera import (
        Camera,
        camera_to_mujoco,
        denormalize,
        flea3,
        in_view,
        mujoco_to_camera,
        normalize,
        pixel_noise,
        project,
        quantize,
        ray,
        rotation_mujoco_to_camera,
        twist_mujoco_to_camera,
        undistort_pixels,
    )
    from jaxservo.config import ConfigError
    from jaxservo.depth import (
        DepthResult,
        TwoTripletResult,
        depth_from_face,
        depth_from_plane,
        depth_from_triplet,
        newton_triplet,
        refine_face,
        triplet_from_rays,
        two_triplet_depths,
    )
    from jaxservo.detect import Detection, detect_square
    from jaxservo.detect_config import DetectorConfig
    from jaxservo.distortion import Distortion, distort, undistort
    from jaxservo.fiducial import (
        BoardDetection,
        MarkerDetection,
        board_points,
        detect_board,
        detect_markers,
        grid_board,
        marker_face,
        marker_image,
        marker_points,
    )
    from jaxservo.fiducial_config import FiducialConfig
    from jaxservo.geometry import (
        FACE_PAIRS,
        TRIPLET_123,
        TRIPLET_124,
        Cuboid,
        PlanarPoints,
        Rectangle,
        Target,
        pair_distances,
        square,
        triplet_distances,
    )
    from jaxservo.ibvs import (
        Controller,
        ControllerFactory,
        ControllerState,
        Gain,
        constant_gain,
        depths_of,
        estimated_interaction,
        ibvs_controller,
        interaction_estimate,
        interaction_matrix,
        make_controller,
        pinv,
        pinv_apply,
        saturate,
    )
    from jaxservo.joint_control import PIGains, PIState, pi_torque
    from jaxservo.lens_config import LensConfig
    from jaxservo.p3p import p3p_candidates
    from jaxservo.render import (
        Renderer,
        RenderError,
        distort_image,
        distortion_maps,
        gl_backend,
        lens_margin,
        mujoco_camera,
    )
    from jaxservo.rules import DEPTH_RULES, DEPTH_SOURCES, INTERACTION_FORMS, LEGACY_RULES
    from jaxservo.runtime import configure_jax
    from jaxservo.sampling import face_points, sample_face_points, sample_face_pose
    from jaxservo.scenario import build_scenario, episodes_from, run_scenario
    from jaxservo.scenario_config import RunConfig
    from jaxservo.scene import board_model, board_pose, marker_target_model, marker_texture, set_board_pose
    from jaxservo.sensor import apply_sensor
    from jaxservo.sensor_config import SensorModel
    from jaxservo.sim_arm import ArmEpisode, ArmHistory, ArmRollout, ArmSettings
    from jaxservo.sim_arm import rollout as rollout_arm
    from jaxservo.sim_camera import VISP, Episode, History, Rollout, ServoSettings, visp_episode
    from jaxservo.sim_camera import rollout as rollout_camera
    from jaxservo.stats import (
        condition_summary,
        error_summary,
        format_condition_summary,
        interval_yerr,
        wilson_interval,
    )
    from jaxservo.study import episode_metrics
    from jaxservo.study_config import (
        DesignConfig,
        DesignFactors,
        PoseSampling,
        StudyConfig,
    )
    from jaxservo.study_folder import StudyError, load_study
    from jaxservo.study_runner import run_study
    from jaxservo.synthetic import square_image
    from jaxservo.transforms import Pose, se3_exp, so3_exp, so3_log, transform_points, world_to_camera
    from jaxservo.tune import EpisodeResult, episode_loss, loss_and_grad
    from jaxservo.tune_config import BaselineConfig, BoundConfig, LossConfig, TuneConfig
    from jaxservo.tune_runner import TuneError, load_tune, run_tune
    from jaxservo.vision import LensDetector, run_vision_depth, servo_from_images
    from jaxservo.vision_config import (
        BoardTargetConfig,
        MarkerTargetConfig,
        VisionDepthConfig,
        VisionServoConfig,
    )
    from jaxservo.vision_law import UNIT_CAMERA, Settling, VisionSettings

__version__ = "0.1.0"

#: The public names by the module that holds them: ``jaxservo.NAME`` imports
#: its module on first use, so ``import jaxservo`` (and a config module) does
#: not import JAX, MuJoCo or OpenCV.
_PUBLIC = {
    "jaxservo.arm": (
        "Arm",
        "camera_jacobian",
        "joint_velocity",
        "load_mj_model",
        "make_arm",
        "manipulability",
        "solve_ik",
    ),
    "jaxservo.board_config": ("Board",),
    "jaxservo.calibrate": (
        "CalibrationError",
        "calibrate_intrinsics",
        "detect_charuco",
        "hand_eye",
        "load_calibration",
        "run_calibration",
    ),
    "jaxservo.calibrate_config": (
        "HAND_EYE_METHODS",
        "CalibrateConfig",
    ),
    "jaxservo.camera": (
        "Camera",
        "camera_to_mujoco",
        "denormalize",
        "flea3",
        "in_view",
        "mujoco_to_camera",
        "normalize",
        "pixel_noise",
        "project",
        "quantize",
        "ray",
        "rotation_mujoco_to_camera",
        "twist_mujoco_to_camera",
        "undistort_pixels",
    ),
    "jaxservo.config": ("ConfigError",),
    "jaxservo.depth": (
        "DepthResult",
        "TwoTripletResult",
        "depth_from_face",
        "depth_from_plane",
        "depth_from_triplet",
        "newton_triplet",
        "refine_face",
        "triplet_from_rays",
        "two_triplet_depths",
    ),
    "jaxservo.detect": (
        "Detection",
        "detect_square",
    ),
    "jaxservo.detect_config": ("DetectorConfig",),
    "jaxservo.distortion": (
        "Distortion",
        "distort",
        "undistort",
    ),
    "jaxservo.fiducial": (
        "BoardDetection",
        "MarkerDetection",
        "board_points",
        "detect_board",
        "detect_markers",
        "grid_board",
        "marker_face",
        "marker_image",
        "marker_points",
    ),
    "jaxservo.fiducial_config": ("FiducialConfig",),
    "jaxservo.geometry": (
        "FACE_PAIRS",
        "TRIPLET_123",
        "TRIPLET_124",
        "Cuboid",
        "PlanarPoints",
        "Rectangle",
        "Target",
        "pair_distances",
        "square",
        "triplet_distances",
    ),
    "jaxservo.ibvs": (
        "Controller",
        "ControllerFactory",
        "ControllerState",
        "Gain",
        "constant_gain",
        "depths_of",
        "estimated_interaction",
        "ibvs_controller",
        "interaction_estimate",
        "interaction_matrix",
        "make_controller",
        "pinv",
        "pinv_apply",
        "saturate",
    ),
    "jaxservo.joint_control": (
        "PIGains",
        "PIState",
        "pi_torque",
    ),
    "jaxservo.lens_config": ("LensConfig",),
    "jaxservo.p3p": ("p3p_candidates",),
    "jaxservo.render": (
        "Renderer",
        "RenderError",
        "distort_image",
        "distortion_maps",
        "gl_backend",
        "lens_margin",
        "mujoco_camera",
    ),
    "jaxservo.rules": (
        "DEPTH_RULES",
        "DEPTH_SOURCES",
        "INTERACTION_FORMS",
        "LEGACY_RULES",
    ),
    "jaxservo.runtime": ("configure_jax",),
    "jaxservo.sampling": (
        "face_points",
        "sample_face_points",
        "sample_face_pose",
    ),
    "jaxservo.scenario": (
        "build_scenario",
        "episodes_from",
        "run_scenario",
    ),
    "jaxservo.scenario_config": ("RunConfig",),
    "jaxservo.scene": (
        "board_model",
        "board_pose",
        "marker_target_model",
        "marker_texture",
        "set_board_pose",
    ),
    "jaxservo.sensor": ("apply_sensor",),
    "jaxservo.sensor_config": ("SensorModel",),
    "jaxservo.sim_arm": (
        "ArmEpisode",
        "ArmHistory",
        "ArmRollout",
        "ArmSettings",
        "rollout_arm",
    ),
    "jaxservo.sim_camera": (
        "VISP",
        "Episode",
        "History",
        "Rollout",
        "ServoSettings",
        "visp_episode",
        "rollout_camera",
    ),
    "jaxservo.stats": (
        "condition_summary",
        "error_summary",
        "format_condition_summary",
        "interval_yerr",
        "wilson_interval",
    ),
    "jaxservo.study": ("episode_metrics",),
    "jaxservo.study_config": (
        "DesignConfig",
        "DesignFactors",
        "PoseSampling",
        "StudyConfig",
    ),
    "jaxservo.study_folder": ("StudyError", "load_study"),
    "jaxservo.study_runner": ("run_study",),
    "jaxservo.synthetic": ("square_image",),
    "jaxservo.transforms": (
        "Pose",
        "se3_exp",
        "so3_exp",
        "so3_log",
        "transform_points",
        "world_to_camera",
    ),
    "jaxservo.tune": (
        "EpisodeResult",
        "episode_loss",
        "loss_and_grad",
    ),
    "jaxservo.tune_config": (
        "BaselineConfig",
        "BoundConfig",
        "LossConfig",
        "TuneConfig",
    ),
    "jaxservo.tune_runner": (
        "TuneError",
        "load_tune",
        "run_tune",
    ),
    "jaxservo.vision": (
        "LensDetector",
        "run_vision_depth",
        "servo_from_images",
    ),
    "jaxservo.vision_config": (
        "BoardTargetConfig",
        "MarkerTargetConfig",
        "VisionDepthConfig",
        "VisionServoConfig",
    ),
    "jaxservo.vision_law": (
        "UNIT_CAMERA",
        "Settling",
        "VisionSettings",
    ),
}
#: Public names bound to another name in their module.
_RENAMED = {"rollout_arm": "rollout", "rollout_camera": "rollout"}
_MODULE_OF = {name: module for module, names in _PUBLIC.items() for name in names}

__all__ = [
    "Arm",
    "ArmEpisode",
    "ArmHistory",
    "ArmRollout",
    "ArmSettings",
    "BaselineConfig",
    "Board",
    "BoardDetection",
    "BoardTargetConfig",
    "BoundConfig",
    "CalibrateConfig",
    "CalibrationError",
    "Camera",
    "ConfigError",
    "Controller",
    "ControllerFactory",
    "ControllerState",
    "Cuboid",
    "DEPTH_RULES",
    "DEPTH_SOURCES",
    "DepthResult",
    "DesignConfig",
    "DesignFactors",
    "Detection",
    "DetectorConfig",
    "Distortion",
    "Episode",
    "EpisodeResult",
    "FACE_PAIRS",
    "FiducialConfig",
    "Gain",
    "HAND_EYE_METHODS",
    "History",
    "INTERACTION_FORMS",
    "LEGACY_RULES",
    "LensConfig",
    "LensDetector",
    "LossConfig",
    "MarkerDetection",
    "MarkerTargetConfig",
    "PIGains",
    "PIState",
    "PlanarPoints",
    "Pose",
    "PoseSampling",
    "Rectangle",
    "RenderError",
    "Renderer",
    "Rollout",
    "RunConfig",
    "SensorModel",
    "ServoSettings",
    "Settling",
    "StudyConfig",
    "StudyError",
    "TRIPLET_123",
    "TRIPLET_124",
    "Target",
    "TuneConfig",
    "TuneError",
    "TwoTripletResult",
    "UNIT_CAMERA",
    "VISP",
    "VisionDepthConfig",
    "VisionServoConfig",
    "VisionSettings",
    "apply_sensor",
    "board_model",
    "board_points",
    "board_pose",
    "build_scenario",
    "calibrate_intrinsics",
    "camera_jacobian",
    "camera_to_mujoco",
    "condition_summary",
    "configure_jax",
    "constant_gain",
    "denormalize",
    "depth_from_face",
    "depth_from_plane",
    "depth_from_triplet",
    "depths_of",
    "detect_board",
    "detect_charuco",
    "detect_markers",
    "detect_square",
    "distort",
    "distort_image",
    "distortion_maps",
    "episode_loss",
    "episode_metrics",
    "episodes_from",
    "error_summary",
    "estimated_interaction",
    "face_points",
    "flea3",
    "format_condition_summary",
    "gl_backend",
    "grid_board",
    "hand_eye",
    "ibvs_controller",
    "in_view",
    "interaction_estimate",
    "interaction_matrix",
    "interval_yerr",
    "joint_velocity",
    "lens_margin",
    "load_calibration",
    "load_mj_model",
    "load_study",
    "load_tune",
    "loss_and_grad",
    "make_arm",
    "make_controller",
    "manipulability",
    "marker_face",
    "marker_image",
    "marker_points",
    "marker_target_model",
    "marker_texture",
    "mujoco_camera",
    "mujoco_to_camera",
    "newton_triplet",
    "normalize",
    "p3p_candidates",
    "pair_distances",
    "pi_torque",
    "pinv",
    "pinv_apply",
    "pixel_noise",
    "project",
    "quantize",
    "ray",
    "refine_face",
    "rollout_arm",
    "rollout_camera",
    "rotation_mujoco_to_camera",
    "run_calibration",
    "run_scenario",
    "run_study",
    "run_tune",
    "run_vision_depth",
    "sample_face_points",
    "sample_face_pose",
    "saturate",
    "se3_exp",
    "servo_from_images",
    "set_board_pose",
    "so3_exp",
    "so3_log",
    "solve_ik",
    "square",
    "square_image",
    "transform_points",
    "triplet_distances",
    "triplet_from_rays",
    "twist_mujoco_to_camera",
    "two_triplet_depths",
    "undistort",
    "undistort_pixels",
    "visp_episode",
    "wilson_interval",
    "world_to_camera",
]


def __getattr__(name: str):
    """``jaxservo.NAME``: a public name, imported from its module on first use
    (then bound here), or the submodule ``jaxservo.NAME``."""
    module = _MODULE_OF.get(name)
    if module is None:
        if not name.startswith("__"):
            try:
                return importlib.import_module(f"{__name__}.{name}")
            except ModuleNotFoundError as e:
                if e.name != f"{__name__}.{name}":
                    raise
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), _RENAMED.get(name, name))
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    """The public names and what is bound here."""
    return sorted(set(globals()) | set(__all__))
