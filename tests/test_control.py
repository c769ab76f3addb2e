"""Pure OSC math (msvf_rl.control), tested without MuJoCo."""

import numpy as np
import pytest

from msvf_rl.control import (
    clip_by_norm,
    critical_damping,
    nullspace_torques,
    opspace_matrices,
    saturate_torques,
    stiffness_from_action,
    task_space_force,
)


def test_clip_by_norm_keeps_direction_and_bounds_norm():
    v = np.array([3.0, 4.0, 0.0])
    out = clip_by_norm(v, 0.5)
    assert np.isclose(np.linalg.norm(out), 0.5)
    assert np.allclose(out / np.linalg.norm(out), v / 5.0)
    small = np.array([0.1, -0.1])
    assert np.array_equal(clip_by_norm(small, 1.0), small)
    with pytest.raises(ValueError, match="max_norm"):
        clip_by_norm(v, 0.0)


def test_stiffness_from_action_maps_and_clips_to_range():
    kp = np.array([100.0, 100.0, 25.0])
    assert np.allclose(stiffness_from_action(np.array([-1.0, 1.0, 0.0]), kp), [50.0, 200.0, 31.25])
    out = stiffness_from_action(np.array([-7.0, 3.0, np.float64(1e9)]), kp)
    assert np.allclose(out, [50.0, 200.0, 50.0])


def test_critical_damping_gives_unit_damping_ratio():
    kp, m = 100.0, 2.5
    kd = critical_damping(kp, m)
    zeta = kd / (2 * np.sqrt(kp * m))
    assert np.isclose(zeta, 1.0)


def _random_spd(n, rng):
    A = rng.normal(size=(n, n))
    return A @ A.T + n * np.eye(n)


def test_opspace_matrices_properties():
    rng = np.random.default_rng(0)
    M = _random_spd(7, rng)
    J = rng.normal(size=(6, 7))
    Lambda, J_bar, N = opspace_matrices(M, J, damping=1e-10)
    assert np.allclose(Lambda, np.linalg.inv(J @ np.linalg.inv(M) @ J.T), rtol=1e-6, atol=1e-8)
    assert np.allclose(J @ J_bar, np.eye(6), atol=1e-6)  # J_bar is a right inverse of J
    assert np.allclose(N @ N, N, atol=1e-6)  # projector
    # Null-space torques produce no task-space acceleration: J M^-1 N^T tau = 0.
    tau = rng.normal(size=7)
    assert np.allclose(J @ np.linalg.solve(M, N.T @ tau), 0.0, atol=1e-6)


def test_opspace_matrices_finite_at_singularity():
    M = np.eye(3)
    J = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])  # rank 1
    Lambda, J_bar, N = opspace_matrices(M, J)
    assert np.all(np.isfinite(Lambda)) and np.all(np.isfinite(N))


def test_task_space_force_and_steady_speed():
    # A unit point mass under F = Lambda (kp a - kd v) settles at v = kp a / kd.
    kp, m, dt = 100.0, 1.0, 1e-3
    kd = critical_damping(kp)
    a, v = 0.2, 0.0
    for _ in range(2000):
        f = task_space_force(np.array([[m]]), np.array([kp]), np.array([kd]), np.array([a]), np.array([v]))
        v += dt * f[0] / m
    assert np.isclose(v, kp * a / kd, rtol=1e-3)


def test_nullspace_torques_pull_posture_without_task_motion():
    rng = np.random.default_rng(1)
    M = _random_spd(7, rng)
    J = rng.normal(size=(6, 7))
    _, _, N = opspace_matrices(M, J, damping=1e-10)
    q, q_rest = rng.normal(size=7), rng.normal(size=7)
    tau = nullspace_torques(M, N, q, np.zeros(7), q_rest, kp_null=10.0, kd_null=2 * np.sqrt(10.0))
    assert np.allclose(J @ np.linalg.solve(M, tau), 0.0, atol=1e-6)
    # The resulting joint acceleration moves the posture towards q_rest (positive projection).
    qdd = np.linalg.solve(M, tau)
    assert qdd @ (q_rest - q) > 0


def test_saturate_torques_keeps_direction_within_limits():
    rng = np.random.default_rng(0)
    limits = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
    for _ in range(200):
        u = rng.normal(0, 60, 7)
        b = rng.normal(0, 3, 7)
        tau = saturate_torques(u, b, limits)
        assert np.all(np.abs(tau) <= limits + 1e-9)
        s = np.dot(tau - b, u) / np.dot(u, u)  # tau - b must be s * u, s in [0, 1]
        np.testing.assert_allclose(tau - b, s * u, atol=1e-9)
        assert 0.0 <= s <= 1.0
        # the largest such s: some joint is at its limit unless nothing was scaled
        assert s == pytest.approx(1.0) or np.isclose(np.abs(tau) / limits, 1.0).any()
    small = np.array([1.0, -2.0, 3.0, 0.0, 0.5, -0.5, 0.1])
    np.testing.assert_allclose(saturate_torques(small, 0.1 * small, limits), 1.1 * small)
