"""Physics of the box tasks: penetration, insertion geometry, controller, contact wrench."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from msvf_rl.envs import make_composer_env, make_env
from msvf_rl.envs.box_tasks import KP_ORIENTATION, KP_POSITION
from msvf_rl.envs.task_base import control_step, euler_xyz_to_quat, rotation_error

H = 0.125  # half the box size: the rim plane of both fixtures


def _fixed(**values):
    return {k: (v, v) for k, v in values.items()}


def _start_2d(x=0.9, y=0.0, theta=0.0):
    return _fixed(x=x, y=y, theta=theta)


def _start_3d(x=0.0, y=0.0, z=0.9, rx=0.0, ry=0.0, rz=0.0):
    return _fixed(x=x, y=y, z=z, rx=rx, ry=ry, rz=rz)


def _peak_penetration(task, start, action, steps=60):
    env = make_composer_env(task, seed=0, start_region=start)
    env.reset()
    env.task.track_penetration = True
    peak = 0.0
    for _ in range(steps):
        assert not control_step(env, action)
        peak = max(peak, env.task.max_penetration)
    return peak, env


@pytest.mark.parametrize("task,limit_mm", [("box2d", 1.0), ("box3d", 2.0)])
def test_peak_penetration_at_max_command(task, limit_mm):
    # Several start offsets sample the phase of the impact within a substep (the worst case
    # is a contact that appears just after the check at the start of a substep).
    peaks = []
    for k in range(5):
        off = 0.0013 * k
        if task == "box2d":  # into the rim face x = 0.125, beside the opening
            start, action = _start_2d(x=0.9 + off, y=0.4), np.array([-1.0, 0.0, 0.0])
        else:  # down onto the top face z = 0.125, beside the hole
            start, action = _start_3d(x=0.3, y=0.3, z=0.9 + off), np.r_[0, 0, -1.0, 0, 0, 0]
        peak, env = _peak_penetration(task, start, action)
        peaks.append(peak)
        # The box rests on the rim, pushed by the full (clipped) command: Kp * limit.
        push = KP_POSITION * env.task.lin_limit
        f = env.task.force
        assert (f[0] if task == "box2d" else f[2]) == pytest.approx(push, rel=0.02)
    assert max(peaks) > 0  # it did hit the rim
    assert max(peaks) * 1e3 <= limit_mm, f"peak penetrations (mm): {np.array(peaks) * 1e3}"


def _run_nominal(task, start, clearance, steps, rot_target=None):
    """Linear nominal action -x_hat (env-clipped); with rot_target the rotation part holds
    that orientation instead (2D angle, or 3D rotation vector)."""
    env = make_env(task, 1, 0, clearance=clearance, start_region=start)
    td = env.reset()
    poses, success = [td["pose"][0].clone()], False
    for _ in range(steps):
        a = -td["x_hat"].clone()
        if rot_target is not None:
            n = 2 if task == "box2d" else 3
            a[:, n:] = torch.as_tensor(rot_target, dtype=torch.float32) + a[:, n:]
        td["action"] = a
        td = env.step(td)["next"]
        poses.append(td["pose"][0].clone())
        if td["done"].item():
            success = bool(td["success"].item())
            break
    env.close()
    return torch.stack(poses), success


@pytest.mark.parametrize("clearance", [0.005, 0.002])
def test_aligned_box_inserts_2d(clearance):
    # Slightly off-centre (inside the clearance), so the box rubs rather than flies in.
    poses, success = _run_nominal("box2d", _start_2d(y=0.3 * clearance / 2), clearance, 300)
    assert success
    assert poses[-1, 0].abs() < 0.025


@pytest.mark.parametrize("clearance", [0.005, 0.002])
def test_aligned_box_inserts_3d(clearance):
    poses, success = _run_nominal("box3d", _start_3d(x=0.3 * clearance / 2), clearance, 400)
    assert success


def test_box_rotated_45_deg_cannot_enter():
    poses, success = _run_nominal("box2d", _start_2d(theta=np.pi / 4), 0.005, 150,
                                  rot_target=[np.pi / 4])
    assert not success
    assert poses[:, 0].min() > H  # the centre never passes the rim plane
    assert poses[-1, 0] < 0.4     # but it did reach the opening and presses on it
    poses, success = _run_nominal("box3d", _start_3d(rz=np.pi / 4), 0.005, 150,
                                  rot_target=[0.0, 0.0, np.pi / 4])
    assert not success
    assert poses[:, 2].min() > H
    assert poses[-1, 2] < 0.4


def _world_twist(env):
    d = env.physics.data.ptr
    if env.task.dim == 2:
        return d.qvel.copy()
    w = np.empty(3)
    mujoco.mju_rotVecQuat(w, d.qvel[3:6].copy(), d.qpos[3:7].copy())
    return np.r_[d.qvel[:3], w]


@pytest.mark.parametrize("task,vic", [("box2d", False), ("box3d", False), ("box3d", True)])
def test_free_space_steady_speed(task, vic):
    """Constant command a: v_ss = Kp a / Kd = sqrt(Kp / m) a / 2 (m = mass or inertia)."""
    if task == "box2d":
        start, cmd = _start_2d(x=0.9, y=0.5), np.array([0.0, -0.04, 0.05])
    else:  # tilted start: the body-frame/world-frame conversion matters
        start, cmd = _start_3d(x=0.5, y=0.5, z=0.9, rx=0.4, ry=-0.3, rz=0.7), \
            np.array([-0.03, 0.02, -0.01, 0.04, -0.05, 0.03])
    gains = 0.5  # -> 1.25 Kp
    env = make_composer_env(task, seed=0, start_region=start, vic=vic)
    env.reset()
    action = np.r_[cmd, np.full(cmd.size, gains)] if vic else cmd
    for _ in range(50):  # 1 s; the critically damped transient decays as exp(-t sqrt(Kp/m))
        assert not control_step(env, action)
    n = env.task.n_lin
    inertia = np.diag(env.task.controller.Lambda)
    kp = np.r_[[KP_POSITION] * n, [KP_ORIENTATION] * (cmd.size - n)]
    if vic:
        kp = kp * (0.5 + (gains + 1) * 0.75)
    expected = kp * cmd / (2 * np.sqrt(inertia * kp))
    np.testing.assert_allclose(_world_twist(env), expected, rtol=0.05, atol=1e-9)
    assert env.task.physics_steps_per_control_step * env.physics.timestep() == \
        pytest.approx(0.02)


def test_contact_wrench_equals_sum_of_mj_contact_force():
    env = make_composer_env("box2d", seed=0, start_region=_start_2d(x=0.5, y=0.4, theta=0.3))
    env.reset()
    action = np.array([-1.0, -0.2, 0.05])  # a rotated box pressed and sliding on the rim
    for _ in range(40):
        control_step(env, action)
    task, physics = env.task, env.physics
    m, d = physics.model.ptr, physics.data.ptr
    task.before_step(physics, action, env.random_state)
    task.before_substep(physics, None, env.random_state)
    mujoco.mj_step(m, d)
    task.after_substep(physics, env.random_state)
    assert d.ncon >= 1
    box_geom = int(task._object_geom_ids[0])
    f_ref, t_ref, cf = np.zeros(3), np.zeros(3), np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        if box_geom not in c.geom:
            continue
        mujoco.mj_contactForce(m, d, i, cf)
        f = c.frame.reshape(3, 3).T @ cf[:3]  # force of geom1 on geom2, world frame
        f = -f if c.geom[0] == box_geom else f
        f_ref += f
        t_ref += np.cross(c.pos - d.xpos[task._object_body_id], f)
    ext = task._ext_sum
    np.testing.assert_allclose(ext[3:], f_ref, atol=1e-6)
    np.testing.assert_allclose(ext[:3], t_ref, atol=1e-6)
    assert f_ref[0] > 1.0  # the rim pushes the box back towards +x
    assert abs(t_ref[2]) > 1e-3


def test_reward_and_success_formula():
    env = make_composer_env("box2d", seed=0, start_region=_start_2d(x=0.6, y=-0.8, theta=2.0))
    env.reset()
    t = env.task
    expected = -0.5 * (np.hypot(0.6, -0.8) / np.sqrt(2) + 2.0 / np.pi)
    assert t.reward == pytest.approx(expected)
    assert not t.success
    # Inside the hole (a start there must not touch the walls: tiny rotation only).
    env = make_composer_env("box3d", seed=0, start_region=_start_3d(x=0.001, z=0.005, rz=0.005))
    env.reset()
    assert env.task.success  # |p| < 0.025, each rotation component < 5 deg
    env = make_composer_env("box3d", seed=0, start_region=_start_3d(z=0.03))
    env.reset()
    assert not env.task.success
    q = euler_xyz_to_quat([0.0, 0.1, 0.0])  # 5.7 deg about y
    np.testing.assert_allclose(rotation_error(np.r_[0, 0, 0, q], "R3xSO3"), [0, 0.1, 0],
                               atol=1e-12)
    np.testing.assert_allclose(rotation_error(np.r_[0, 0, 0, -q], "R3xSO3"), [0, 0.1, 0],
                               atol=1e-12)


def test_start_region_override_and_redraw():
    # Behind the fixture (stress-test region) and a region that overlaps the fixture's
    # side block (x, y in the wall): overlapping draws are re-drawn.
    env = make_composer_env("box2d", seed=1, start_region={"x": (-0.99, -0.8)})
    for _ in range(5):
        env.reset()
        assert -0.99 <= env.task.pose[0] <= -0.8
    env = make_composer_env("box2d", seed=2, start_region={"x": (-0.1, 0.9), "y": (0.2, 0.6)})
    for _ in range(10):
        env.reset()
        x, y = env.task.pose[:2]
        assert not env.task._start_overlaps(env.physics)
        assert x > 0.125  # any x inside the side block's span overlaps at these y
    with pytest.raises(ValueError, match="unknown start_region key"):
        make_composer_env("box2d", start_region={"z": (0, 1)})
