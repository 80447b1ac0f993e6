"""SE(2) and 2D similarity maths, batched over leading axes."""

from tt_viz.geometry.se2 import (
    angle_from_direction,
    apply_transform,
    check_transform,
    compose,
    direction_from_angle,
    invert,
    pose_from_transform,
    rotation_matrix,
    transform_from_pose,
    wrap_angle,
)

__all__ = [
    "angle_from_direction",
    "apply_transform",
    "check_transform",
    "compose",
    "direction_from_angle",
    "invert",
    "pose_from_transform",
    "rotation_matrix",
    "transform_from_pose",
    "wrap_angle",
]
