"""Control: the one home of the task-space controllers and their math.

- ``osc``: small pure numpy functions (no MuJoCo objects), tested on their own;
- ``impedance``: ``ActionLayout`` (``[command, gains]`` of a task), ``rotation_error`` and the
  ``ImpedanceController`` base (``set_command`` per control step, ``apply`` per substep);
- ``free_body``: ``FreeBodyController``, an object on its own joints (box tasks);
- ``arm``: ``OperationalSpaceController``, an arm's site with null-space posture (Franka tasks).
"""

from msvf_rl.control.arm import OperationalSpaceController
from msvf_rl.control.free_body import FreeBodyController
from msvf_rl.control.impedance import ActionLayout, ImpedanceController, rotation_error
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
    "ActionLayout",
    "FreeBodyController",
    "ImpedanceController",
    "OperationalSpaceController",
    "clip_by_norm",
    "critical_damping",
    "nullspace_torques",
    "opspace_matrices",
    "rotation_error",
    "saturate_torques",
    "stiffness_from_action",
    "task_space_force",
]
