"""SAC-Pose: structure-aware keypoints and 3D correspondences for relative object rotation.

A library: it never imports `render/` or `pipeline/`. One paper concept per module:
config, geometry, rope, attention, backbone, interaction, mask_head, keypoints, decoder,
perceptual, correspondence, heads, losses, model.

Names are re-exported lazily (PEP 562): `import sacpose.config`, which the pipeline's
params loader does in every render worker, must not pay for importing torch.
"""
from importlib import import_module

_EXPORTS = {
    "PRESETS": "config", "LossConfig": "config", "ModelConfig": "config", "model_preset": "config",
    "SACPose": "model",
    **{name: "geometry" for name in (
        "angular_error_deg", "axis_angle_to_matrix", "matrix_to_axis_angle", "matrix_to_quaternion",
        "matrix_to_rotation_6d", "quaternion_to_matrix", "random_rotations", "rot_z", "rotation_6d_to_matrix",
        "weighted_svd_rotation")},
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'sacpose' has no attribute {name!r}")
    return getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
