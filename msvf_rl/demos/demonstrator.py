"""Scripted insertion demonstrators: line the object up with the opening, then slide it in.

A demonstrator is a state-feedback field on the goal-frame tangent vector ``x_hat`` (layout
``(position..., rotation...)``), privileged only in that it knows the task's insertion axis and
how far out along it the object clears the fixture (``pre``)::

    m = sqrt(|lateral|^2 / lateral_tol^2 + |rotation|^2 / rotation_tol^2)   (misalignment)
    w = exp(-m^2)                                                            (1 when aligned)
    target along the axis  a* = pre * (1 - w)
    field = -gain * (lateral, a - a*, rotation)

Far from alignment the object is held ``pre`` out along the axis while the lateral and
rotation errors decay; once aligned, ``a*`` goes to 0 and it slides in.

With a ``detour`` (Box2D: starts behind or beside the slot), an object that is not yet in front
of the fixture (axis coordinate below ``front``) first moves out sideways, away from the
insertion axis, to ``side`` (clear of the fixture), then forward past ``front``, where the
field above takes over; the two blend smoothly (logistic weights of width ``blend``), so this
too is one field of the state::

    f = 1 - (1 - sigmoid((a - front) / blend)) (1 - sigmoid((0.1 - |lateral|) / blend) sigmoid((a + 0.1) / blend))
                                              (1 in front of the fixture, or in the opening's corridor)
    c = sigmoid((|lateral| - side) / side_blend)   (1 clear of it sideways; side_blend: blend by default)
    around = -gain * (lateral - (side + 0.05) lateral / |lateral|,  c (a - front - 0.15),  rotation)
    field = f * (the field above) + (1 - f) * around

Being a function of the state only (no phases), it is the kind of field a stable vector field
can represent, so an MSVF can be fitted to its demonstrations (``msvf_rl.pretrain``).

The command is ``goal_tangent_to_world(x_hat, field)``, the same map the nominal policies
use, and goes through the same env and controller (the env clips it to the task limits).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from msvf_rl.geometry import ROTATION_SLICE, TANGENT_DIM, goal_tangent_to_world

__all__ = ["DEMONSTRATORS", "DemoGeometry", "ScriptedInsertion", "demonstrator_for"]


@dataclass(frozen=True)
class DemoGeometry:
    """The task's pose ``manifold`` and where its opening is: insertion ``axis`` (index into the position part; the object
    enters moving towards -axis) and the clearance distance ``pre`` (m) along it."""

    manifold: str
    axis: int
    pre: float
    gain: float = 4.0
    lateral_tol: float = 0.002
    rotation_tol: float = 0.01
    detour: tuple[float, float] | None = None  # (front, side): go round the fixture (module docstring)
    blend: float = 0.02
    side_blend: float | None = None  # width of the "clear sideways" weight (default: blend)


# Fixture geometry per task (msvf_rl/envs/box_tasks.py, franka_tasks.py):
# box2d: 0.25 m box, slot front face at x = 0.125 -> the box clears it for x > 0.25;
# box3d: hole rim at z = 0.125 -> z > 0.25; franka_box: peg bottom 0.075 below its centre,
# block top at z = -0.025 -> z > 0.05; franka_ubongo: piece bottom 0.038 below its centre,
# neighbours' tops at z = 0.038 -> z > 0.076. ``pre`` adds 5-10 cm of margin. Box2D's detour:
# the slot's blocks span |y| <= 0.5 and x <= 0.125; the box (half size 0.125, half diagonal 0.18)
# is in front of them for x > 0.25 and beside them for |y| > 0.68.
DEMONSTRATORS: dict[str, DemoGeometry] = {
    "box2d": DemoGeometry("R2xSO2", axis=0, pre=0.35, detour=(0.27, 0.72), blend=0.01),
    "box3d": DemoGeometry("R3xSO3", axis=2, pre=0.35),
    # The Panda's OSC (Kp 150, Kd 2 sqrt(Kp)) moves at ~6 x the command: a gain of 4 would close
    # the loop in 2 control steps and oscillate (measured: 0 of 50 inserted); 1.5 inserts 50/50,
    # with tolerances the arm's few-mm steady-state error can meet.
    "franka_box": DemoGeometry("R3xSO3", axis=2, pre=0.12, gain=1.5, lateral_tol=0.004, rotation_tol=0.02),
    "franka_ubongo": DemoGeometry("R3xSO3", axis=2, pre=0.13, gain=1.5, lateral_tol=0.004, rotation_tol=0.02),
}


def demonstrator_for(task: str) -> DemoGeometry:
    if task not in DEMONSTRATORS:
        raise ValueError(f"no scripted demonstrator for task {task!r}; available: {sorted(DEMONSTRATORS)}")
    return DEMONSTRATORS[task]


class ScriptedInsertion(nn.Module):
    """``x_hat -> (world command, goal-frame field)`` of the demonstrator (module docstring).

    ``gain_dim`` zeros are appended to the command for tasks with variable impedance (the
    nominal stiffness), so the output is a full action.
    """

    def __init__(self, manifold: str, geometry: DemoGeometry, gain_dim: int = 0) -> None:
        super().__init__()
        if manifold not in TANGENT_DIM:
            raise ValueError(f"unknown manifold {manifold!r}; valid: {sorted(TANGENT_DIM)}")
        self.manifold, self.geometry, self.gain_dim = manifold, geometry, int(gain_dim)
        self.dim = TANGENT_DIM[manifold]
        rot = ROTATION_SLICE[manifold]
        self.n_lin = self.dim if rot is None else rot.start
        if not 0 <= geometry.axis < self.n_lin:
            raise ValueError(f"axis {geometry.axis} is not a position index of {manifold!r}")

    def field(self, x_hat: torch.Tensor) -> torch.Tensor:
        g = self.geometry
        pos, rot = x_hat[..., : self.n_lin], x_hat[..., self.n_lin :]
        lateral = torch.cat([pos[..., : g.axis], pos[..., g.axis + 1 :]], dim=-1)
        m2 = (lateral * lateral).sum(-1) / g.lateral_tol**2 + (rot * rot).sum(-1) / g.rotation_tol**2
        target = x_hat.new_zeros(x_hat.shape)
        target[..., g.axis] = g.pre * (1.0 - torch.exp(-m2))
        field = -g.gain * (x_hat - target)
        if g.detour is None:
            return field
        front, side = g.detour
        a = pos[..., g.axis]
        norm = lateral.norm(dim=-1, keepdim=True)
        away = torch.where(norm > 1e-6, lateral / norm.clamp_min(1e-6), torch.ones_like(lateral) / lateral.shape[-1] ** 0.5)
        # In front of the fixture, or lined up with the opening and not behind the fixture's
        # back (sliding in: the axis coordinate falls below ``front`` there too).
        lined_up = torch.sigmoid((0.1 - norm.squeeze(-1)) / g.blend) * torch.sigmoid((a + 0.1) / g.blend)
        in_front = (1.0 - (1.0 - torch.sigmoid((a - front) / g.blend)) * (1.0 - lined_up)).unsqueeze(-1)
        clear = torch.sigmoid((norm.squeeze(-1) - side) / (g.side_blend or g.blend))
        around = x_hat.clone()
        lat_idx = [i for i in range(self.n_lin) if i != g.axis]
        around[..., lat_idx] = lateral - (side + 0.05) * away
        around[..., g.axis] = clear * (a - front - 0.15)
        return in_front * field + (1.0 - in_front) * (-g.gain * around)

    def forward(self, x_hat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        field = self.field(x_hat)
        command = goal_tangent_to_world(x_hat, field, self.manifold)
        if self.gain_dim:
            command = torch.cat([command, command.new_zeros(*command.shape[:-1], self.gain_dim)], dim=-1)
        return command, field
