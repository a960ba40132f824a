"""SAC-Pose: structure-aware keypoints and 3D correspondences for relative object rotation.

A library: it never imports `render/` or `pipeline/`. One paper concept per module:
config, geometry, rope, attention, backbone, interaction, mask_head, keypoints, decoder,
perceptual, correspondence, heads, losses, model.
"""

from .config import PRESETS, LossConfig, ModelConfig, model_preset
from .geometry import (angular_error_deg, axis_angle_to_matrix, matrix_to_axis_angle, matrix_to_quaternion,
                       matrix_to_rotation_6d, quaternion_to_matrix, random_rotations, rot_z,
                       rotation_6d_to_matrix, weighted_svd_rotation)
from .model import SACPose

__all__ = [
    "PRESETS", "LossConfig", "ModelConfig", "SACPose", "model_preset",
    "angular_error_deg", "axis_angle_to_matrix", "matrix_to_axis_angle", "matrix_to_quaternion",
    "matrix_to_rotation_6d", "quaternion_to_matrix", "random_rotations", "rot_z",
    "rotation_6d_to_matrix", "weighted_svd_rotation",
]
