"""Franka Panda tasks: model, controller and feasibility of the two insertions."""

import mujoco
import numpy as np
import pytest

from msvf_rl.envs.franka_tasks import CUBE, PEG_LENGTH
from msvf_rl.envs.panda import ARMATURE, JOINT_DAMPING, Q_REST, TORQUE_LIMITS
from msvf_rl.envs.registry import make_composer_env
from msvf_rl.envs.task_base import control_step, rotation_error

TASKS = ("franka_box", "franka_ubongo")


def _env(task, seed=0, **kw):
    env = make_composer_env(task, seed=seed, **kw)
    env.reset()
    return env


def _set_rest(env, q=Q_REST):
    """Put the arm exactly at ``q`` at rest (no start noise)."""
    task, physics = env.task, env.physics
    physics.data.qpos[task._qpos_ids] = q
    physics.data.qvel[:] = 0.0
    physics.forward()
    task._update_outcome(physics)


def _rot_error_world(q_target, q):
    """World-frame rotation vector taking orientation ``q`` to ``q_target``."""
    local = np.empty(3)
    mujoco.mju_subQuat(local, np.asarray(q_target, float), np.asarray(q, float))
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, np.asarray(q, float))
    return R.reshape(3, 3) @ local


def _hold_action(pose, target_pos, target_quat, gain=1.0):
    """Pose error as the velocity-like command: with Kp on it the OSC is a PD servo."""
    return gain * np.concatenate([target_pos - pose[:3], _rot_error_world(target_quat, pose[3:])])


def _tilt_quat(deg):
    q = np.empty(4)
    mujoco.mju_axisAngle2Quat(q, np.array([0.0, 1.0, 0.0]), np.deg2rad(deg))
    return q


def _scripted_insertion(env, tilt_deg=0.0, steps=400, stop_on_success=True):
    """Above the goal (10 cm), then straight down at ~0.12 m/s, orientation held at a tilt of
    ``tilt_deg`` about y; returns per-step (pose, force, success)."""
    task = env.task
    q_target = _tilt_quat(tilt_deg)
    above = True
    log = []
    for _ in range(steps):
        pose = task.pose
        err = np.array([0.0, 0.0, 0.1 if above else -0.01]) - pose[:3]
        rot = _rot_error_world(q_target, pose[3:])
        if above and np.linalg.norm(err) < 5e-4 and np.linalg.norm(rot) < np.deg2rad(0.2):
            above = False
        # Stiff lateral/rotational servo, slow capped descent: the joint damping (1 Nm s/rad,
        # not compensated by the OSC) deflects the object sideways in proportion to speed.
        action = np.concatenate([10 * err[:2], np.clip(err[2:], -0.02, 0.02), 10 * rot])
        assert not control_step(env, action)
        log.append((task.pose.copy(), task.force.copy(), task.success))
        if task.success and stop_on_success:
            break
    return log


@pytest.fixture(scope="module", params=TASKS)
def env(request):
    return _env(request.param)


def test_scene_compiles_with_torque_motors_and_rigid_held_object(env):
    task, physics = env.task, env.physics
    m = physics.model
    assert m.nu == 7 and m.nv == 7  # arm only: the fingers are fixed
    np.testing.assert_allclose(m.actuator_ctrlrange[task._act_ids, 1], TORQUE_LIMITS)
    np.testing.assert_allclose(m.actuator_ctrlrange[task._act_ids, 0], -TORQUE_LIMITS)
    np.testing.assert_allclose(m.dof_armature[task._dof_ids], ARMATURE)
    np.testing.assert_allclose(m.dof_damping[task._dof_ids], JOINT_DAMPING)
    hand = physics.bind(task.panda.hand).element_id
    obj = task._object_body_id
    assert m.body_parentid[obj] == hand and m.body_weldid[obj] == m.body_weldid[hand]
    # Collision meshes from example-robot-data's STLs, drawn with converted DAE visuals.
    mesh_geoms = m.geom_type == mujoco.mjtGeom.mjGEOM_MESH
    colliding = mesh_geoms & (m.geom_contype > 0)
    drawn = mesh_geoms & (m.geom_contype == 0) & (m.geom_conaffinity == 0)
    assert colliding.sum() == 9 and drawn.sum() > 9
    assert m.opt.timestep == pytest.approx(0.002) and task.physics_steps_per_control_step == 10
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert np.all(m.opt.gravity == 0)
    assert task.max_steps == 400


def test_rest_pose_puts_object_above_goal_pointing_down(env):
    _set_rest(env)
    physics = env.physics
    pose = env.task.object_pose(physics)
    assert np.linalg.norm(pose[:3] - [0.0, 0.0, 0.4]) < 0.02
    R = physics.data.xmat[env.task._object_body_id].reshape(3, 3)
    insertion_axis = -R[:, 2]  # the object goes in along its -z axis
    assert np.degrees(np.arccos(np.clip(-insertion_axis[2], -1, 1))) < 5.0
    assert np.degrees(np.linalg.norm(rotation_error(pose, "R3xSO3"))) < 5.0


def test_reset_noise_is_bounded_and_seeded():
    starts = []
    for seed in (0, 1):
        env = _env("franka_box", seed=seed)
        starts.append(env.physics.data.qpos[env.task._qpos_ids].copy())
        assert np.all(np.abs(starts[-1] - Q_REST) <= 0.05 + 1e-12)
        assert np.all(env.physics.data.qvel == 0)
    assert not np.allclose(starts[0], starts[1])


def test_osc_tracks_cartesian_step_in_free_space(env):
    _set_rest(env)
    task, physics = env.task, env.physics
    start = task.pose.copy()
    target = start[:3] + np.array([0.05, 0.0, 0.0])
    lo, hi = physics.model.jnt_range[task._qpos_ids].T
    worst_limit = -np.inf
    for _ in range(50):  # 1 s
        assert not control_step(env, _hold_action(task.pose, target, start[3:]))
        q = physics.data.qpos[task._qpos_ids]
        worst_limit = max(worst_limit, np.max(np.maximum(lo - q, q - hi)))
        assert not physics.data.ncon  # free space
    assert np.linalg.norm(task.pose[:3] - target) < 0.005
    assert np.degrees(np.linalg.norm(_rot_error_world(start[3:], task.pose[3:]))) < 0.5
    assert worst_limit < 0.0


@pytest.mark.parametrize("task_name", TASKS)
def test_full_osc_moves_object_along_the_commanded_line_at_full_speed(task_name):
    # A 0.36 m move commanded as one PD step asks the shoulder for ~3x its torque limit and
    # reaches ~2 m/s: the default controller (no Jdot qdot / Coriolis terms, per-joint
    # clipping) leaves the line by 3.9 cm; full_osc must stay within 5 mm of it (3.8 mm
    # measured), and no motor is ever asked for more than its limit.
    env = _env(task_name, full_osc=True)
    _set_rest(env)
    task, physics = env.task, env.physics
    start = task.pose.copy()
    target = start[:3] + np.array([0.03, -0.03, -0.35])
    line = (target - start[:3]) / np.linalg.norm(target - start[:3])
    worst_off_line, worst_torque = 0.0, 0.0
    for _ in range(40):
        assert not control_step(env, _hold_action(task.pose, target, start[3:]))
        rel = task.pose[:3] - start[:3]
        worst_off_line = max(worst_off_line, float(np.linalg.norm(rel - (rel @ line) * line)))
        worst_torque = max(worst_torque, float(np.max(np.abs(physics.data.ctrl[task._act_ids]) / TORQUE_LIMITS)))
    assert np.linalg.norm(task.pose[:3] - target) < 0.005
    assert worst_off_line < 0.005, worst_off_line
    assert worst_torque <= 1.0 + 1e-9


def test_nullspace_term_restores_posture_while_hand_holds(env):
    _set_rest(env)
    task, physics = env.task, env.physics
    task.controller.update_dynamics()
    null_dir = np.linalg.svd(task.controller.J)[2][-1]  # the 7-dof arm's 1-d null space
    _set_rest(env, Q_REST + 0.3 * null_dir)
    hold = task.pose.copy()
    posture_error = [np.linalg.norm(physics.data.qpos[task._qpos_ids] - Q_REST)]
    drift = 0.0
    for _ in range(150):  # 3 s
        assert not control_step(env, _hold_action(task.pose, hold[:3], hold[3:]))
        posture_error.append(np.linalg.norm(physics.data.qpos[task._qpos_ids] - Q_REST))
        drift = max(drift, np.linalg.norm(task.pose[:3] - hold[:3]))
    assert posture_error[-1] < 0.2 * posture_error[0]
    assert drift < 0.003


@pytest.mark.parametrize("clearance", [0.005, 0.002])
@pytest.mark.parametrize("task_name", TASKS)
def test_scripted_trajectory_inserts(task_name, clearance):
    env = _env(task_name, clearance=clearance)
    log = _scripted_insertion(env)
    assert log[-1][2], f"no success in {len(log)} steps, final pose {log[-1][0]}"
    # Keep pushing: the object goes all the way in, to the goal pose (centre at the origin).
    log = _scripted_insertion(env, steps=100, stop_on_success=False)
    pose = log[-1][0]
    assert np.linalg.norm(pose[:3]) < 0.003
    assert np.degrees(np.abs(rotation_error(pose, "R3xSO3"))).max() < 1.0
    assert log[-1][1][2] > 1.0  # resting on the table: the contact pushes the object up


@pytest.mark.parametrize("task_name", TASKS)
def test_misaligned_trajectory_touches_but_does_not_insert(task_name):
    env = _env(task_name, clearance=0.005)
    log = _scripted_insertion(env, tilt_deg=10.0)
    assert not any(success for _, _, success in log)
    assert max(np.linalg.norm(f[:3]) for _, f, _ in log) > 10.0
    # Stuck on the rim: never inside the success radius.
    assert min(np.linalg.norm(p[:3]) for p, _, _ in log) > 0.025


def test_held_object_stays_rigid_on_hand_through_contact():
    env = _env("franka_ubongo")
    task, physics = env.task, env.physics
    d = physics.data
    hand = physics.bind(task.panda.hand).element_id
    obj = task._object_body_id

    def offset():
        return d.xmat[hand].reshape(3, 3).T @ (d.xpos[obj] - d.xpos[hand])

    ref = offset()
    rng = np.random.default_rng(0)
    worst, contact_steps = 0.0, 0
    for _ in range(task.max_steps):
        # Push down onto the pieces with random lateral and rotational commands.
        action = np.concatenate([rng.normal(0, 0.2, 2), [-0.3], rng.normal(0, 0.3, 3)])
        assert not control_step(env, action)
        worst = max(worst, np.linalg.norm(offset() - ref))
        contact_steps += np.linalg.norm(task.force[:3]) > 1.0
    assert contact_steps > 100
    assert worst < 1e-3


def test_contact_force_is_world_frame_wrench_on_object():
    env = _env("franka_box")
    _set_rest(env)
    task = env.task
    # Press the peg onto the block top next to the hole with a servo target 3 cm inside it.
    start = task.pose.copy()
    top = -0.025 + PEG_LENGTH / 2  # peg centre height when resting on the block top
    target = np.array([0.06, 0.0, top - 0.03])
    for _ in range(100):
        action = _hold_action(task.pose, target, start[3:])
        control_step(env, action)
    # At rest the contact balances the commanded task force, F_contact = -Lambda kp a
    # (Lambda couples the axes, so a vertical command also pushes sideways: friction holds).
    commanded = task.controller.Lambda @ (150.0 * action)
    np.testing.assert_allclose(task.force[:3], -commanded[:3],
                               atol=0.05 * np.linalg.norm(commanded[:3]))
    assert task.force[2] > 20.0
    d = env.physics.data
    fixture = set(env.physics.bind(task.fixture.geoms).element_id)
    pairs = {tuple(sorted(d.contact.geom[i])) for i in range(d.ncon)}
    assert pairs and all(set(p) & fixture and set(p) & set(task._object_geom_ids) for p in pairs)


def test_ubongo_red_piece_fills_gap_exactly():
    from msvf_rl.envs.franka_tasks import BLUE_CELLS, GREEN_CELLS, RED_CELLS

    cells = [*GREEN_CELLS, *BLUE_CELLS, *RED_CELLS]
    assert len(set(cells)) == len(cells)  # no overlap
    # Together they fill a 7 x 2 block, bar the green top's outer corner.
    full = {(i, j) for i in range(-3, 4) for j in range(2)}
    assert full - set(cells) == {(-3, 1)}
    env = _env("franka_ubongo", clearance=0.002)
    m = env.physics.model
    red = [i for i in range(m.ngeom) if m.geom_bodyid[i] == env.task._object_body_id]
    assert sum(np.prod(2 * m.geom_size[i]) for i in red) == pytest.approx(4 * CUBE**3)


@pytest.mark.parametrize("task_name", TASKS)
def test_make_env_runs_franka_tasks_with_the_shared_layout(task_name):
    import torch

    from msvf_rl.envs import make_env

    env = make_env(task_name, num_envs=2, seed=0, vic=True)
    assert env.manifold == "R3xSO3" and env.command_dim == 6 and env.gain_dim == 6
    assert env.max_steps == 400
    td = env.rollout(3, break_when_any_done=False)
    assert td["pose"].shape == (2, 3, 7) and td["force"].shape == (2, 3, 6)
    assert td["x_hat"].shape == (2, 3, 6) and td["action"].shape == (2, 3, 12)
    assert td["next", "reward"].shape == (2, 3, 1)
    assert torch.all(td["next", "reward"] <= 0) and torch.all(td["next", "reward"] >= -1)
    assert torch.all((td["next", "force_normalised"] >= 0) & (td["next", "force_normalised"] <= 1))
    # Rest pose near (0, 0, 0.4) pointing down: x_hat ~ (0, 0, 0.4, small rotation).
    x_hat = td["x_hat"][:, 0]
    assert torch.allclose(x_hat[:, :3], torch.tensor([0.0, 0.0, 0.4]), atol=0.05)
    assert torch.all(x_hat[:, 3:].norm(dim=-1) < np.deg2rad(8))
    env.close()
    fixed = make_env(task_name, num_envs=1, seed=0, learn_rotation=False, transforms=False)
    assert fixed.manifold == "R3" and fixed.action_spec.shape == (1, 3)
    fixed.close()


def test_bad_options_are_rejected():
    from msvf_rl.envs.franka_tasks import FrankaInsertionTask

    with pytest.raises(ValueError, match="scene"):
        FrankaInsertionTask("peg")
    with pytest.raises(ValueError, match="clearance"):
        FrankaInsertionTask("box", clearance=0.0)
    with pytest.raises(ValueError, match="start_region"):
        FrankaInsertionTask("box", start_region={"x": (0, 1)}, visual=False)


def test_visuals_are_converted_once_into_the_cache(tmp_path, monkeypatch):
    from msvf_rl.envs import panda

    monkeypatch.setenv("MSVF_RL_CACHE", str(tmp_path))
    folder, manifest = panda.visual_parts()
    assert folder.parent == tmp_path
    assert set(manifest) == {*panda._LINKS, "finger"}
    colours = {tuple(p["rgba"]) for parts in manifest.values() for p in parts}
    assert len(colours) >= 2 and all(0 <= c <= 1 for rgba in colours for c in rgba)
    assert all((folder / p["file"]).stat().st_size > 0 for ps in manifest.values() for p in ps)
    monkeypatch.setattr(panda, "_convert_visuals", lambda *a: pytest.fail("converted twice"))
    assert panda.visual_parts()[1] == manifest


def test_urdf_is_converted_once_per_process_and_each_panda_owns_its_model(monkeypatch):
    from msvf_rl.envs import panda

    panda._urdf_to_mjcf_xml()  # converted at most once before this test
    monkeypatch.setattr(mujoco.MjSpec, "from_string", lambda *a: pytest.fail("URDF converted again"))
    a, b = panda.Panda(finger_gap=0.01, visual=False), panda.Panda(finger_gap=0.03, visual=False)
    # Two mutable MJCF models parsed from the one cached string: editing one leaves the other.
    a.mjcf_model.find("joint", "joint1").damping = 5.0
    assert b.mjcf_model.find("joint", "joint1").damping == JOINT_DAMPING
    assert a.mjcf_model.find("body", "leftfinger").pos[1] == pytest.approx(0.005)
    assert b.mjcf_model.find("body", "leftfinger").pos[1] == pytest.approx(0.015)


def test_failed_conversion_falls_back_to_collision_meshes(tmp_path, monkeypatch):
    from msvf_rl.envs import panda

    def broken(src, dst):
        raise RuntimeError("no collada")

    monkeypatch.setenv("MSVF_RL_CACHE", str(tmp_path))
    monkeypatch.setattr(panda, "_convert_visuals", broken)
    with pytest.warns(UserWarning, match="collision meshes"):
        robot = panda.Panda()
    geoms = robot.mjcf_model.find_all("geom")
    assert geoms and all(g.group == 0 for g in geoms)  # drawn and colliding
    assert not list(tmp_path.iterdir())  # no half-written cache left behind
