"""The action layout and the impedance law shared by every task-space controller.

A controller turns the policy's action into generalised forces on one body (``FreeBodyController``:
an object on its own joints; ``OperationalSpaceController``: an arm holding the object). Like
robosuite's OSC it has two halves:

- ``set_command(action, pose)`` once per control step: parse ``[command (C), gains (G)]``
  (``ActionLayout``), scale the linear and angular command parts into their norm limits
  (direction kept), command the rotation with the linear controller ``-rotation_error(pose)``
  when ``learn_rotation=False``, evaluate the dynamics that are held for the control step
  (``update_dynamics``: Lambda, and for an arm J, M, N) and set the gains: nominal, or with
  ``vic`` from the gain actions (``stiffness_from_action``), ``kd = 2 sqrt(kp)``;
- ``apply()`` every physics substep: ``F = Lambda (kp a - kd xdot)`` from the current
  velocity, written into MuJoCo's inputs (``qfrc_applied`` or the motors' ``ctrl``).

Gains are mass-normalised (they act on accelerations; Lambda turns them into forces), see
``msvf_rl.control.osc``. A controller is bound to one ``MjModel``/``MjData`` (``bind``, called by
the task after compiling) and caches raw array views: dm_control's property chain costs about a
microsecond per access, and ``apply`` runs every substep.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field

import mujoco
import numpy as np

from msvf_rl.control.osc import clip_by_norm, stiffness_from_action, task_space_force
from msvf_rl.geometry import POSITION_DIM, ROTATION_DIM, wrap_angle

# The full pose manifolds of an object (a rotation part always).
OBJECT_MANIFOLDS = ("R2xSO2", "R3xSO3")


def rotation_error(pose: np.ndarray, manifold: str) -> np.ndarray:
    """Rotation part of the goal-frame tangent (identity goal): 2D [wrap(theta)], 3D the
    rotation vector of the object quaternion (short way, angle in [0, pi])."""
    if manifold == "R2xSO2":
        return np.array([wrap_angle(pose[2], validate=False)])
    rv = np.empty(3)
    mujoco.mju_quat2Vel(rv, np.ascontiguousarray(pose[3:7], dtype=np.float64), 1.0)
    return rv


@dataclass(frozen=True)
class ActionLayout:
    """``[command (C), gains (G)]`` of a task on ``manifold`` (docs/ARCHITECTURE.md).

    C = task dims (position then rotation), or only the position part with
    ``learn_rotation=False``; G = task dims with ``vic``, else 0. ``limits`` = (linear,
    angular) maxima of the command norms.
    """

    manifold: str
    limits: tuple[float, float]
    vic: bool = False
    learn_rotation: bool = True
    n_lin: int = field(init=False)
    n_rot: int = field(init=False)
    task_dim: int = field(init=False)
    command_dim: int = field(init=False)
    gain_dim: int = field(init=False)
    action_dim: int = field(init=False)
    lin_limit: float = field(init=False)
    ang_limit: float = field(init=False)

    def __post_init__(self):
        if self.manifold not in OBJECT_MANIFOLDS:
            raise ValueError(f"manifold must be one of {list(OBJECT_MANIFOLDS)}, got {self.manifold!r}")
        lin, ang = (float(v) for v in self.limits)
        if not (lin > 0 and ang > 0):
            raise ValueError(f"limits must be two norms > 0 (linear, angular), got {self.limits!r}")
        n_lin, n_rot = POSITION_DIM[self.manifold], ROTATION_DIM[self.manifold]
        command_dim = n_lin + n_rot if self.learn_rotation else n_lin
        gain_dim = n_lin + n_rot if self.vic else 0
        values = dict(limits=(lin, ang), vic=bool(self.vic), learn_rotation=bool(self.learn_rotation),
                      n_lin=n_lin, n_rot=n_rot, task_dim=n_lin + n_rot, command_dim=command_dim,
                      gain_dim=gain_dim, action_dim=command_dim + gain_dim, lin_limit=lin, ang_limit=ang)
        for name, value in values.items():
            object.__setattr__(self, name, value)


class ImpedanceController(abc.ABC):
    """Task-space impedance ``F = Lambda (kp a - kd xdot)`` on one body; see the module docstring.

    Public state (read by tests and recordings, written by ``set_command``): ``command`` (D,)
    the clipped task command ``a``, ``kp``/``kd`` (D,) this control step's mass-normalised
    gains, ``kp_nominal`` (D,) the gains without VIC, ``Lambda`` (D, D) the task inertia.
    Subclasses implement ``bind(model, data, ...)`` (set ``kp_nominal`` if not given here, and
    call ``_mark_bound``), ``update_dynamics``, ``task_velocity``, ``add_task_velocity`` and
    ``_apply_task_force``.
    """

    def __init__(self, layout: ActionLayout, kp_nominal=None):
        self.layout = layout
        D = layout.task_dim
        self.kp_nominal = None if kp_nominal is None else self._task_vector(kp_nominal, "kp_nominal")
        self.command = np.zeros(D)
        self.kp = np.zeros(D)
        self.kd = np.zeros(D)
        self.Lambda = np.eye(D)
        self._bound = False

    def _task_vector(self, value, name: str) -> np.ndarray:
        v = np.array(value, dtype=np.float64)  # a copy: the caller's array stays theirs
        D = self.layout.task_dim
        if v.shape != (D,) or not (np.isfinite(v).all() and (v > 0).all()):
            raise ValueError(f"{name} must be {D} finite gains > 0 (one per {self.layout.manifold} task "
                             f"dimension), got {value!r}")
        return v

    def _mark_bound(self) -> None:
        self._bound = True

    # ------------------------------------------------------------------ per control step
    def set_command(self, action: np.ndarray, pose: np.ndarray) -> None:
        """Parse and clip ``action`` (action_dim,), hold the dynamics and set the gains for the
        coming substeps. ``pose`` is the object pose the policy observed (the env's ``pose``
        layout): the linear rotation controller of ``learn_rotation=False`` reads it."""
        if not self._bound:
            raise RuntimeError(f"{type(self).__name__}.set_command before bind(): the task binds "
                               "its controller to the physics in after_compile")
        L = self.layout
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (L.action_dim,):
            raise ValueError(f"action must have shape ({L.action_dim},) (command {L.command_dim} + gains "
                             f"{L.gain_dim}), got {a.shape}")
        nl, C, D = L.n_lin, L.command_dim, L.task_dim
        self.command[:nl] = clip_by_norm(a[:nl], L.lin_limit)
        if L.learn_rotation:
            rot_cmd = a[nl:D]
        else:
            rot_cmd = -rotation_error(pose, L.manifold)
        self.command[nl:] = clip_by_norm(rot_cmd, L.ang_limit)
        self.update_dynamics()
        if L.vic:
            self.kp[:] = stiffness_from_action(a[C:C + D], self.kp_nominal)
        else:
            self.kp[:] = self.kp_nominal
        # kd = 2 sqrt(kp) on mass-normalised gains is 2 sqrt(m Kp) in force units.
        np.sqrt(self.kp, out=self.kd)
        self.kd *= 2.0

    @abc.abstractmethod
    def update_dynamics(self) -> None:
        """Evaluate what is held for the control step (``Lambda``; an arm's J, M, N) at the
        current state."""

    @abc.abstractmethod
    def add_task_velocity(self, dv: np.ndarray) -> None:
        """Change the body's world-frame task velocity (v, omega) by ``dv`` (D,) (a push);
        called after ``set_command``."""

    # ------------------------------------------------------------------ per substep
    def apply(self) -> None:
        """Recompute ``F = Lambda (kp a - kd xdot)`` from the current velocity and write it."""
        self._apply_task_force(task_space_force(self.Lambda, self.kp, self.kd, self.command,
                                                self.task_velocity()))

    @abc.abstractmethod
    def task_velocity(self) -> np.ndarray:
        """World-frame task velocity (v, omega) of the body, (D,) (may be a reused buffer)."""

    @abc.abstractmethod
    def _apply_task_force(self, wrench: np.ndarray) -> None:
        """Write the world-frame task wrench (D,) as generalised forces or motor torques."""
