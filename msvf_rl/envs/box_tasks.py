"""Box2D and Box3D insertion tasks (thesis 5.1.1, appendix A) as composer tasks.

Box2D: the box moves in the x-y plane on slide joints x, y and a hinge about z (the thesis'
q = (p_x, p_y, theta)); the slot opens towards +x. Box3D: slides x, y, z and a ball joint
for the orientation (three chained hinges would be an Euler chain with gimbal lock); the
hole opens towards +z. All joints sit on the box's attachment frame, so qpos is exactly the
``pose`` layout (2D: x, y, theta; 3D: x, y, z, qw, qx, qy, qz).

Workspace: every coordinate of the box centre is limited to [-1, 1] by the slide-joint
ranges (no wall geoms: no extra collision pairs). In 3D the floor (under the fixture) is the
lower bound outside the hole.

Control: ``msvf_rl.control.FreeBodyController`` on the box's joints (generalised forces
``J^T F`` with J = blockdiag(I, R): the ball joint's qvel and forces are in the box frame, the
actions in the world frame), gains Kp in force units normalised by the box's mass/inertia.
"""

from __future__ import annotations

import numpy as np

from msvf_rl.control import ActionLayout, FreeBodyController
from msvf_rl.envs import entities
from msvf_rl.envs.task_base import InsertionTask, euler_xyz_to_quat
from msvf_rl.geometry import wrap_angle

KP_POSITION = 100.0     # N/m       (thesis appendix A)
KP_ORIENTATION = 25.0   # N m / rad

BOX2D_DEFAULTS = dict(
    start_region={"x": (0.8, 0.99), "y": (-0.99, 0.99), "theta": (-np.pi / 2, np.pi / 2)},
    max_steps=300, limits=(0.2, 0.1),
    # 20 substeps: at the 1 m/s steady speed of the 0.2 limit a box moves 1 mm per substep,
    # the bound on the penetration of an undetected contact (measured peak 1.0 mm).
    physics_timestep=0.001,
    # ForceNormalisation maxima (fx, fy, tau_z): 2 x the steady push at the 2 Kp VIC limit
    # (2 * 100 * 0.2 = 40 N); impacts beyond it saturate.
    max_force=(80.0, 80.0, 10.0),
)
BOX3D_DEFAULTS = dict(
    start_region={"x": (-0.99, 0.99), "y": (-0.99, 0.99), "z": (0.8, 0.99),
                  "rx": (-np.pi / 2, np.pi / 2), "ry": (-np.pi / 2, np.pi / 2),
                  "rz": (-np.pi / 2, np.pi / 2)},
    max_steps=400, limits=(0.7, 0.7),
    # 40 substeps: impacts at up to 3.5 m/s (limit 0.7) need solref 1 ms to stay below 2 mm
    # (measured peak 1.5 mm; 30 substeps gave 2.2 mm).
    physics_timestep=0.0005,
    # (f, tau): about the steady push at the 2 Kp VIC limit (2 * 100 * 0.7 = 140 N).
    max_force=(150.0,) * 3 + (30.0,) * 3,
)


class BoxInsertion(InsertionTask):
    """Box insertion in 2D (``dim=2``) or 3D (``dim=3``).

    ``start_region`` entries override the defaults key by key (2D keys x, y, theta; 3D keys
    x, y, z and intrinsic Euler angles rx, ry, rz, converted to a quaternion).
    """

    def __init__(self, dim, *, clearance=0.005, start_region=None, max_steps=None,
                 vic=False, learn_rotation=True, limits=None,
                 kp=(KP_POSITION, KP_ORIENTATION),
                 physics_timestep=None, control_timestep=entities.CONTROL_TIMESTEP,
                 push=None):
        # The scene comes first: InsertionTask.__init__ sets the timesteps on root_entity.
        if dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {dim!r}")
        defaults = BOX2D_DEFAULTS if dim == 2 else BOX3D_DEFAULTS
        self.camera = "top" if dim == 2 else "side"  # entities.BoxArena's cameras
        region = dict(defaults["start_region"])
        for k, v in (start_region or {}).items():
            if k not in region:
                raise ValueError(f"unknown start_region key {k!r}; expected {sorted(region)}")
            lo, hi = v
            if not lo <= hi:
                raise ValueError(f"start_region[{k!r}] must be (low, high), got {v!r}")
            region[k] = (lo, hi)
        physics_timestep = physics_timestep or defaults["physics_timestep"]
        self.box = entities.BoxAgent()
        if dim == 2:
            self.fixture = entities.SlotFixture(clearance=clearance)
            self.arena = entities.InsertionArena(
                floor_height=-0.2, physics_timestep=physics_timestep)
        else:
            self.fixture = entities.HoleFixture(clearance=clearance)
            self.arena = entities.InsertionArena(
                floor_height=self.fixture.floor_height, physics_timestep=physics_timestep)
        self.arena.attach(self.fixture)
        frame = self.arena.attach(self.box)
        axes = [("x", [1, 0, 0]), ("y", [0, 1, 0]), ("z", [0, 0, 1])][:dim]
        self.joints = entities.add_slide_joints(frame, axes)
        if dim == 2:
            self.joints.append(frame.add("joint", type="hinge", name="theta", axis=[0, 0, 1]))
        else:
            self.joints.append(frame.add("joint", type="ball", name="rot"))
        self.dim = dim
        n_rot = 1 if dim == 2 else 3
        layout = ActionLayout("R2xSO2" if dim == 2 else "R3xSO3", limits or defaults["limits"],
                              vic=vic, learn_rotation=learn_rotation)
        super().__init__(
            controller=FreeBodyController(layout, kp_force=[kp[0]] * dim + [kp[1]] * n_rot),
            max_steps=defaults["max_steps"] if max_steps is None else max_steps,
            start_region=region, max_force=defaults["max_force"],
            control_timestep=control_timestep, physics_timestep=physics_timestep, push=push)

    @property
    def root_entity(self):
        return self.arena

    @property
    def object_geoms(self):
        return [self.box.geom]

    def _bind(self, physics):
        d = physics.data.ptr
        j = physics.bind(self.joints)
        qa, da = int(j.qposadr[0]), int(j.dofadr[0])
        nq = self.n_lin + (1 if self.dim == 2 else 4)
        self._qpos = d.qpos[qa:qa + nq]
        self._qvel = d.qvel[da:da + self.task_dim]
        self._qfrc = d.qfrc_applied[da:da + self.task_dim]
        self._object_body_id = int(physics.bind(self.box.body).element_id)
        self.controller.bind(physics.model.ptr, d, qa, da, self._object_body_id)

    def object_pose(self, physics):
        pose = self._qpos.copy()
        if self.dim == 2:
            pose[2] = wrap_angle(pose[2], validate=False)
        elif pose[3] < 0:  # one hemisphere (w >= 0), like the geometry package and Franka
            pose[3:] = -pose[3:]
        return pose

    def _sample_start(self, physics, random_state):
        r = self.start_region
        u = lambda k: random_state.uniform(*r[k])  # noqa: E731
        if self.dim == 2:
            self._qpos[:] = (u("x"), u("y"), u("theta"))
        else:
            self._qpos[:3] = (u("x"), u("y"), u("z"))
            self._qpos[3:] = euler_xyz_to_quat((u("rx"), u("ry"), u("rz")))
        self._qvel[:] = 0.0
        self._qfrc[:] = 0.0


def make_box2d(**kwargs) -> BoxInsertion:
    return BoxInsertion(2, **kwargs)


def make_box3d(**kwargs) -> BoxInsertion:
    return BoxInsertion(3, **kwargs)


# make_env reads the valid options from the class (msvf_rl.envs.registry.task_options).
make_box2d.task_class = BoxInsertion
make_box3d.task_class = BoxInsertion
