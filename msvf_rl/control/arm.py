"""Operational-space control of an arm's site with null-space posture control (the Franka tasks).

The robot's numbers (rest posture, torque limits, joint damping) are arguments: this module
knows no robot; ``msvf_rl.envs.franka_tasks`` passes the Panda's.
"""

from __future__ import annotations

import mujoco
import numpy as np

from msvf_rl.control.impedance import ActionLayout, ImpedanceController
from msvf_rl.control.osc import nullspace_torques, opspace_matrices, saturate_torques


class OperationalSpaceController(ImpedanceController):
    """OSC with null-space posture control for an n-dof arm:

        tau = J^T Lambda (kp * a - kd * xdot) + N^T M (kp_null (q_rest - q) - kd_null qdot)

    clipped per joint to the torque limits by the motors (robosuite's and IsaacGym's OSC), or
    with ``full_dynamics``

        tau = c + s (J^T Lambda (kp * a - kd * xdot - Jdot qdot) + N^T M (...))

    with J the 6 x n world-frame Jacobian (linear; angular) of the bound site -- the held
    object's frame -- so that ``a`` is a world-frame twist-like error (v, omega) and
    ``xdot = J qdot`` the object's world twist. The gains are mass-normalised (Lambda turns them
    into forces), so the critical damping is ``kd = 2 sqrt(kp)``. ``c`` cancels the joint-space
    Coriolis and centrifugal forces and the joint damping; ``Jdot qdot`` is the task-space part
    of the same effect (Khatib's mu term); ``s`` scales the control torques down uniformly to
    the torque limits (``saturate_torques``), so a saturated command keeps its direction.

    Why both exist (measured on franka_box, docs/benchmarks.md): a 0.36 m move commanded in
    one step asks the shoulder for 3x its limit and reaches 2 m/s; the default controller then
    leaves the commanded line by 3.9 cm (the linear nominal lands on the rim: 0/100
    insertions), the full one by 3.8 mm (12/100). But cancelling the joint damping also lets
    PPO's exploration noise fling the arm (mean reward under N(0, 0.6) command noise -0.171 vs
    -0.125), and msvf_residual learned far slower with it (success 0.005 vs 0.408 after 100
    epochs, one seed each). The default is the OSC of robosuite and of IsaacGym's Franka
    examples; the thesis states only its gains (appendix A), not these terms.

    Speed-up: ``update_dynamics`` (in ``set_command``) computes J, M, Lambda and N once per
    control step; ``apply`` runs every physics substep and re-evaluates only the velocity and
    posture-error terms with the control step's matrices. Measured on franka_box under noisy
    nominal commands (object speeds up to 2.6 m/s), against matrices recomputed every
    substep: torque difference median 2 %, 95th percentile 25 % (fast swings, where J changes
    within 20 ms); recomputing per substep makes the env 3x slower (~650 vs ~1900 steps/s).
    Refreshing only J per substep is worse than both (J and N must match).

    Args:
      layout: the action layout; its manifold must be R3xSO3 (the site's 6-d twist).
      kp: nominal mass-normalised stiffness, one value or 6.
      q_rest: posture the null-space term pulls towards, (n,).
      torque_limits: per-joint motor limits (n,) (``full_dynamics`` scales into them).
      joint_damping: the joints' viscous damping, cancelled with ``full_dynamics``.
      kp_null, kd_null: posture gains (kd_null default 2 sqrt(kp_null)).
      damping: regularisation of the task-inertia inverse (``opspace_matrices``).

    ``bind(model, data, site_id, dof_ids, qpos_ids, actuator_ids)``: the controlled site, the
    arm joints' dof and qpos addresses and the motors (one per joint, same order).
    """

    def __init__(self, layout: ActionLayout, *, kp, q_rest, torque_limits, joint_damping: float,
                 kp_null: float, kd_null: float | None = None, damping: float = 1e-4,
                 full_dynamics: bool = False):
        if layout.manifold != "R3xSO3":
            raise ValueError(f"OperationalSpaceController controls a 6-d twist: layout.manifold must be "
                             f"'R3xSO3', got {layout.manifold!r}")
        super().__init__(layout, kp_nominal=np.broadcast_to(np.asarray(kp, dtype=np.float64), (6,)))
        self.q_rest = np.asarray(q_rest, dtype=np.float64).copy()
        self.torque_limits = np.asarray(torque_limits, dtype=np.float64).copy()
        if self.torque_limits.shape != self.q_rest.shape:
            raise ValueError(f"torque_limits {self.torque_limits.shape} and q_rest {self.q_rest.shape} "
                             "must have one entry per arm joint")
        self.joint_damping = float(joint_damping)
        self.kp_null = float(kp_null)
        self.kd_null = 2.0 * np.sqrt(kp_null) if kd_null is None else float(kd_null)
        self.damping = damping
        self.full_dynamics = bool(full_dynamics)
        n = len(self.q_rest)
        self.J = np.zeros((6, n))
        self.M = np.eye(n)
        self.N = np.eye(n)
        self.Lambda = np.eye(6)

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData, site_id: int, dof_ids, qpos_ids,
             actuator_ids) -> None:
        self._m, self._d = model, data
        self.site_id = int(site_id)
        self.dof_ids = np.asarray(dof_ids, dtype=np.int64)
        self.qpos_ids = np.asarray(qpos_ids, dtype=np.int64)
        self.actuator_ids = np.asarray(actuator_ids, dtype=np.int64)
        n = len(self.q_rest)
        if not (self.dof_ids.shape == self.qpos_ids.shape == self.actuator_ids.shape == (n,)):
            raise ValueError(f"dof_ids, qpos_ids and actuator_ids must each have {n} entries (q_rest), got "
                             f"{self.dof_ids.shape}, {self.qpos_ids.shape}, {self.actuator_ids.shape}")
        # The full-dynamics terms index qvel and the Jacobians with this: a slice (a view, no
        # copy) when the arm's dofs are contiguous, as they are in every task here.
        lo = int(self.dof_ids[0])
        contiguous = np.array_equal(self.dof_ids, np.arange(lo, lo + n))
        self._dofs = slice(lo, lo + n) if contiguous else self.dof_ids
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self._jdd = np.zeros((6, model.nv))  # (linear; angular) Jdot
        self._site_body = int(model.site_bodyid[self.site_id])
        self._M_full = np.zeros((model.nv, model.nv))
        self._mark_bound()

    # ------------------------------------------------------------------ per control step
    def jacobian(self) -> np.ndarray:
        """The site's (linear; angular) world-frame Jacobian over the arm joints, (6, n)."""
        mujoco.mj_jacSite(self._m, self._d, self._jacp, self._jacr, self.site_id)
        J = np.empty((6, len(self.dof_ids)))
        J[:3] = self._jacp[:, self.dof_ids]
        J[3:] = self._jacr[:, self.dof_ids]
        return J

    def update_dynamics(self) -> None:
        """J, M, Lambda, N at the current state (needs kinematics and mj_crb, i.e. a prior
        mj_forward/mj_step)."""
        self.J = self.jacobian()
        mujoco.mj_fullM(self._m, self._d, self._M_full)  # MuJoCo 4: takes d (MjData.qM is gone)
        self.M = self._M_full[np.ix_(self.dof_ids, self.dof_ids)]
        self.Lambda, _, self.N = opspace_matrices(self.M, self.J, self.damping)

    def add_task_velocity(self, dv: np.ndarray) -> None:
        # The minimum-norm joint velocity change with J dq = dv (J of this control step, full
        # row rank away from singularities): the site's twist changes by dv, the null space is
        # left alone.
        self._d.qvel[self.dof_ids] += np.linalg.lstsq(self.J, dv, rcond=None)[0]

    # ------------------------------------------------------------------ per substep
    def task_velocity(self) -> np.ndarray:
        """World-frame (v, omega) of the site, with the control step's Jacobian."""
        return self.J @ self._d.qvel[self.dof_ids]

    def joint_torques(self, wrench: np.ndarray) -> np.ndarray:
        """``J^T F`` for the world-frame task wrench ``F`` plus the null-space posture term."""
        d = self._d
        tau_null = nullspace_torques(
            self.M, self.N, d.qpos[self.qpos_ids], d.qvel[self.dof_ids], self.q_rest,
            self.kp_null, self.kd_null,
        )
        return self.J.T @ wrench + tau_null

    def task_bias_acceleration(self) -> np.ndarray:
        """``Jdot qdot``: the site's (linear; angular) acceleration at zero joint acceleration."""
        d = self._d
        mujoco.mj_jacDot(self._m, d, self._jdd[:3], self._jdd[3:], d.site_xpos[self.site_id], self._site_body)
        return self._jdd[:, self._dofs] @ d.qvel[self._dofs]

    def bias_torques(self) -> np.ndarray:
        """Coriolis/centrifugal forces (``qfrc_bias`` less the gravity ``gravcomp`` cancels) and
        the joint damping, cancelled."""
        i, d = self._dofs, self._d
        return d.qfrc_bias[i] - d.qfrc_gravcomp[i] + self.joint_damping * d.qvel[i]

    def actuator_torques(self, wrench: np.ndarray) -> np.ndarray:
        """Motor torques for the task wrench ``wrench = Lambda (kp a - kd xdot)``: with
        ``full_dynamics`` the ``Jdot qdot`` term subtracted, dynamics compensated, scaled to
        the torque limits; else ``J^T F`` + null space, clipped per joint by the motors."""
        if not self.full_dynamics:
            return self.joint_torques(wrench)
        wrench = wrench - self.Lambda @ self.task_bias_acceleration()
        return saturate_torques(self.joint_torques(wrench), self.bias_torques(), self.torque_limits)

    def _apply_task_force(self, wrench: np.ndarray) -> None:
        self._d.ctrl[self.actuator_ids] = self.actuator_torques(wrench)
