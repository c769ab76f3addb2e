"""Impedance control of a free object on its own joints (the box tasks).

The body moves on slide joints x, y (and z) plus a hinge about z (R2xSO2) or a ball joint
(R3xSO3), all on one frame, so the task Jacobian is J = blockdiag(I, R): MuJoCo's ball-joint
qvel and generalised forces are in the body frame, the task (and the action) in the world
frame, omega = R omega_body and tau_body = R^T tau. The task inertia is constant,
Lambda = diag(mass, ..., rotational inertia), and the controller writes ``J^T F`` into
``qfrc_applied`` (not ``xfrc_applied``: that would show up in ``cfrc_ext``, which the tasks read
as the contact wrench).

Gains are given in force units (thesis appendix A: Kp 100 N/m, 25 Nm/rad) and normalised by
the diagonal of Lambda, so ``F = Kp a - 2 sqrt(m Kp) xdot`` and the steady free-space speed is
``sqrt(Kp / m) a / 2``.
"""

from __future__ import annotations

import mujoco
import numpy as np

from msvf_rl.control.impedance import ActionLayout, ImpedanceController


class FreeBodyController(ImpedanceController):
    """Impedance control of one free body through generalised forces on its joints.

    Args:
      layout: the action layout (its manifold: R2xSO2 for slides x, y + hinge z, R3xSO3 for
        slides x, y, z + ball).
      kp_force: nominal stiffness per task dimension in force units (N/m, Nm/rad).

    ``bind(model, data, qpos_adr, dof_adr, body_id)``: the joints' first qpos and dof address
    (the joints are consecutive: slides, then the hinge or ball) and the body, whose mass and
    inertia give Lambda and ``kp_nominal = kp_force / diag(Lambda)``.
    """

    def __init__(self, layout: ActionLayout, kp_force):
        super().__init__(layout)
        self.kp_force = self._task_vector(kp_force, "kp_force")
        self._planar = layout.manifold == "R2xSO2"
        self._xdot = np.zeros(layout.task_dim)
        self._tmp3 = np.zeros(3)
        self._qinv = np.zeros(4)

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData, qpos_adr: int, dof_adr: int,
             body_id: int) -> None:
        L = self.layout
        nq = L.n_lin + (1 if self._planar else 4)
        qa, da = int(qpos_adr), int(dof_adr)
        self._qpos = data.qpos[qa:qa + nq]
        self._qvel = data.qvel[da:da + L.task_dim]
        self._qfrc = data.qfrc_applied[da:da + L.task_dim]
        inertia = np.asarray(model.body_inertia[body_id], dtype=np.float64)
        rot_inertia = [inertia[2]] if self._planar else list(inertia)
        self.Lambda = np.diag([float(model.body_mass[body_id])] * L.n_lin + rot_inertia)
        self.kp_nominal = self.kp_force / np.diag(self.Lambda)
        self._mark_bound()

    def update_dynamics(self) -> None:
        """Nothing to do: Lambda of a free body is constant (set in ``bind``)."""

    def task_velocity(self) -> np.ndarray:
        if self._planar:
            return self._qvel
        xd, qv = self._xdot, self._qvel
        xd[:3] = qv[:3]
        mujoco.mju_rotVecQuat(self._tmp3, qv[3:], self._qpos[3:])
        xd[3:] = self._tmp3
        return xd

    def _apply_task_force(self, wrench: np.ndarray) -> None:
        if self._planar:
            self._qfrc[:] = wrench
            return
        self._qfrc[:3] = wrench[:3]
        mujoco.mju_negQuat(self._qinv, self._qpos[3:])
        mujoco.mju_rotVecQuat(self._tmp3, wrench[3:], self._qinv)
        self._qfrc[3:] = self._tmp3

    def add_task_velocity(self, dv: np.ndarray) -> None:
        if self._planar:
            self._qvel += dv
            return
        self._qvel[:3] += dv[:3]
        mujoco.mju_negQuat(self._qinv, self._qpos[3:])  # ball-joint qvel is in the body frame
        mujoco.mju_rotVecQuat(self._tmp3, dv[3:], self._qinv)
        self._qvel[3:] += self._tmp3
