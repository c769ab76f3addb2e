"""Franka Panda insertion tasks (thesis 5.1.1 Box3D-Franka and 5.2.6 Ubongo3D).

The Panda (``msvf_rl.envs.panda``) stands on a box stand at (-0.65, 0, base_z) and holds the
object rigidly: the object is a child body of the hand, so it cannot slip. The controlled
frame is the object frame, defined so that "fully inserted" is the identity pose at the world
origin (docs/ARCHITECTURE.md): the policy commands a world-frame twist-like error (v, omega)
of the object, and ``msvf_rl.control.OperationalSpaceController`` turns it into
``F = Lambda (kp a - kd xdot)`` with Lambda, J and the null-space projector of the object's
Jacobian. Kp 150 per task dimension on accelerations, Kd = 2 sqrt(Kp), null-space Kp 10 /
Kd 2 sqrt(10) towards ``Q_REST`` (thesis appendix A). Lambda, J and N are evaluated once per
control step, the velocity and the null-space error every substep. By default the motors clip
each joint's torque and the joint damping (1 Nm s/rad, ``panda.py``) is left uncompensated,
as in robosuite's and IsaacGym's OSC; ``full_osc=True`` (``env.full_osc=true``) also cancels
Coriolis forces, the damping and the task-space ``Jdot qdot`` term and scales the torques
uniformly into the limits, so fast commands keep their direction (see the controller).

In the rest pose the hand points down (hand z = world -z, hand x ~ world x, 3.4 deg yaw), so
the object frame is the hand frame turned by pi about x; its origin is ``object_offset`` along
the hand axis. The base heights put the object centre at (0, 0, 0.4) in the rest pose.

franka_box: peg of 0.15 m x (0.05 - clearance)^2 between the closed fingers, its centre
0.15 m below the hand frame (its top just clears the hand). A 0.2 x 0.2 x 0.05 m block with a
0.05 x 0.05 m through hole stands on the table (the floor plane at z = -0.075): the peg is
inserted, centre at the origin, when it touches the table through the hole.

franka_ubongo (one cube c = 0.038 m deep in y; x/z in cubes, piece frame at the bounding-box
centre of the red piece, layer 0 at z in [-c, 0], layer 1 at z in [0, c])::

    layer 1 (z > 0):   .  G  R  R  R  B  B        columns x = -3c ... 3c
    layer 0 (z < 0):   G  G  G  R  B  B  B

green: 3-cube bar with one cube on its middle; blue: 3-cube bar with a 2-cube bar on its outer
end; red (held): a T -- a 3-cube top bar on a 1-cube stem -- that fills the gap exactly. The
clearance is the offset of blue relative to green along x (green at -clearance/2, blue at
+clearance/2, so the gap stays centred on the origin): the stem slot is c + clearance wide
and the top-bar slot 3c + clearance. The fingers close on the red top bar's middle cube
(finger gap = c), whose centre is the hand's TCP. The table is the floor plane at z = -c.
"""

from __future__ import annotations

import numpy as np
from dm_control import mjcf

from msvf_rl.control import ActionLayout, OperationalSpaceController
from msvf_rl.envs.entities import CONTACT, CONTROL_TIMESTEP, InsertionArena, StaticGeoms, box_geom
from msvf_rl.envs.panda import (
    JOINT_DAMPING,
    Q_REST,
    ROBOT_CONAFFINITY,
    ROBOT_CONTYPE,
    TCP_OFFSET,
    TORQUE_LIMITS,
    Panda,
)
from msvf_rl.envs.task_base import InsertionTask

BASE_XY = (-0.65, 0.0)
REST_HEIGHT = 0.4
KP = 150.0
KP_NULL = 10.0
MAX_STEPS = 400
LIMITS = (0.7, 0.7)
JOINT_NOISE = 0.05
# 10 substeps per 20 ms control step. Measured: peak penetration 3.3 mm when the held object
# hits the fixture at the 3.3 m/s the arm reaches under the 0.7 command limit, < 0.01 mm when
# pressing quasi-statically (the contact time constant is 2 x timestep, entities.py).
PHYSICS_TIMESTEP = 0.002
# ForceNormalisation maxima (f, tau): the steady push the torque limits allow is ~340 N
# (measured); torques about the object centre are ~0.1 m x force.
MAX_FORCE = (300.0,) * 3 + (30.0,) * 3
DENSITY = 1250.0  # PLA, a 3D-printed part (the thesis' friction 0.4 is for printed parts)

PEG_LENGTH = 0.15
HOLE_WIDTH = 0.05
BLOCK_SIZE = 0.2
BLOCK_HEIGHT = 0.05
# Peg centre below the hand frame: its top (0.075 above) clears the hand body (to z 0.066).
PEG_OFFSET = 0.15

CUBE = 0.038
UBONGO_OFFSET = TCP_OFFSET + CUBE / 2  # red top bar's middle cube centred on the TCP

# Hand frame origin (relative to the base) and hand z axis at Q_REST: forward kinematics of
# the URDF, used to size the stand; tests/test_franka.py::test_rest_pose_* checks the result.
_HAND_REST = np.array([0.6486, 0.0010, 0.2770])
_HAND_Z_REST = np.array([0.0100, 0.0040, -1.0])
# Object frame = hand frame turned by pi about the hand x axis: object z = -hand z = up.
_OBJECT_QUAT_IN_HAND = (0.0, 1.0, 0.0, 0.0)

HELD_COLOUR = (0.85, 0.15, 0.15, 1.0)
FIXTURE_COLOUR = (0.3, 0.45, 0.75, 1.0)
GREEN = (0.2, 0.65, 0.3, 1.0)
BLUE = (0.2, 0.35, 0.85, 1.0)


def base_height(object_offset: float) -> float:
    """Stand height that puts an object ``object_offset`` along the hand axis at z = 0.4."""
    return REST_HEIGHT - (_HAND_REST[2] + object_offset * _HAND_Z_REST[2])


def _look_at(pos, target):
    """Fixed-camera attributes looking from ``pos`` at ``target`` with world z up."""
    pos, target = np.asarray(pos, float), np.asarray(target, float)
    forward = (target - pos) / np.linalg.norm(target - pos)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    return dict(pos=pos, xyaxes=np.concatenate([right, np.cross(right, forward)]))


class HoleBlock(StaticGeoms):
    """0.2 x 0.2 x 0.05 m block with a 0.05 x 0.05 m through hole, top at z = -0.025, from four
    box geoms (MuJoCo collides meshes as convex hulls, which would close the hole)."""

    def _build(self, name="hole_block"):
        self._mjcf_root = mjcf.RootElement(model=name)
        body = self._mjcf_root.worldbody
        e, w = BLOCK_SIZE / 2, HOLE_WIDTH / 2
        z0, z1 = -PEG_LENGTH / 2, -PEG_LENGTH / 2 + BLOCK_HEIGHT
        self._geoms = [
            box_geom(body, "wall_xpos", [w, -e, z0], [e, e, z1], FIXTURE_COLOUR),
            box_geom(body, "wall_xneg", [-e, -e, z0], [-w, e, z1], FIXTURE_COLOUR),
            box_geom(body, "wall_ypos", [-w, w, z0], [w, e, z1], FIXTURE_COLOUR),
            box_geom(body, "wall_yneg", [-w, -e, z0], [w, -w, z1], FIXTURE_COLOUR),
        ]


# Ubongo cells (column, layer) in cubes; see the module docstring.
GREEN_CELLS = ((-3, 0), (-2, 0), (-1, 0), (-2, 1))
BLUE_CELLS = ((1, 0), (2, 0), (3, 0), (2, 1), (3, 1))
RED_CELLS = ((0, 0), (-1, 1), (0, 1), (1, 1))


def _add_cells(parent, prefix, cells, rgba, dx=0.0, **kw):
    """One box geom per horizontal run of cells in a layer (fewer contacts than per cube)."""
    geoms = []
    for layer in sorted({j for _, j in cells}):
        cols = sorted(i for i, j in cells if j == layer)
        runs, start = [], cols[0]
        for a, b in zip(cols, cols[1:] + [None]):
            if b != a + 1:
                runs.append((start, a))
                start = b
        for i0, i1 in runs:
            lo = [(i0 - 0.5) * CUBE + dx, -CUBE / 2, (layer - 1) * CUBE]
            hi = [(i1 + 0.5) * CUBE + dx, CUBE / 2, layer * CUBE]
            geoms.append(box_geom(parent, f"{prefix}_{layer}_{i0}", lo, hi, rgba, **kw))
    return geoms


class UbongoBoard(StaticGeoms):
    """The green and blue Ubongo pieces, fixed on the table (the floor plane at z = -c)."""

    def _build(self, name="ubongo", clearance=0.005):
        if not clearance > 0:
            raise ValueError(f"clearance must be > 0, got {clearance!r}")
        self._mjcf_root = mjcf.RootElement(model=name)
        body = self._mjcf_root.worldbody
        self._geoms = (_add_cells(body, "green", GREEN_CELLS, GREEN, dx=-clearance / 2)
                       + _add_cells(body, "blue", BLUE_CELLS, BLUE, dx=clearance / 2))


def _held_body(panda: Panda, offset: float):
    body = panda.hand.add("body", name="object", pos=[0, 0, offset],
                          quat=_OBJECT_QUAT_IN_HAND, gravcomp=1.0)
    body.add("site", name="object", size=[0.004], rgba=[1, 1, 0, 1])
    return body


def _held_contact():
    return dict(contype=ROBOT_CONTYPE, conaffinity=ROBOT_CONAFFINITY, density=DENSITY)


def panda_controller(layout: ActionLayout | None = None, *, full_osc: bool = False) -> OperationalSpaceController:
    """The (unbound) OSC of the Franka tasks: Kp 150, null-space Kp 10 towards ``Q_REST``, the
    Panda's torque limits and joint damping; ``layout`` defaults to the command limits
    ``LIMITS`` without VIC."""
    return OperationalSpaceController(
        layout or ActionLayout("R3xSO3", LIMITS), kp=KP,
        q_rest=Q_REST, torque_limits=TORQUE_LIMITS, joint_damping=JOINT_DAMPING, kp_null=KP_NULL,
        full_dynamics=full_osc)


class FrankaInsertionTask(InsertionTask):
    """Panda + held object + fixture; ``scene`` is "box" or "ubongo".

    Start: ``Q_REST`` plus uniform joint noise in ``start_region["joint_noise"]`` (default
    +-0.05 rad per joint, thesis 5.1.1), zero velocity. ``push`` (task_base): applied in
    joint space as the minimum-norm joint velocity change that changes the object twist by dv.
    """

    camera = "franka"  # added to the worldbody in __init__ (and "close", the scenes' close-up)

    def __init__(self, scene: str = "box", *, clearance: float = 0.005, vic: bool = False,
                 learn_rotation: bool = True, start_region=None, max_steps=None,
                 visual: bool = True, max_force=MAX_FORCE,
                 physics_timestep: float = PHYSICS_TIMESTEP, push=None, full_osc: bool = False):
        if scene not in ("box", "ubongo"):
            raise ValueError(f"scene must be 'box' or 'ubongo', got {scene!r}")
        if not 0 < clearance < HOLE_WIDTH:
            raise ValueError(f"clearance must be in (0, {HOLE_WIDTH}), got {clearance!r}")
        self.scene = scene
        self.clearance = float(clearance)
        if scene == "box":
            width = HOLE_WIDTH - clearance
            offset, floor = PEG_OFFSET, -PEG_LENGTH / 2
        else:
            width = CUBE
            offset, floor = UBONGO_OFFSET, -CUBE
        self._arena = InsertionArena(floor_height=floor, physics_timestep=physics_timestep)
        self._arena.mjcf_model.model = f"franka_{scene}"
        self._panda = Panda(finger_gap=width, visual=visual)
        held = _held_body(self._panda, offset)
        if scene == "box":
            self._object_geoms = [held.add(
                "geom", name="peg", type="box", size=[width / 2, width / 2, PEG_LENGTH / 2],
                rgba=HELD_COLOUR, **CONTACT, **_held_contact())]
            self._fixture = HoleBlock()
        else:
            self._object_geoms = _add_cells(held, "red", RED_CELLS, HELD_COLOUR,
                                            **_held_contact())
            self._fixture = UbongoBoard(clearance=clearance)
        self._arena.attach(self._fixture)
        self.base_pos = np.array([*BASE_XY, base_height(offset)])
        self._arena.attach(self._panda).pos = self.base_pos
        self._arena.mjcf_model.worldbody.add(
            "geom", name="stand", type="box", pos=[*BASE_XY, (self.base_pos[2] + floor) / 2],
            size=[0.12, 0.12, (self.base_pos[2] - floor) / 2], rgba=[0.35, 0.35, 0.38, 1],
            **CONTACT)
        self._arena.mjcf_model.worldbody.add(
            "camera", name="franka", **_look_at([0.9, -1.45, 1.0], [-0.3, 0.0, 0.35]))
        self._arena.mjcf_model.worldbody.add(
            "camera", name="close", **_look_at([0.35, -0.45, 0.25], [0.0, 0.0, 0.06]))
        region = {"joint_noise": (-JOINT_NOISE, JOINT_NOISE)}
        for key, (lo, hi) in (start_region or {}).items():
            if key not in region or not lo <= hi:
                raise ValueError(f"start_region: expected {{'joint_noise': (low, high)}}, "
                                 f"got {key!r}: {(lo, hi)!r}")
            region[key] = (lo, hi)
        super().__init__(
            controller=panda_controller(ActionLayout("R3xSO3", LIMITS, vic=vic, learn_rotation=learn_rotation),
                                        full_osc=full_osc),
            max_steps=MAX_STEPS if max_steps is None else max_steps,
            start_region=region, max_force=max_force,
            control_timestep=CONTROL_TIMESTEP, physics_timestep=physics_timestep, push=push)

    @property
    def root_entity(self):
        return self._arena

    @property
    def panda(self) -> Panda:
        return self._panda

    @property
    def object_geoms(self):
        return self._object_geoms

    @property
    def fixture(self):
        return self._fixture

    def _bind(self, physics):
        m = physics.model.ptr
        joints = physics.bind(self._panda.joints)
        self._qpos_ids = np.array(joints.qposadr)
        self._dof_ids = np.array(joints.dofadr)
        self._act_ids = np.array(physics.bind(self._panda.actuators).element_id)
        site = self._panda.mjcf_model.find("site", "object")
        self._site_id = int(physics.bind(site).element_id)
        self._object_body_id = int(m.site_bodyid[self._site_id])
        self.controller.bind(m, physics.data.ptr, self._site_id, self._dof_ids, self._qpos_ids,
                             self._act_ids)

    def object_pose(self, physics) -> np.ndarray:
        d = physics.data.ptr
        pose = np.concatenate([d.site_xpos[self._site_id], d.xquat[self._object_body_id]])
        if pose[3] < 0:  # same hemisphere as the geometry package's quaternions (w >= 0)
            pose[3:] = -pose[3:]
        return pose

    def _sample_start(self, physics, random_state) -> None:
        lo, hi = self.start_region["joint_noise"]
        d = physics.data.ptr
        d.qpos[self._qpos_ids] = Q_REST + random_state.uniform(lo, hi, size=len(Q_REST))
        d.qvel[:] = 0.0
        d.ctrl[:] = 0.0


def franka_box(**kwargs) -> FrankaInsertionTask:
    return FrankaInsertionTask("box", **kwargs)


def franka_ubongo(**kwargs) -> FrankaInsertionTask:
    return FrankaInsertionTask("ubongo", **kwargs)


# make_env reads the valid options from the class (msvf_rl.envs.registry.task_options).
franka_box.task_class = FrankaInsertionTask
franka_ubongo.task_class = FrankaInsertionTask
