"""msvf_rl.geometry against scipy.spatial.transform.Rotation (scalar-last quaternions)."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from msvf_rl.geometry import (MANIFOLDS, POSE_DIM, TANGENT_DIM, goal_frame_log,
                              goal_tangent_to_world, hat, matrix_to_quat, quat_multiply,
                              quat_to_matrix, quat_to_rotvec, so2_exp,
                              so2_log, so3_exp, so3_left_jacobian, so3_left_jacobian_inv,
                              so3_log, world_to_goal_tangent, wrap_angle)

F64 = torch.float64
TOL = {torch.float64: 1e-6, torch.float32: 1e-4}
OFFSETS = (1e-3, 1e-4, 1e-5, 1e-6, 1e-7)


def random_axes(n, rng):
    a = rng.standard_normal((n, 3))
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def angle_sets():
    """name -> float64 rotation vectors: uniform rotations and angles near 0 and near pi."""
    rng = np.random.default_rng(0)
    sets = {"random": Rotation.random(10_000, random_state=1).as_rotvec()}
    for d in OFFSETS:
        sets[f"zero+{d:g}"] = random_axes(200, rng) * d
        sets[f"pi-{d:g}"] = random_axes(200, rng) * (math.pi - d)
    return sets


SETS = angle_sets()


def rotvec_err(r, r_ref):
    """Max-abs error; within 1e-3 of pi the axis sign is free, as R barely fixes it there."""
    r_ref = torch.as_tensor(r_ref)
    e = (r.double() - r_ref).abs().amax(-1)
    e_flip = (r.double() + r_ref).abs().amax(-1)
    near_pi = r_ref.norm(dim=-1) > math.pi - 1e-3
    return torch.where(near_pi, torch.minimum(e, e_flip), e).max().item()


def quat_err(q, q_ref_xyzw):
    q_ref = torch.as_tensor(q_ref_xyzw[:, [3, 0, 1, 2]])
    e = torch.minimum((q.double() - q_ref).abs().amax(-1), (q.double() + q_ref).abs().amax(-1))
    return e.max().item()


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("name", list(SETS))
def test_against_scipy(name, dtype):
    rv = SETS[name]
    rot = Rotation.from_rotvec(rv)
    R_ref, q_ref = rot.as_matrix(), rot.as_quat()
    R = torch.as_tensor(R_ref, dtype=dtype)
    tol = TOL[dtype]

    assert (so3_exp(torch.as_tensor(rv, dtype=dtype)).double() - R_ref).abs().max() <= tol
    r = so3_log(R)
    assert r.dtype == dtype and torch.isfinite(r).all()
    assert rotvec_err(r, rv) <= tol
    assert r.double().norm(dim=-1).max() <= math.pi + 1e-6
    assert (so3_exp(r).double() - R_ref).abs().max() <= tol
    q = matrix_to_quat(R)
    assert (q[..., 0] >= 0).all()
    assert quat_err(q, q_ref) <= tol
    q_in = torch.as_tensor(q_ref[:, [3, 0, 1, 2]], dtype=dtype)
    assert rotvec_err(quat_to_rotvec(q_in), rv) <= tol
    assert rotvec_err(quat_to_rotvec(-2 * q_in), rv) <= tol
    assert (quat_to_matrix(q_in).double() - R_ref).abs().max() <= tol
    assert (quat_to_matrix(-3 * q_in).double() - R_ref).abs().max() <= tol  # sign and scale


def test_quat_multiply():
    a, b = Rotation.random(100, random_state=5), Rotation.random(100, random_state=6)
    wxyz = lambda r: torch.as_tensor(r.as_quat()[:, [3, 0, 1, 2]])  # noqa: E731
    assert quat_err(quat_multiply(wxyz(a), wxyz(b)), (a * b).as_quat()) < 1e-12
    assert quat_multiply(wxyz(a)[:1], wxyz(b).reshape(4, 25, 4)).shape == (4, 25, 4)
    # Non-unit input: the exact Hamilton product (|p q| = |p| |q|), the same rotation.
    p, q = 2.0 * wxyz(a), 0.5 * wxyz(b)
    pq = quat_multiply(p, q)
    torch.testing.assert_close(torch.linalg.vector_norm(pq, dim=-1), torch.ones(100, dtype=pq.dtype))
    torch.testing.assert_close(quat_to_matrix(quat_multiply(3.0 * wxyz(a), wxyz(b))),
                               quat_to_matrix(wxyz(a)) @ quat_to_matrix(wxyz(b)))


def test_so3_log_axis_near_pi():
    rng = np.random.default_rng(1)
    axes = random_axes(100, rng)
    for d in OFFSETS + (0.0,):
        R = torch.as_tensor(Rotation.from_rotvec(axes * (math.pi - d)).as_matrix())
        r = so3_log(R)
        cos = (torch.nn.functional.normalize(r, dim=-1) * torch.as_tensor(axes)).sum(-1)
        assert (cos.abs() > 1 - 1e-9).all()
        assert (r.norm(dim=-1) - (math.pi - d)).abs().max() < 1e-9


def test_batch_shapes():
    w = torch.randn(4, 5, 3, dtype=F64)
    R = so3_exp(w)
    assert R.shape == (4, 5, 3, 3)
    assert so3_log(R).shape == (4, 5, 3)
    assert matrix_to_quat(R).shape == (4, 5, 4)
    assert quat_to_matrix(matrix_to_quat(R)).shape == (4, 5, 3, 3)
    assert so3_left_jacobian(w).shape == so3_left_jacobian_inv(w).shape == (4, 5, 3, 3)
    assert so3_log(torch.eye(3)).shape == (3,) and so3_exp(torch.zeros(3)).shape == (3, 3)
    # each row of a batch is the flat batch's row: no reshape mixes samples
    flat = w.reshape(20, 3)
    for fn, got in ((so3_exp, R), (so3_left_jacobian, so3_left_jacobian(w)), (so3_left_jacobian_inv, so3_left_jacobian_inv(w))):
        torch.testing.assert_close(got.reshape(20, 3, 3), fn(flat))
    torch.testing.assert_close(so3_log(R).reshape(20, 3), so3_log(so3_exp(flat)))
    torch.testing.assert_close(matrix_to_quat(R).reshape(20, 4), matrix_to_quat(so3_exp(flat)))


def grad_points(angles, n=3, seed=0):
    rv = random_axes(n * len(angles), np.random.default_rng(seed)) * np.repeat(angles, n)[:, None]
    return torch.as_tensor(rv)


@pytest.mark.parametrize("angles", [[0.3, 1.5, 2.5, math.pi - 1e-3], [1e-6, 3e-7, 1e-7]])
def test_gradcheck(angles):
    w = grad_points(angles).requires_grad_()
    assert torch.autograd.gradcheck(so3_exp, (w,))
    R = so3_exp(w.detach()).requires_grad_()
    assert torch.autograd.gradcheck(so3_log, (R,))
    q = matrix_to_quat(R.detach()).requires_grad_()
    assert torch.autograd.gradcheck(quat_to_rotvec, (q,))
    assert torch.autograd.gradcheck(so3_left_jacobian, (w,))
    assert torch.autograd.gradcheck(so3_left_jacobian_inv, (w,))


def test_gradients_near_pi_finite():
    R = so3_exp(grad_points([math.pi - d for d in (1e-6, 1e-5, 1e-4, 1e-3)])).requires_grad_()
    q = matrix_to_quat(R.detach()).requires_grad_()
    for x, log in ((R, so3_log), (q, quat_to_rotvec)):
        r = log(x)
        (g,) = torch.autograd.grad((r * torch.randn_like(r)).sum(), x)
        assert torch.isfinite(g).all()


def test_so3_exp_gradient_at_zero():
    jac = torch.autograd.functional.jacobian(so3_exp, torch.zeros(3, dtype=F64))
    # d exp(w) / dw_i at 0 is the i-th generator hat(e_i).
    assert torch.equal(jac.permute(2, 0, 1), hat(torch.eye(3, dtype=F64)))


@pytest.mark.parametrize("angle", [0.0, 1e-8, 1e-4, 0.049, 0.051, 0.49, 0.51, 1.0, 3.0, math.pi])
def test_left_jacobian(angle):
    w = grad_points([angle], n=4, seed=2)
    J, J_inv = so3_left_jacobian(w), so3_left_jacobian_inv(w)
    assert torch.allclose(J @ J_inv, torch.eye(3, dtype=F64).expand(4, 3, 3), atol=1e-12)
    # float32 switches between Taylor and closed form at other angles than float64.
    assert (so3_left_jacobian(w.float()).double() - J).abs().max() < 1e-6
    assert (so3_left_jacobian_inv(w.float()).double() - J_inv).abs().max() < 1e-6
    assert torch.allclose(J @ w[..., None], w[..., None])  # J_l(w) w = w
    # Defining property: exp(w + d) = exp(J_l(w) d) exp(w) + O(|d|^2).
    d = 1e-7 * torch.randn(4, 3, dtype=F64)
    lhs = so3_exp(w + d)
    rhs = so3_exp((J @ d[..., None])[..., 0]) @ so3_exp(w)
    assert (lhs - rhs).abs().max() < 1e-12


def test_wrap_and_so2():
    pi = math.pi
    cases = {pi: pi, -pi: pi, 3 * pi: pi, -3 * pi: pi, 2 * pi: 0.0, 0.5: 0.5, -0.5: -0.5,
             pi + 0.1: -pi + 0.1, -pi - 0.1: pi - 0.1, 7.0: 7.0 - 2 * pi}
    x = torch.tensor(list(cases), dtype=F64)
    out = wrap_angle(x)
    assert torch.allclose(out, torch.tensor(list(cases.values()), dtype=F64), atol=1e-12)
    assert out[0] == pi and out[1] == pi
    assert ((out > -pi) & (out <= pi)).all()
    pi32 = torch.tensor(pi)  # float32(pi) > pi
    out32 = wrap_angle(torch.cat([torch.linspace(-20, 20, 10001), pi32[None], -pi32[None]]))
    assert ((out32 > -pi32) & (out32 <= pi32)).all() and (out32[-2:] == pi32).all()
    # The envs' physics loop wraps numpy angles with the same function and convention.
    out_np = wrap_angle(x.numpy())
    assert isinstance(out_np, np.ndarray) and np.allclose(out_np, out.numpy(), atol=1e-12)
    assert wrap_angle(-pi) == pi and wrap_angle(pi) == pi
    with pytest.raises(ValueError, match="NaN or inf"):
        wrap_angle(np.array([0.0, np.nan]))

    theta = torch.linspace(-pi, pi, 101, dtype=F64)[1:]
    R2 = so2_exp(theta)
    assert R2.shape == (100, 2, 2)
    assert torch.allclose(R2[..., 0, :], torch.stack([theta.cos(), -theta.sin()], -1))
    assert torch.allclose(so2_log(R2), theta, atol=1e-12)
    assert so2_exp(theta[:, None]).shape == (100, 2, 2)
    assert so2_exp(torch.tensor([0.3])).shape == (1, 2, 2)
    assert so2_log(torch.tensor([[-1.0, 0.0], [-0.0, -1.0]])) == pi  # atan2(-0, -1) = -pi
    assert torch.allclose(so2_log(so2_exp(torch.tensor([3 * pi, -2.0]))),
                          torch.tensor([pi, -2.0]))


def random_poses(manifold, shape, rng):
    p = torch.as_tensor(rng.standard_normal(shape + (POSE_DIM[manifold],)))
    if manifold == "R2xSO2":
        p[..., 2] = p[..., 2] * 3
    if manifold == "R3xSO3":
        p[..., 3:] = torch.as_tensor(Rotation.random(int(np.prod(shape)), random_state=3)
                                     .as_quat()[:, [3, 0, 1, 2]]).reshape(shape + (4,))
    return p


def test_goal_frame_log_identity_goal():
    rng = np.random.default_rng(4)
    for m in ("R2", "R3"):
        pose = random_poses(m, (10,), rng)
        assert torch.equal(goal_frame_log(pose, m), pose)
    pose = random_poses("R2xSO2", (10,), rng)
    x = goal_frame_log(pose, "R2xSO2")
    assert torch.equal(x[:, :2], pose[:, :2]) and torch.allclose(x[:, 2], wrap_angle(pose[:, 2]))
    pose = random_poses("R3xSO3", (10,), rng)
    x = goal_frame_log(pose, "R3xSO3")
    assert x.shape == (10, 6) and torch.equal(x[:, :3], pose[:, :3])
    assert torch.allclose(x[:, 3:], so3_log(quat_to_matrix(pose[:, 3:])))
    assert torch.allclose(goal_frame_log(pose * torch.tensor([1, 1, 1, -1, -1, -1, -1.0]),
                                         "R3xSO3"), x)  # q and -q


def test_goal_frame_log_random_goal():
    rng = np.random.default_rng(5)
    goal = random_poses("R3xSO3", (4, 5), rng)
    r = torch.as_tensor(random_axes(20, rng) * rng.uniform(0, 3.1, (20, 1))).reshape(4, 5, 3)
    R = quat_to_matrix(goal[..., 3:]) @ so3_exp(r)
    pose = torch.cat([goal[..., :3] + 0.5, matrix_to_quat(R)], -1)
    x = goal_frame_log(pose, "R3xSO3", goal)
    assert torch.allclose(x[..., :3], torch.full((4, 5, 3), 0.5, dtype=F64))
    assert torch.allclose(x[..., 3:], r, atol=1e-10)

    g2 = random_poses("R2xSO2", (5,), rng)
    p2 = random_poses("R2xSO2", (4, 5), rng)
    x2 = goal_frame_log(p2, "R2xSO2", g2)
    assert x2.shape == (4, 5, 3)
    assert torch.allclose(so2_exp(x2[..., 2]), so2_exp(g2[..., 2]).transpose(-1, -2)
                          @ so2_exp(p2[..., 2]))


@pytest.mark.parametrize("goal_shape", [None, (5,), (4, 5), (1, 5)])
@pytest.mark.parametrize("manifold", MANIFOLDS)
def test_broadcasting(manifold, goal_shape):
    rng = np.random.default_rng(6)
    pose = random_poses(manifold, (4, 5), rng)
    goal = None if goal_shape is None else random_poses(manifold, goal_shape, rng)
    x = goal_frame_log(pose, manifold, goal)
    assert x.shape == (4, 5, TANGENT_DIM[manifold])
    xdot = torch.randn(5, TANGENT_DIM[manifold], dtype=F64)
    w = goal_tangent_to_world(x, xdot, manifold, goal)
    assert w.shape[-1] == TANGENT_DIM[manifold]
    assert torch.allclose(world_to_goal_tangent(x, w, manifold, goal), xdot.expand_as(w))
    full = goal_frame_log(pose, manifold, None if goal is None else goal.expand(4, 5, -1))
    assert torch.allclose(x, full)


def test_adjoint_finite_difference():
    rng = np.random.default_rng(7)
    n, h = 50, 1e-5
    goal = random_poses("R3xSO3", (n,), rng)
    R_goal = quat_to_matrix(goal[:, 3:])
    r = torch.as_tensor(random_axes(n, rng) * rng.uniform(0, 3.0, (n, 1)))
    r[:5] *= 1e-7  # Taylor branch of J_l
    x_dot = torch.randn(n, 6, dtype=F64)

    def pose(t):
        R = R_goal @ so3_exp(r + t * x_dot[:, 3:])
        return torch.cat([goal[:, :3] + 1.0 + t * x_dot[:, :3], matrix_to_quat(R)], -1), R

    x_hat = goal_frame_log(pose(0.0)[0], "R3xSO3", goal)
    (p1, R1), (p0, R0) = pose(h), pose(-h)
    omega_fd = so3_log(R1 @ R0.transpose(-1, -2)) / (2 * h)
    v_fd = (p1[:, :3] - p0[:, :3]) / (2 * h)
    world = goal_tangent_to_world(x_hat, x_dot, "R3xSO3", goal)
    assert (world[:, :3] - v_fd).abs().max() < 1e-8
    assert (world[:, 3:] - omega_fd).abs().max() < 1e-8
    assert torch.allclose(world_to_goal_tangent(x_hat, world, "R3xSO3", goal), x_dot)


def test_linear_field_identity_goal():
    rng = np.random.default_rng(8)
    pose = random_poses("R3xSO3", (100,), rng)
    x = goal_frame_log(pose, "R3xSO3")
    assert torch.allclose(goal_tangent_to_world(x, -x, "R3xSO3"), -x)
    for m in ("R2", "R2xSO2", "R3"):
        x = goal_frame_log(random_poses(m, (10,), rng), m)
        assert torch.equal(goal_tangent_to_world(x, -x, m), -x)


def test_float32_matches_float64():
    pose64 = random_poses("R3xSO3", (8,), np.random.default_rng(9))
    pose = pose64.float()
    x = goal_frame_log(pose, "R3xSO3", pose.flip(0))
    assert x.dtype == torch.float32
    x64 = goal_frame_log(pose64, "R3xSO3", pose64.flip(0))
    torch.testing.assert_close(x, x64.float(), atol=1e-4, rtol=1e-4)
    v = goal_tangent_to_world(x, -x, "R3xSO3", pose.flip(0))
    assert v.dtype == torch.float32
    torch.testing.assert_close(v, goal_tangent_to_world(x64, -x64, "R3xSO3", pose64.flip(0)).float(), atol=1e-4, rtol=1e-4)


def bad(match, fn, *args, **kw):
    with pytest.raises(ValueError, match=match):
        fn(*args, **kw)


def test_bad_input():
    nan, inf = float("nan"), float("inf")
    R = torch.eye(3).repeat(4, 1, 1)
    R_nan, R_scaled = R.clone(), R.clone()
    R_nan[2, 1, 1] = nan
    R_scaled[3] *= 1.01
    bad(r"expected shape \(\.\.\., 4\), got \(4, 3\)", quat_to_matrix, torch.ones(4, 3))
    bad(r"expected shape \(\.\.\., 3, 3\), got \(3, 4\)", so3_log, torch.ones(3, 4))
    bad(r"expected shape \(\.\.\., 3\), got \(2,\)", so3_exp, torch.ones(2))
    bad(r"expected shape \(\.\.\., 2, 2\)", so2_log, R)
    bad("floating-point", so3_exp, torch.ones(3, dtype=torch.long))
    bad(r"zero norm.*index \(1,\)", quat_to_matrix, torch.tensor([[1.0, 0, 0, 0], [0, 0, 0, 0]]))
    bad("NaN or inf", quat_to_matrix, torch.tensor([1.0, nan, 0, 0]))
    bad("NaN or inf", quat_to_matrix, torch.tensor([1.0, inf, 0, 0]))
    for fn in (so3_log, matrix_to_quat):
        bad(r"NaN or inf.*\(2, 1, 1\)", fn, R_nan)
        bad(r"not orthogonal at batch index \(3,\).*0\.0201 > 0\.001", fn, R_scaled)
        bad(r"det = -1.*reflection", fn, torch.diag(torch.tensor([1.0, 1, -1])))
    bad("not orthogonal", so2_log, torch.tensor([[1.0, 0.1], [0, 1]]))
    bad("det = -1", so2_log, torch.tensor([[1.0, 0], [0, -1]]))
    for fn in (so3_exp, so3_left_jacobian, so3_left_jacobian_inv):
        bad("rotation vector contains NaN or inf", fn, torch.tensor([0.0, inf, 1]))
    for fn in (wrap_angle, so2_exp):
        bad("angle contains NaN or inf", fn, torch.tensor([0.0, nan]))

    one = torch.tensor([1.0, 0, 0, 0])
    bad(r"quat_multiply p: expected shape \(\.\.\., 4\), got \(2, 3\)", quat_multiply, torch.ones(2, 3), one)
    bad(r"quat_multiply q: expected shape \(\.\.\., 4\), got \(4,\s?5\)", quat_multiply, one, torch.ones(4, 5))
    bad(r"quat_multiply q .* NaN or inf at batch index \(1,\)", quat_multiply, one,
        torch.tensor([[1.0, 0, 0, 0], [nan, 0, 0, 0]]))
    bad(r"quat_multiply p .* zero norm", quat_multiply, torch.zeros(4), one)
    bad("floating-point", quat_multiply, torch.ones(4, dtype=torch.long), one)

    bad(r"unknown manifold 'SE3'; valid names: R2, R2xSO2, R3, R3xSO3", goal_frame_log,
        torch.zeros(3), "SE3")
    bad(r"pose on R3xSO3: expected shape \(\.\.\., 7\), got \(5, 6\)", goal_frame_log,
        torch.zeros(5, 6), "R3xSO3")
    bad(r"goal_pose on R2xSO2: expected shape \(\.\.\., 3\)", goal_frame_log,
        torch.zeros(3), "R2xSO2", torch.zeros(2))
    bad("pose on R2 contains NaN", goal_frame_log, torch.tensor([0.0, nan]), "R2")
    bad("zero norm", goal_frame_log, torch.zeros(7), "R3xSO3")
    bad(r"x_hat_dot on R3xSO3: expected shape \(\.\.\., 6\)", goal_tangent_to_world,
        torch.zeros(6), torch.zeros(7), "R3xSO3")
    bad("world_velocity on R2 contains NaN", world_to_goal_tangent, torch.zeros(2),
        torch.tensor([nan, 0.0]), "R2")


def test_validate_false_skips_checks():
    q = torch.tensor([1.0, float("nan"), 0, 0])
    assert torch.isnan(quat_to_matrix(q, validate=False)).any()
    assert torch.isnan(goal_frame_log(torch.cat([torch.zeros(3), q]), "R3xSO3",
                                      validate=False)).any()
