"""Goal-frame log map and its adjoint on R^n, R^2 x SO(2) and R^3 x SO(3).

Pose layouts: "R2": (x, y); "R2xSO2": (x, y, theta); "R3": (x, y, z);
"R3xSO3": (x, y, z, qw, qx, qy, qz). Tangent layout: (position..., rotation...).
The goal pose defaults to the identity pose at the origin and broadcasts against the pose.
"""

from __future__ import annotations

import torch

from .rotations import (check_finite, check_quat, check_shape, quat_multiply, quat_to_matrix,
                        quat_to_rotvec, so3_left_jacobian, so3_left_jacobian_inv, wrap_angle)

MANIFOLDS = ("R2", "R2xSO2", "R3", "R3xSO3")
TANGENT_DIM = {"R2": 2, "R2xSO2": 3, "R3": 3, "R3xSO3": 6}
POSE_DIM = {"R2": 2, "R2xSO2": 3, "R3": 3, "R3xSO3": 7}
# The tangent vector is (position..., rotation...): how many of each, and where the rotation
# coordinates sit (None: no rotation part).
POSITION_DIM = {"R2": 2, "R2xSO2": 2, "R3": 3, "R3xSO3": 3}
ROTATION_DIM = {"R2": 0, "R2xSO2": 1, "R3": 0, "R3xSO3": 3}
ROTATION_SLICE: dict[str, slice | None] = {
    m: (slice(POSITION_DIM[m], TANGENT_DIM[m]) if ROTATION_DIM[m] else None) for m in MANIFOLDS}
# The manifold of the position part alone (a policy that does not learn the rotation).
POSITION_MANIFOLD = {"R2": "R2", "R2xSO2": "R2", "R3": "R3", "R3xSO3": "R3"}


def _check(manifold: str, validate: bool, **tensors: torch.Tensor | None) -> None:
    """Keyword names ending in "pose" are poses, the others tangent vectors."""
    if manifold not in TANGENT_DIM:
        raise ValueError(f"unknown manifold {manifold!r}; valid names: {', '.join(MANIFOLDS)}")
    if validate:
        for name, x in tensors.items():
            if x is not None:
                dim = (POSE_DIM if name.endswith("pose") else TANGENT_DIM)[manifold]
                check_shape(x, (dim,), f"{name} on {manifold}")
                check_finite(x, f"{name} on {manifold}")


def _goal_rotation(goal_pose: torch.Tensor | None, validate: bool) -> torch.Tensor | None:
    return None if goal_pose is None else quat_to_matrix(goal_pose[..., 3:], validate=validate)


def goal_frame_log(pose: torch.Tensor, manifold: str, goal_pose: torch.Tensor | None = None,
                   *, validate: bool = True) -> torch.Tensor:
    """Pose -> goal-frame tangent vector x_hat (the stable field is x_hat_dot = -x_hat).

    Position: p - p_goal; SO(2): wrap(theta - theta_goal); SO(3): so3_log(R_goal^T R).
    On "R2" and "R3" without a goal, the pose itself is returned (no copy).
    """
    _check(manifold, validate, pose=pose, goal_pose=goal_pose)
    x = pose if goal_pose is None else pose - goal_pose  # only its position part is kept
    if manifold in ("R2", "R3"):
        return x
    if manifold == "R2xSO2":
        return torch.cat([x[..., :2], wrap_angle(x[..., 2:], validate=False)], dim=-1)
    # In quaternions: conj(q_goal) * q is R_goal^T R, and skipping matrices is ~3x cheaper.
    q = pose[..., 3:]
    if validate:
        check_quat(q, "pose quaternion")
    if goal_pose is not None:
        q_goal = goal_pose[..., 3:]
        if validate:
            check_quat(q_goal, "goal_pose quaternion")
        q = quat_multiply(q_goal * q_goal.new_tensor([1, -1, -1, -1]), q, validate=False)  # checked above
    r = quat_to_rotvec(q, validate=False)
    return torch.cat(torch.broadcast_tensors(x[..., :3], r), dim=-1)


def goal_tangent_to_world(x_hat: torch.Tensor, x_hat_dot: torch.Tensor, manifold: str,
                          goal_pose: torch.Tensor | None = None, *,
                          validate: bool = True) -> torch.Tensor:
    """Goal-frame tangent velocity x_hat_dot at x_hat -> world-frame command (v, omega).

    Position and SO(2) parts are unchanged (p = p_goal + x, theta = theta_goal + x).
    SO(3): with R = R_goal exp(r), R_dot R^T = R_goal (d/dt exp(r)) exp(r)^T R_goal^T
    = R_goal hat(J_l(r) r_dot) R_goal^T = hat(R_goal J_l(r) r_dot), using the defining
    property of the left Jacobian, so omega_world = R_goal J_l(r) r_dot (world frame).
    """
    _check(manifold, validate, x_hat=x_hat, x_hat_dot=x_hat_dot, goal_pose=goal_pose)
    if manifold != "R3xSO3":
        return x_hat_dot
    r, r_dot = x_hat[..., 3:], x_hat_dot[..., 3:]
    omega = (so3_left_jacobian(r, validate=False) @ r_dot[..., None])[..., 0]
    R_goal = _goal_rotation(goal_pose, validate)
    if R_goal is not None:
        omega = (R_goal @ omega[..., None])[..., 0]
    return torch.cat(torch.broadcast_tensors(x_hat_dot[..., :3], omega), dim=-1)


def world_to_goal_tangent(x_hat: torch.Tensor, world_velocity: torch.Tensor, manifold: str,
                          goal_pose: torch.Tensor | None = None, *,
                          validate: bool = True) -> torch.Tensor:
    """Inverse of `goal_tangent_to_world`: r_dot = J_l(r)^-1 R_goal^T omega_world."""
    _check(manifold, validate, x_hat=x_hat, world_velocity=world_velocity, goal_pose=goal_pose)
    if manifold != "R3xSO3":
        return world_velocity
    omega = world_velocity[..., 3:]
    R_goal = _goal_rotation(goal_pose, validate)
    if R_goal is not None:
        omega = (R_goal.transpose(-1, -2) @ omega[..., None])[..., 0]
    r_dot = (so3_left_jacobian_inv(x_hat[..., 3:], validate=False) @ omega[..., None])[..., 0]
    return torch.cat(torch.broadcast_tensors(world_velocity[..., :3], r_dot), dim=-1)
