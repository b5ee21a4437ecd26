"""jaxservo: differentiable image-based visual servoing in JAX.

Depth of feature points from a known geometric model (the paper's equations
(17)-(19)), a pinhole camera model, known object models, the IBVS law and a
batched free-flying camera. Every numerical
function is pure and written for one problem; batch it with ``jax.vmap`` and
compile it with ``jax.jit`` yourself.
"""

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
)
from jaxservo.depth import (
    DepthResult,
    TwoTripletResult,
    depth_from_face,
    depth_from_triplet,
    newton_triplet,
    refine_face,
    triplet_from_rays,
    two_triplet_depths,
)
from jaxservo.geometry import (
    FACE_PAIRS,
    TRIPLET_123,
    TRIPLET_124,
    Cuboid,
    Rectangle,
    pair_distances,
    square,
    triplet_distances,
)
from jaxservo.ibvs import (
    DEPTH_RULES,
    Controller,
    ControllerState,
    Gain,
    constant_gain,
    estimated_interaction,
    ibvs_controller,
    interaction_matrix,
    pinv,
    pinv_apply,
    saturate,
)
from jaxservo.p3p import p3p_candidates
from jaxservo.sampling import face_points, sample_face_points, sample_face_pose
from jaxservo.sim_camera import VISP, Episode, History, Rollout, ServoSettings, Target
from jaxservo.sim_camera import rollout as rollout_camera
from jaxservo.transforms import se3_exp, so3_exp, transform_points

__version__ = "0.1.0"

__all__ = [
    "DEPTH_RULES",
    "Controller",
    "ControllerState",
    "Gain",
    "constant_gain",
    "estimated_interaction",
    "ibvs_controller",
    "interaction_matrix",
    "pinv",
    "pinv_apply",
    "Episode",
    "History",
    "Rollout",
    "ServoSettings",
    "Target",
    "VISP",
    "rollout_camera",
    "saturate",
    "se3_exp",
    "Camera",
    "Cuboid",
    "DepthResult",
    "FACE_PAIRS",
    "Rectangle",
    "TRIPLET_123",
    "TRIPLET_124",
    "TwoTripletResult",
    "camera_to_mujoco",
    "denormalize",
    "depth_from_face",
    "depth_from_triplet",
    "face_points",
    "flea3",
    "in_view",
    "mujoco_to_camera",
    "newton_triplet",
    "normalize",
    "p3p_candidates",
    "pair_distances",
    "pixel_noise",
    "project",
    "quantize",
    "ray",
    "refine_face",
    "rotation_mujoco_to_camera",
    "sample_face_pose",
    "sample_face_points",
    "so3_exp",
    "square",
    "transform_points",
    "triplet_distances",
    "triplet_from_rays",
    "twist_mujoco_to_camera",
    "two_triplet_depths",
]
