"""Operational-space control math: small pure numpy functions, one robot at a time."""

from msvf_rl.control.osc import (
    clip_by_norm,
    critical_damping,
    nullspace_torques,
    opspace_matrices,
    saturate_torques,
    stiffness_from_action,
    task_space_force,
)

__all__ = [
    "clip_by_norm",
    "critical_damping",
    "nullspace_torques",
    "opspace_matrices",
    "saturate_torques",
    "stiffness_from_action",
    "task_space_force",
]
