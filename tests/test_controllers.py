"""The controller objects of msvf_rl.control on their own: a free body on a bare MuJoCo model,
the arm OSC on a private MjData of the Panda scene (no task hooks, no env)."""

import mujoco
import numpy as np
import pytest

from msvf_rl.control import ActionLayout, FreeBodyController, rotation_error

_BODY_XML = """
<mujoco>
  <option timestep="0.001" gravity="0 0 0"/>
  <worldbody>
    <body name="box">
      {joints}
      <geom type="box" size="0.1 0.05 0.05" mass="{mass}" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
"""
_PLANAR = ('<joint name="x" type="slide" axis="1 0 0"/><joint name="y" type="slide" axis="0 1 0"/>'
           '<joint name="theta" type="hinge" axis="0 0 1"/>')
_SPATIAL = ('<joint name="x" type="slide" axis="1 0 0"/><joint name="y" type="slide" axis="0 1 0"/>'
            '<joint name="z" type="slide" axis="0 0 1"/><joint name="rot" type="ball"/>')


def _free_body(manifold, *, vic=False, learn_rotation=True, limits=(0.2, 0.1), mass=2.0,
               kp_force=None):
    joints = _PLANAR if manifold == "R2xSO2" else _SPATIAL
    m = mujoco.MjModel.from_xml_string(_BODY_XML.format(joints=joints, mass=mass))
    d = mujoco.MjData(m)
    layout = ActionLayout(manifold, limits, vic=vic, learn_rotation=learn_rotation)
    D = layout.task_dim
    kp_force = kp_force if kp_force is not None else [100.0] * layout.n_lin + [25.0] * layout.n_rot
    c = FreeBodyController(layout, kp_force=kp_force)
    c.bind(m, d, qpos_adr=0, dof_adr=0, body_id=1)
    assert D == m.nv
    return c, m, d


def _run(c, m, d, action, pose, steps):
    for _ in range(steps):
        c.set_command(action, pose)
        for _ in range(20):
            c.apply()
            mujoco.mj_step(m, d)


def test_action_layout_dims_and_bad_input():
    lay = ActionLayout("R3xSO3", (0.7, 0.5), vic=True, learn_rotation=False)
    assert (lay.n_lin, lay.n_rot, lay.task_dim, lay.command_dim, lay.gain_dim, lay.action_dim) == (3, 3, 6, 3, 6, 9)
    assert (lay.lin_limit, lay.ang_limit) == (0.7, 0.5)
    lay2 = ActionLayout("R2xSO2", (0.2, 0.1))
    assert (lay2.command_dim, lay2.gain_dim, lay2.action_dim) == (3, 0, 3)
    with pytest.raises(ValueError, match="'SE3'"):
        ActionLayout("SE3", (1.0, 1.0))
    with pytest.raises(ValueError, match="limits"):
        ActionLayout("R2xSO2", (0.0, 1.0))


def test_free_body_moves_along_the_clipped_command_at_the_steady_speed():
    c, m, d = _free_body("R2xSO2", mass=2.0)
    action = np.array([3.0, -4.0, 0.0])  # |linear| = 5, far beyond the 0.2 limit
    _run(c, m, d, action, np.zeros(3), steps=50)  # 1 s: the transient decays as exp(-t sqrt(Kp/m))
    np.testing.assert_allclose(c.command, [0.12, -0.16, 0.0], rtol=1e-12)  # direction kept, |a| = 0.2
    # Steady state F = 0: v = kp a / kd = sqrt(Kp / m) a / 2 (Kp 100 N/m, m 2 kg).
    expected = np.sqrt(100.0 / 2.0) * c.command[:2] / 2.0
    np.testing.assert_allclose(d.qvel[:2], expected, rtol=0.02)
    np.testing.assert_allclose(c.kd, 2.0 * np.sqrt(c.kp))


def test_free_body_clipping_bounds_both_norms_and_keeps_small_commands():
    c, _, _ = _free_body("R3xSO3", limits=(0.7, 0.5))
    rng = np.random.default_rng(0)
    for _ in range(50):
        a = rng.normal(0.0, 2.0, 6)
        c.set_command(a, None)
        lin, ang = c.command[:3], c.command[3:]
        assert np.linalg.norm(lin) <= 0.7 + 1e-12 and np.linalg.norm(ang) <= 0.5 + 1e-12
        for part, raw in ((lin, a[:3]), (ang, a[3:])):  # scaled, never turned
            np.testing.assert_allclose(np.cross(part, raw), 0.0, atol=1e-12)
    small = np.array([0.1, -0.2, 0.05, 0.1, 0.0, -0.2])
    c.set_command(small, None)
    np.testing.assert_array_equal(c.command, small)


def test_free_body_vic_maps_gain_actions_onto_the_stiffness_range():
    c, m, _ = _free_body("R2xSO2", vic=True, mass=2.0)
    np.testing.assert_allclose(c.kp_nominal, [50.0, 50.0, 25.0 / m.body_inertia[1][2]])  # Kp / m
    c.set_command(np.r_[0.0, 0.0, 0.0, -1.0, 1.0, 0.0], None)
    np.testing.assert_allclose(c.kp / c.kp_nominal, [0.5, 2.0, 1.25])
    c.set_command(np.r_[0.0, 0.0, 0.0, -7.0, 9.0, 0.5], None)  # outside [-1, 1]: clipped
    np.testing.assert_allclose(c.kp / c.kp_nominal, [0.5, 2.0, 1.625])
    np.testing.assert_allclose(c.kd, 2.0 * np.sqrt(c.kp))


def test_free_body_rotation_controller_and_world_frame_torque():
    # learn_rotation=False: the rotation command is -rotation_error(pose), clipped.
    c, _, d = _free_body("R3xSO3", learn_rotation=False, limits=(0.7, 0.3))
    q = np.empty(4)
    mujoco.mju_axisAngle2Quat(q, np.array([0.0, 0.6, 0.8]), 0.4)
    d.qpos[3:7] = q
    pose = np.r_[d.qpos[:3], q]
    c.set_command(np.array([0.0, 0.0, 0.1]), pose)
    np.testing.assert_allclose(c.command[3:], -0.3 * np.array([0.0, 0.6, 0.8]), atol=1e-12)
    np.testing.assert_allclose(rotation_error(pose, "R3xSO3"), 0.4 * np.array([0.0, 0.6, 0.8]))
    # At rest the wrench is Lambda kp a; the ball joint's force is in the body frame (R^T tau).
    c.apply()
    wrench = c.Lambda @ (c.kp * c.command)
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, q)
    np.testing.assert_allclose(d.qfrc_applied[:3], wrench[:3], atol=1e-12)
    np.testing.assert_allclose(R.reshape(3, 3) @ d.qfrc_applied[3:], wrench[3:], atol=1e-12)
    # A push changes the world twist by dv.
    dv = np.array([0.1, 0.0, -0.2, 0.3, -0.1, 0.2])
    v0 = c.task_velocity().copy()
    c.add_task_velocity(dv)
    np.testing.assert_allclose(c.task_velocity() - v0, dv, atol=1e-12)


def test_controller_rejects_misuse():
    layout = ActionLayout("R2xSO2", (0.2, 0.1))
    c = FreeBodyController(layout, kp_force=[100.0, 100.0, 25.0])
    with pytest.raises(RuntimeError, match="before bind"):
        c.set_command(np.zeros(3), None)
    with pytest.raises(ValueError, match="kp_force must be 3"):
        FreeBodyController(layout, kp_force=[100.0, 25.0])
    c, _, _ = _free_body("R2xSO2", vic=True)
    with pytest.raises(ValueError, match=r"shape \(6,\)"):
        c.set_command(np.zeros(3), None)


def test_arm_osc_accelerates_the_site_as_commanded_and_pushes_in_joint_space():
    """On a private MjData of the Panda scene at rest in Q_REST: the OSC torques give the
    site the task acceleration kp a (Lambda inverts J M^-1 J^T; the posture term is zero in
    Q_REST), and a push changes the site twist by dv with the minimum-norm joint change."""
    from msvf_rl.control import OperationalSpaceController
    from msvf_rl.envs import make_composer_env
    from msvf_rl.envs.franka_tasks import panda_controller
    from msvf_rl.envs.panda import Q_REST

    env = make_composer_env("franka_box", seed=0)
    t = env.task
    m = env.physics.model.ptr
    d = mujoco.MjData(m)
    d.qpos[t._qpos_ids] = Q_REST
    mujoco.mj_forward(m, d)
    c = panda_controller()
    c.bind(m, d, t._site_id, t._dof_ids, t._qpos_ids, t._act_ids)
    a = np.array([0.01, -0.02, 0.015, 0.02, 0.0, -0.01])
    c.set_command(a, None)
    c.apply()
    assert np.all(np.abs(d.ctrl) < 0.5 * m.actuator_ctrlrange[:, 1])  # no motor clipping
    mujoco.mj_forward(m, d)
    site_acc = c.J @ d.qacc[t._dof_ids]
    np.testing.assert_allclose(site_acc, 150.0 * a, rtol=0.01, atol=1e-3 * 150.0 * np.abs(a).max())
    dv = np.array([0.0, 0.3, 0.0, 0.0, 0.0, 0.2])
    c.add_task_velocity(dv)
    np.testing.assert_allclose(c.task_velocity(), dv, atol=1e-9)
    with pytest.raises(ValueError, match="'R3xSO3'"):
        OperationalSpaceController(ActionLayout("R2xSO2", (0.2, 0.1)), kp=150.0, q_rest=Q_REST,
                                   torque_limits=np.ones(7), joint_damping=1.0, kp_null=10.0)
