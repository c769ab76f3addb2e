"""Batched, differentiable rotation maps on SO(2) and SO(3) (float32 and float64).

Quaternions are MuJoCo order (w, x, y, z); roma, used for the quaternion and Rodrigues maps
(checked against scipy in tests/test_geometry.py), is scalar-last, hence the reordering.
`so3_log` goes through the quaternion (Markley's method) and `quat_to_rotvec`: unlike
trace-based formulas this keeps the axis accurate and the gradient finite as the angle
approaches pi, and near 0 roma's inv_sinc switches to its Taylor series.

The public maps take `validate=True`. Validation costs one reduction and one
host sync per call; hot paths that feed already-checked data can pass `validate=False`.
"""

from __future__ import annotations

import math

import numpy as np
import roma
import torch

ORTHO_TOL = 1e-3
"""Largest accepted max-abs entry of R^T R - I: loose enough for float32 data from a simulator."""

QUAT_MIN_NORM = 1e-6
"""Quaternions shorter than this are rejected as zero; longer ones are normalised, silently and
by design (not warned about): a simulator's float32 quaternions drift off the unit sphere, and
any non-zero q is a rotation (q / |q|). See docs/ARCHITECTURE.md, geometry."""


def check_shape(x: torch.Tensor, trailing: tuple[int, ...], name: str) -> None:
    if not (isinstance(x, torch.Tensor) and x.is_floating_point()):
        got = x.dtype if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{name}: expected a floating-point torch.Tensor, got {got}")
    k = len(trailing)
    if x.dim() < k or tuple(x.shape[x.dim() - k:]) != trailing:
        dims = ", ".join(str(d) for d in trailing)
        raise ValueError(f"{name}: expected shape (..., {dims}), got {tuple(x.shape)}")


def _first_bad(ok: torch.Tensor) -> tuple[int, ...]:
    return tuple(int(i) for i in (~ok).nonzero()[0]) if ok.dim() else ()


def check_finite(x: torch.Tensor, name: str) -> None:
    ok = torch.isfinite(x)
    if not bool(ok.all()):
        raise ValueError(f"{name} contains NaN or inf (first at index {_first_bad(ok)})")


def check_quat(q: torch.Tensor, name: str = "quaternion") -> torch.Tensor:
    """Returns the norms; NaN and inf propagate into them, so one reduction covers all cases."""
    check_shape(q, (4,), name)
    n = torch.linalg.vector_norm(q, dim=-1)
    ok = torch.isfinite(n) & (n > QUAT_MIN_NORM)
    if not bool(ok.all()):
        idx = _first_bad(ok)
        problem = "NaN or inf" if not torch.isfinite(n[idx]) else f"zero norm (< {QUAT_MIN_NORM:g})"
        raise ValueError(f"{name} (w, x, y, z) has {problem} at batch index {idx}: "
                         f"{q[idx].tolist()}")
    return n


def _check_rotation_matrix(R: torch.Tensor, n: int, name: str) -> None:
    check_shape(R, (n, n), name)
    eye = torch.eye(n, dtype=R.dtype, device=R.device)
    err = (R.transpose(-1, -2) @ R - eye).abs().amax(dim=(-2, -1))
    # Once R^T R ~ I, det(R) is +-1, so its sign is all that is left to check.
    det = (R[..., 0, 0] * R[..., 1, 1] - R[..., 0, 1] * R[..., 1, 0] if n == 2 else
           (torch.linalg.cross(R[..., 0, :], R[..., 1, :]) * R[..., 2, :]).sum(-1))
    ok = (err <= ORTHO_TOL) & (det > 0)  # NaN fails both comparisons
    if not bool(ok.all()):
        idx = _first_bad(ok)
        check_finite(R, name)
        if not err[idx] <= ORTHO_TOL:
            raise ValueError(f"{name} is not orthogonal at batch index {idx}: max |R^T R - I| = "
                             f"{float(err[idx]):.3g} > {ORTHO_TOL:g}")
        raise ValueError(f"{name} has det = {float(det[idx]):.3g} at batch index {idx} "
                         f"(a reflection); expected +1")


def quat_to_matrix(q: torch.Tensor, *, validate: bool = True) -> torch.Tensor:
    """(..., 4) quaternion (w, x, y, z), normalised here -> (..., 3, 3) rotation matrix."""
    n = check_quat(q) if validate else torch.linalg.vector_norm(q, dim=-1)
    return roma.unitquat_to_rotmat(roma.quat_wxyz_to_xyzw(q / n[..., None]))


def matrix_to_quat(R: torch.Tensor, *, validate: bool = True) -> torch.Tensor:
    """(..., 3, 3) rotation matrix -> (..., 4) unit quaternion (w, x, y, z) with w >= 0."""
    if validate:
        _check_rotation_matrix(R, 3, "rotation matrix")
    q = roma.quat_xyzw_to_wxyz(roma.rotmat_to_unitquat(R))
    return torch.where(q[..., :1] < 0, -q, q)


def quat_multiply(p: torch.Tensor, q: torch.Tensor, *, validate: bool = True) -> torch.Tensor:
    """Hamilton product of (..., 4) quaternions (w, x, y, z), broadcasting:
    quat_to_matrix(p * q) = quat_to_matrix(p) @ quat_to_matrix(q). The exact product, not
    normalised (|p * q| = |p| |q|): the maps that read a quaternion as a rotation normalise it.
    ``validate`` rejects a wrong shape, NaN/inf and zero quaternions, like check_quat."""
    if validate:
        check_quat(p, "quat_multiply p")
        check_quat(q, "quat_multiply q")
    xyzw = roma.quat_wxyz_to_xyzw
    return roma.quat_xyzw_to_wxyz(roma.quat_product(xyzw(p), xyzw(q)))


def quat_to_rotvec(q: torch.Tensor, *, validate: bool = True) -> torch.Tensor:
    """(..., 4) quaternion (w, x, y, z), normalised here -> (..., 3) rotation vector, angle in
    [0, pi]; q and -q give the same result. Equals so3_log(quat_to_matrix(q)), ~3x cheaper."""
    n = check_quat(q) if validate else torch.linalg.vector_norm(q, dim=-1)
    return roma.unitquat_to_rotvec(roma.quat_wxyz_to_xyzw(q / n[..., None]))


def so3_exp(w: torch.Tensor, *, validate: bool = True) -> torch.Tensor:
    """(..., 3) rotation vector -> (..., 3, 3) rotation matrix.

    Rodrigues; roma switches to I + hat(w) below |w| = 1e-6 (error <= |w|^2 / 2).
    """
    if validate:
        check_shape(w, (3,), "rotation vector")
        check_finite(w, "rotation vector")
    return roma.rotvec_to_rotmat(w)


def so3_log(R: torch.Tensor, *, validate: bool = True) -> torch.Tensor:
    """(..., 3, 3) rotation matrix -> (..., 3) rotation vector, angle in [0, pi].

    At exactly pi either sign of the axis may come back.
    """
    if validate:
        _check_rotation_matrix(R, 3, "rotation matrix")
    return roma.rotmat_to_rotvec(R)


def hat(w: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) skew-symmetric matrix with hat(w) @ v = w x v."""
    x, y, z = w.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).unflatten(-1, (3, 3))


def _series(theta2: torch.Tensor, exact, taylor: tuple[float, ...]) -> torch.Tensor:
    """exact(theta) away from 0, the Taylor polynomial in theta^2 near 0.

    exact sees theta = 1 inside the Taylor region, so neither branch has a NaN value or
    gradient for torch.where to leak. The threshold balances cancellation in the exact
    formulas (~eps / theta^2) against the first dropped term (~theta^8 / 10^7).
    """
    small = theta2 < (2.5e-3 if theta2.dtype == torch.float64 else 0.25)
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    poly = sum(c * theta2**k for k, c in enumerate(taylor))
    return torch.where(small, poly, exact(theta))


def so3_left_jacobian(w: torch.Tensor, *, validate: bool = True) -> torch.Tensor:
    """J_l(w) with d/dt exp(w) = hat(J_l(w) w_dot) exp(w):

    J_l = I + (1 - cos t) / t^2 W + (t - sin t) / t^3 W^2,  W = hat(w), t = |w|.
    """
    if validate:
        check_shape(w, (3,), "rotation vector")
        check_finite(w, "rotation vector")
    t2 = (w * w).sum(-1)[..., None, None]
    b = _series(t2, lambda t: (1 - torch.cos(t)) / t**2, (1 / 2, -1 / 24, 1 / 720, -1 / 40320))
    c = _series(t2, lambda t: (t - torch.sin(t)) / t**3, (1 / 6, -1 / 120, 1 / 5040, -1 / 362880))
    W = hat(w)
    return torch.eye(3, dtype=w.dtype, device=w.device) + b * W + c * (W @ W)


def so3_left_jacobian_inv(w: torch.Tensor, *, validate: bool = True) -> torch.Tensor:
    """J_l(w)^-1 = I - W / 2 + (1 / t^2 - cot(t / 2) / (2 t)) W^2; finite for t < 2 pi."""
    if validate:
        check_shape(w, (3,), "rotation vector")
        check_finite(w, "rotation vector")
    t2 = (w * w).sum(-1)[..., None, None]
    # cot(t/2) = cos/sin of the half angle stays accurate up to t = pi, unlike (1+cos)/sin.
    d = _series(t2, lambda t: 1 / t**2 - torch.cos(t / 2) / (2 * t * torch.sin(t / 2)),
                (1 / 12, 1 / 720, 1 / 30240, 1 / 1209600))
    W = hat(w)
    return torch.eye(3, dtype=w.dtype, device=w.device) - 0.5 * W + d * (W @ W)


def wrap_angle(theta, *, validate: bool = True):
    """Angle(s) wrapped to (-pi, pi]; both pi and -pi map to pi.

    Tensors give tensors; floats and numpy arrays (the physics loop of the envs) give numpy,
    through the same expression, so the envs and the policy share one convention."""
    if not torch.is_tensor(theta):
        theta = np.asarray(theta, dtype=np.float64)
        if validate and not np.isfinite(theta).all():
            raise ValueError(f"angle contains NaN or inf: {theta}")
        return math.pi - np.remainder(math.pi - theta, 2 * math.pi)
    if validate:
        check_finite(theta, "angle")
    return math.pi - torch.remainder(math.pi - theta, 2 * math.pi)


def so2_exp(theta: torch.Tensor, *, validate: bool = True) -> torch.Tensor:
    """Angles (...,) or (..., 1) -> (..., 2, 2) rotation matrices.

    A trailing size-1 dimension is read as the angle channel only when theta has at least
    two dimensions, so a batch of one angle of shape (1,) gives (1, 2, 2).
    """
    if validate:
        check_shape(theta, (), "angle")
        check_finite(theta, "angle")
    if theta.dim() >= 2 and theta.shape[-1] == 1:
        theta = theta[..., 0]
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack([c, -s, s, c], dim=-1).unflatten(-1, (2, 2))


def so2_log(R2: torch.Tensor, *, validate: bool = True) -> torch.Tensor:
    """(..., 2, 2) rotation matrix -> (...,) angle in (-pi, pi]."""
    if validate:
        _check_rotation_matrix(R2, 2, "2D rotation matrix")
    # atan2 returns -pi for a -0.0 sine; the wrap sends it to pi.
    return wrap_angle(torch.atan2(R2[..., 1, 0], R2[..., 0, 0]), validate=False)
