"""Pure torch geometry on R^n, SO(2) and SO(3): batched, float32/float64, differentiable."""

from .manifolds import (MANIFOLDS, POSE_DIM, POSITION_DIM, POSITION_MANIFOLD, ROTATION_DIM, ROTATION_SLICE,
                        TANGENT_DIM, goal_frame_log, goal_tangent_to_world, world_to_goal_tangent)
from .rotations import (ORTHO_TOL, QUAT_MIN_NORM, hat, matrix_to_quat, quat_multiply,
                        quat_to_matrix, quat_to_rotvec, so2_exp, so2_log, so3_exp,
                        so3_left_jacobian, so3_left_jacobian_inv, so3_log, wrap_angle)

__all__ = [
    "MANIFOLDS", "POSE_DIM", "POSITION_DIM", "POSITION_MANIFOLD", "ROTATION_DIM", "ROTATION_SLICE", "TANGENT_DIM", "ORTHO_TOL", "QUAT_MIN_NORM",
    "goal_frame_log", "goal_tangent_to_world", "world_to_goal_tangent",
    "hat", "matrix_to_quat", "quat_multiply", "quat_to_matrix", "quat_to_rotvec",
    "so2_exp", "so2_log", "so3_exp", "so3_log", "so3_left_jacobian", "so3_left_jacobian_inv",
    "wrap_angle",
]
