"""Operational-space control (OSC) as pure functions.

The policy's action is a velocity-like error signal ``a`` in task space; the controller
turns it into a task-space force

    F = Lambda (kp * a - kd * xdot),

with Lambda the task-space inertia. With mass-normalised gains (the gains act on
accelerations, Lambda turns them into forces) critical damping is ``kd = 2 sqrt(kp)``; in free
space the velocity settles at ``kp * a / kd``. The Franka tasks use this form directly
(Kp 150, Kd 2 sqrt(150)); the box tasks state their gains in force units (thesis appendix A:
Kp 100 N/m position, 25 Nm/rad orientation, Kd = 2 sqrt(M Kp)), which is the same law with
``kp_n = Kp / m`` -- see ``critical_damping``.

The formulas follow Khatib's OSC as written in robosuite's controllers
(``opspace_matrices``, ``nullspace_torques``), with a damped inverse instead of a plain pinv.
"""

from __future__ import annotations

import numpy as np


def clip_by_norm(v: np.ndarray, max_norm: float) -> np.ndarray:
    """Scale ``v`` down so that ``|v| <= max_norm`` (direction kept). ``max_norm`` must be > 0."""
    if not max_norm > 0:
        raise ValueError(f"max_norm must be > 0, got {max_norm!r}")
    v = np.asarray(v, dtype=np.float64)
    n = float(np.linalg.norm(v))
    if n > max_norm:
        return v * (max_norm / n)
    return v


# K_min / K_nominal and K_max / K_nominal: the thesis' linear map g of the gain actions, -1 -> K_min, +1 -> K_max.
STIFFNESS_FACTORS = (0.5, 2.0)


def stiffness_from_action(
    a_gains: np.ndarray, kp_nominal: np.ndarray, low: float = STIFFNESS_FACTORS[0], high: float = STIFFNESS_FACTORS[1]
) -> np.ndarray:
    """Variable impedance: map gain actions in [-1, 1] linearly to [low*kp, high*kp].

    Values outside [-1, 1] (a Gaussian sample around a tanh mean can leave it) are clipped,
    so the stiffness never leaves the documented range.
    """
    a = np.clip(np.asarray(a_gains, dtype=np.float64), -1.0, 1.0)
    kp = np.asarray(kp_nominal, dtype=np.float64)
    return kp * (low + (a + 1.0) * 0.5 * (high - low))


def critical_damping(kp: np.ndarray, mass: np.ndarray | float = 1.0) -> np.ndarray:
    """``kd = 2 sqrt(mass * kp)``: critical damping of ``mass * xdd = kp * e - kd * xd``.

    With mass-normalised gains (used inside ``task_space_force``) pass ``mass=1``. A box task
    that states Kp in force units calls ``task_space_force(Lambda, Kp/m, 2 sqrt(Kp/m), ...)``,
    which applies exactly ``Kp a - 2 sqrt(m Kp) xdot``.
    """
    return 2.0 * np.sqrt(np.asarray(mass, dtype=np.float64) * np.asarray(kp, dtype=np.float64))


def damped_inverse(A: np.ndarray, damping: float = 1e-4) -> np.ndarray:
    """Inverse of a symmetric PSD matrix, regularised near singularity.

    ``(A + damping * I)^-1`` keeps the task-space inertia finite when the Jacobian loses rank
    (a singular arm configuration); for well-conditioned A the error is O(damping).
    """
    n = A.shape[-1]
    return np.linalg.inv(A + damping * np.eye(n))


def opspace_matrices(
    M: np.ndarray, J: np.ndarray, damping: float = 1e-4
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Task-space inertia ``Lambda = (J M^-1 J^T)^-1``, dynamically consistent inverse
    ``J_bar = M^-1 J^T Lambda`` and null-space projector ``N = I - J_bar J`` (torques are
    projected with ``N^T``).

    M: (n, n) joint-space inertia; J: (m, n) task Jacobian.
    """
    M_inv = np.linalg.inv(M)
    Lambda_inv = J @ M_inv @ J.T
    Lambda = damped_inverse(Lambda_inv, damping)
    J_bar = M_inv @ J.T @ Lambda
    N = np.eye(M.shape[0]) - J_bar @ J
    return Lambda, J_bar, N


def task_space_force(
    Lambda: np.ndarray, kp: np.ndarray, kd: np.ndarray, a: np.ndarray, xdot: np.ndarray
) -> np.ndarray:
    """``F = Lambda (kp * a - kd * xdot)`` with diagonal (vector) gains."""
    return Lambda @ (np.asarray(kp) * a - np.asarray(kd) * xdot)


def nullspace_torques(
    M: np.ndarray,
    N: np.ndarray,
    q: np.ndarray,
    qdot: np.ndarray,
    q_rest: np.ndarray,
    kp_null: float,
    kd_null: float,
) -> np.ndarray:
    """Posture torques towards ``q_rest`` that do not disturb the task:
    ``N^T M (kp_null (q_rest - q) - kd_null qdot)``."""
    tau_posture = M @ (kp_null * (q_rest - q) - kd_null * qdot)
    return N.T @ tau_posture


def saturate_torques(tau_control: np.ndarray, tau_bias: np.ndarray, limits: np.ndarray) -> np.ndarray:
    """``tau_bias + s * tau_control`` with the largest ``s`` in [0, 1] that keeps every joint
    within ``|tau| <= limits``.

    Clipping each joint on its own (what an actuator's ctrlrange does) turns the commanded
    task acceleration: the Panda's shoulder asks for 3x its 87 Nm when a 0.4 m error is
    commanded at Kp 150, and per-joint clipping then swings the held object 4 cm sideways.
    One common scale keeps the direction of the task (and posture) acceleration and only
    slows it down. ``tau_bias`` (the dynamics compensation) is applied in full; where it alone
    exceeds a limit, ``s`` is 0 and the actuator clips the rest.
    """
    u = np.asarray(tau_control, dtype=np.float64)
    b = np.asarray(tau_bias, dtype=np.float64)
    room = limits - np.sign(u) * b
    # Runs every physics substep on 7 numbers, so few numpy calls; a joint with u = 0 binds
    # (s = 0) only where its bias alone exceeds the limit.
    s = float((room / np.maximum(np.abs(u), 1e-300)).min())
    return b + min(max(s, 0.0), 1.0) * u
