"""Shared composer-task logic of every insertion task (box and Franka).

A task subclass builds the scene and its controller (``msvf_rl.control``: a
``FreeBodyController`` or the arm's ``OperationalSpaceController``, which own the action
layout, norm clipping, VIC, the gains, the linear rotation controller of
``learn_rotation=False`` and ``F = Lambda (kp a - kd xdot)``), and supplies ``_bind`` (ids,
array views, ``controller.bind``), ``object_pose``, ``_sample_start`` and the ``object_geoms``;
this base owns:

- the controller's schedule: ``controller.set_command(action, pose)`` in ``before_step``,
  ``controller.apply()`` in ``before_substep``;
- the net contact wrench on the object body (world frame, torque about the body origin),
  accumulated in ``after_substep`` and averaged over the control step; substeps without
  contacts cost nothing. The object must not be driven through ``xfrc_applied`` (it would
  show up in ``cfrc_ext``, which this reads): apply generalised forces or actuators;
- success, the dense reward, termination (discount 0 on success) and start-state
  re-drawing when the start overlaps the scene;
- ``control_step``: the fast path that steps a composer environment through the task's hooks
  only (see its docstring), with instability detection;
- the optional mid-episode push (robustness tests), task option
  ``push={"step": k, "impulse": dv}``: once per episode, before control step ``k`` (0-based,
  i.e. after ``k`` steps), the object's world-frame task velocity (v, omega) is changed by
  ``dv`` (m/s and rad/s; task_dim entries: 2D vx, vy, wz; 3D v, omega), through
  ``controller.add_task_velocity`` (box tasks: the object joints' qvel; Franka: the
  minimum-norm joint velocity change with J dq = dv). The controller then sees the changed
  velocity from the first substep on. An episode that ends before step ``k`` is not pushed.

Reward (dense, in [-1, 0]):  r = -( |p| / p_max + |rot| / pi ) / 2, with p the object
position (goal at the origin), p_max the largest distance inside the workspace
(sqrt(dim) * WORKSPACE) and |rot| the rotation angle to the goal orientation in [0, pi]
(2D: |wrap(theta)|; 3D: the norm of the rotation vector).
"""

from __future__ import annotations

import abc

import mujoco
import numpy as np
from dm_control import composer
from dm_control.composer.observation import observable
from dm_control.rl import control as rl_control
from dm_env import specs

from msvf_rl.control import ImpedanceController, rotation_error

SUCCESS_POSITION = 0.025
SUCCESS_ROTATION = np.deg2rad(5.0)

_INSTABILITY_WARNINGS = np.array([
    int(mujoco.mjtWarning.mjWARN_BADQPOS), int(mujoco.mjtWarning.mjWARN_BADQVEL),
    int(mujoco.mjtWarning.mjWARN_BADQACC), int(mujoco.mjtWarning.mjWARN_BADCTRL)])

_YZX, _ZXY = np.array([1, 2, 0]), np.array([2, 0, 1])  # cross product by index


def euler_xyz_to_quat(angles) -> np.ndarray:
    """Intrinsic x-y-z Euler angles -> unit quaternion (w, x, y, z), via MuJoCo."""
    q = np.empty(4)
    mujoco.mju_euler2Quat(q, np.asarray(angles, dtype=np.float64), "XYZ")
    return q


def _layout_attribute(name: str) -> property:
    return property(lambda self: getattr(self.controller.layout, name),
                    doc=f"``controller.layout.{name}`` (msvf_rl.control.ActionLayout)")


class InsertionTask(composer.Task, abc.ABC):
    """Base class of the insertion tasks; see the module docstring.

    Subclasses build their scene (``root_entity``) and controller before calling this
    ``__init__``: it sets the physics and control timesteps on the root entity's MJCF.

    Args:
      controller: the task's ``msvf_rl.control.ImpedanceController`` (unbound; ``_bind`` binds
        it). Its ``layout`` is the task's action layout and pose manifold (the layout
        attributes ``manifold_full``, ``n_lin``, ``command_dim``, ``lin_limit``, ... read it).
      start_region: {name: (low, high)} uniform start ranges, names defined by the subclass.
      max_force: per-component maximum of the wrench used by ``ForceNormalisation``.
      push: None, or ``{"step": k, "impulse": dv}`` (see the module docstring).
    """

    manifold_full = _layout_attribute("manifold")
    n_lin = _layout_attribute("n_lin")
    n_rot = _layout_attribute("n_rot")
    task_dim = _layout_attribute("task_dim")
    command_dim = _layout_attribute("command_dim")
    gain_dim = _layout_attribute("gain_dim")
    action_dim = _layout_attribute("action_dim")
    lin_limit = _layout_attribute("lin_limit")
    ang_limit = _layout_attribute("ang_limit")
    vic = _layout_attribute("vic")
    learn_rotation = _layout_attribute("learn_rotation")
    # The fixed camera of the task's MJCF that videos (python -m msvf_rl.record) are rendered
    # from; -1 is MuJoCo's free camera, for a task that names none.
    camera: str | int = -1

    def __init__(self, *, controller: ImpedanceController, max_steps, start_region, max_force,
                 control_timestep, physics_timestep, max_start_attempts=1000, push=None):
        if not isinstance(controller, ImpedanceController):
            raise TypeError(f"controller must be a msvf_rl.control.ImpedanceController, got "
                            f"{type(controller).__name__}")
        self.controller = controller
        if int(max_steps) != max_steps or max_steps < 1:
            raise ValueError(f"max_steps must be a whole number of control steps >= 1, got {max_steps!r}")
        self.max_steps = int(max_steps)
        self.start_region = {k: (float(lo), float(hi)) for k, (lo, hi) in start_region.items()}
        self.max_force = np.asarray(max_force, dtype=np.float64)
        self.max_start_attempts = int(max_start_attempts)
        self._push_step, self._push_dv = self._parse_push(push)
        self.p_max = np.sqrt(self.n_lin) * 1.0  # workspace [-1, 1]^n
        self.set_timesteps(control_timestep=control_timestep,
                           physics_timestep=physics_timestep)
        self._n_sub = self.physics_steps_per_control_step

        self._ext_sum = np.zeros(6)  # cfrc_ext layout: (torque, force)
        self.force = np.zeros(self.task_dim)
        self.pose = None
        self.success = False
        self.reward = -1.0
        self.steps = 0
        # Diagnostic (tests, benchmarks): deepest contact of the scene in the last control
        # step, tracked only when enabled (it costs a contact-array read per substep).
        self.track_penetration = False
        self.max_penetration = 0.0
        self._object_geom_ids = None
        self._object_body_id = 0  # set by the subclass in _bind: the object's body

    def _parse_push(self, push):
        """(step, dv) of the push option; step -1 = no push."""
        if push is None:
            return -1, np.zeros(self.task_dim)
        if not hasattr(push, "keys") or set(push.keys()) != {"step", "impulse"}:
            raise ValueError(f"push must be {{'step': k, 'impulse': [{self.task_dim} floats]}}, "
                             f"got {push!r}")
        step = push["step"]
        if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
            raise ValueError(f"push['step'] must be an integer >= 0, got {step!r}")
        dv = np.asarray(push["impulse"], dtype=np.float64)
        if dv.shape != (self.task_dim,) or not np.isfinite(dv).all():
            raise ValueError(f"push['impulse'] must be {self.task_dim} finite numbers (velocity "
                             f"change (v, omega) of a {self.manifold_full} task), got {push['impulse']!r}")
        return int(step), dv

    # ------------------------------------------------------------------ subclass interface
    @abc.abstractmethod
    def _bind(self, physics):
        """Cache ids and array views for ``physics`` and bind ``self.controller`` to its
        ``MjModel``/``MjData`` (called from ``after_compile``)."""

    @abc.abstractmethod
    def object_pose(self, physics) -> np.ndarray:
        """Object pose in the layout of the env's ``pose`` key (a new array)."""

    @abc.abstractmethod
    def _sample_start(self, physics, random_state) -> None:
        """Write one start state (from ``self.start_region``) into ``physics`` (qpos, qvel)."""

    @property
    @abc.abstractmethod
    def object_geoms(self):
        """MJCF geoms of the object: starts where they penetrate anything are re-drawn.

        The ``force`` observation is the contact wrench on ``self._object_body_id``."""

    # ------------------------------------------------------------------ composer hooks
    def after_compile(self, physics, random_state):
        # Raw MjModel/MjData: dm_control's property chain costs ~1 us per access per substep.
        self._m, self._d = physics.model.ptr, physics.data.ptr
        self._object_geom_ids = np.array(physics.bind(self.object_geoms).element_id)
        self._bind(physics)
        b = self._object_body_id
        # cfrc_ext torques are about the com of the body's kinematic tree; that is the body
        # origin only for a single-body tree with its com at the origin (the box).
        self._shift_torque = bool(self._m.body_rootid[b] != b
                                  or np.any(self._m.body_ipos[b] != 0))

    @property
    def task_observables(self):
        return {
            "pose": observable.Generic(lambda physics: self.object_pose(physics)),
            "force": observable.Generic(lambda physics: self.force.copy()),
        }

    def action_spec(self, physics):
        return specs.Array((self.action_dim,), np.float64, name="action")

    def initialize_episode(self, physics, random_state):
        for _ in range(self.max_start_attempts):
            self._sample_start(physics, random_state)
            physics.forward()
            if not self._start_overlaps(physics):
                break
        else:
            raise composer.EpisodeInitializationError(
                f"no start without overlap in {self.max_start_attempts} draws from "
                f"start_region={self.start_region}")
        self.steps = 0
        self.force[:] = 0.0
        self.max_penetration = 0.0
        self._update_outcome(physics)

    def _start_overlaps(self, physics) -> bool:
        d = physics.data.ptr
        n = d.ncon
        if n == 0:
            return False
        geom = d.contact.geom[:n]
        mine = np.isin(geom, self._object_geom_ids).any(axis=1)
        # A micrometre of tolerance: a box resting exactly on a face reads dist ~ -1e-16.
        return bool((d.contact.dist[:n][mine] < -1e-6).any())

    def before_step(self, physics, action, random_state):
        self.controller.set_command(action, self.pose)
        if self.steps == self._push_step:
            self.controller.add_task_velocity(self._push_dv)
        self._ext_sum[:] = 0.0
        self.max_penetration = 0.0

    def before_substep(self, physics, action, random_state):
        self.controller.apply()

    def after_substep(self, physics, random_state):
        d = self._d
        n = d.ncon
        if n == 0:  # free flight: nothing to add, and no C call
            return
        if self.track_penetration:
            self.max_penetration = max(self.max_penetration,
                                       -float(d.contact.dist[:n].min()))
        # mj_rnePostConstraint fills cfrc_ext: the sum over the body's contacts of what
        # mj_contactForce returns, rotated to the world frame (tests/test_box_physics.py
        # checks it against that sum), in one C call instead of a Python loop per contact.
        mujoco.mj_rnePostConstraint(self._m, d)
        b = self._object_body_id
        ext = d.cfrc_ext[b]  # (torque, force) about the subtree com of the body's root
        if self._shift_torque:
            # Torque about the object origin: tau_o = tau_c + (c - o) x f.
            f = ext[3:]
            r = d.subtree_com[self._m.body_rootid[b]] - d.xpos[b]
            self._ext_sum[:3] += r[_YZX] * f[_ZXY] - r[_ZXY] * f[_YZX]
        self._ext_sum += ext

    def after_step(self, physics, random_state):
        ext = self._ext_sum
        if self.n_lin == 3:
            self.force[:3] = ext[3:]
            self.force[3:] = ext[:3]
        else:
            self.force[:2] = ext[3:5]
            self.force[2] = ext[2]
        self.force /= self._n_sub
        self.steps += 1
        self._update_outcome(physics)

    def _update_outcome(self, physics):
        self.pose = self.object_pose(physics)
        p = self.pose[:self.n_lin]
        rot = rotation_error(self.pose, self.manifold_full)
        dist, angle = float(np.linalg.norm(p)), float(np.linalg.norm(rot))
        self.success = dist < SUCCESS_POSITION and bool(np.all(np.abs(rot) < SUCCESS_ROTATION))
        self.reward = -0.5 * (dist / self.p_max + angle / np.pi)

    def get_reward(self, physics):
        return self.reward

    def should_terminate_episode(self, physics):
        return self.success

    def get_discount(self, physics):
        return 0.0 if self.success else 1.0


def control_step(env: composer.Environment, action: np.ndarray) -> bool:
    """One control step of ``env`` through its task's hooks; returns True on instability.

    The fast path used by ``InsertionEnv``: it calls the task's ``before_step``,
    ``before_substep``/``mujoco.mj_step``/``after_substep`` x n and ``after_step`` exactly as
    ``composer.Environment.step`` does, but skips what we do not use there: the observation
    updater (observations are read from the task), the dm_env TimeStep, entity hooks (the
    insertion entities have none) and dm_control's per-substep ``check_invalid_state``.
    Instead, instability is checked once per control step: MuJoCo's bad-qpos/qvel/qacc/ctrl
    warning counters (MuJoCo resets the data when it raises them) and a finiteness check of
    the state; a ``PhysicsError`` or ``FloatingPointError`` from a hook counts too. The
    caller ends the episode as truncated and resets the environment.
    """
    task = env.task
    physics = env.physics
    rs = env.random_state
    m, d = physics.model.ptr, physics.data.ptr
    warnings = d.warning.number
    before = int(warnings[_INSTABILITY_WARNINGS].sum())
    try:
        task.before_step(physics, action, rs)
        for _ in range(task._n_sub):
            task.before_substep(physics, action, rs)
            mujoco.mj_step(m, d)
            task.after_substep(physics, rs)
        if not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()):
            return True
        # After mj_step the derived quantities (xpos, Jacobians, contacts) describe the state
        # before the last integration. One mj_forward makes them a function of the current
        # integration state: the outcome and the next control step read fresh kinematics, and
        # a state restored with mj_setState + mj_forward (InsertionEnv.set_runtime_state)
        # continues bit-identically.
        mujoco.mj_forward(m, d)
        task.after_step(physics, rs)
    except (rl_control.PhysicsError, FloatingPointError):
        return True
    if int(warnings[_INSTABILITY_WARNINGS].sum()) > before:
        return True
    return not np.isfinite(task.force).all()
