"""Composer entities of the box insertion tasks: the arena, the box agent and the fixtures.

Everything collides through box geoms (MuJoCo collides meshes as convex hulls, which would
close the slot). All geoms share one contact parameter set (``CONTACT``) so MuJoCo's
parameter mixing between two geoms gives the same values for every pair.

Contact and solver settings (chosen by measurement, see tests/test_box_physics.py):

- the physics timestep is per task (Box2D 1 ms = 20 substeps, Box3D 0.5 ms = 40 substeps
  per 0.02 s control step): peak penetration is bounded by the distance travelled in one
  substep (contacts are detected at the start of a substep) and by the contact's time
  constant (~0.37 v tau for a critically damped contact);
- ``solref`` (2 x timestep, 1): the stiffest time constant MuJoCo integrates stably
  (STACK_NOTES: the default 0.02 gives ~24 mm penetration at 4 m/s impacts), set for all
  contact pairs through MuJoCo's contact override (option o_solref/o_solimp/o_friction);
- ``solimp`` (0.99, 0.999, 0.001): high impedance so the contact stays stiff while the
  controller keeps pushing;
- elliptic friction cones, ``impratio`` 10 (stiff tangential friction: less creep along the
  slot walls), no noslip iterations (they cost 10-35 % of step rate and are not needed with
  elliptic cones and high impratio here);
- friction 0.4 on box, fixture and floor (thesis 5.1.1), condim 3 (no torsional friction).
"""

from __future__ import annotations

import numpy as np
from dm_control import composer, mjcf

BOX_SIZE = 0.25
BOX_MASS = 1.0
FRICTION = 0.4
PHYSICS_TIMESTEP = 0.001  # default; each task picks its own (box_tasks.py)
CONTROL_TIMESTEP = 0.02
WORKSPACE = 1.0  # bound on every coordinate of the box centre (joint ranges)

CONTACT = dict(friction=[FRICTION, 0.005, 0.0001], condim=3)
SOLIMP = [0.99, 0.999, 0.001, 0.5, 2.0]


class InsertionArena(composer.Arena):
    """Zero-gravity arena with the physics options shared by the insertion tasks.

    ``floor_height``: z of the floor plane (in 2D it sits below the box and never touches it;
    it is only there so the scene renders like the thesis figure). Joint limits (the
    workspace bounds) keep MuJoCo's default, softer solreflimit: a gentle boundary.
    """

    def _build(self, name="insertion_arena", floor_height=-0.2,
               physics_timestep=PHYSICS_TIMESTEP):
        super()._build(name=name)
        opt = self._mjcf_root.option
        opt.gravity = [0.0, 0.0, 0.0]
        opt.timestep = physics_timestep
        # One contact parameter set for every pair, tied to the timestep (solref time
        # constant 2 x timestep, the stiffest that integrates stably).
        opt.flag.override = "enable"
        opt.o_solref = [2 * physics_timestep, 1.0]
        opt.o_solimp = SOLIMP
        opt.o_friction = [FRICTION, FRICTION, 0.005, 0.0001, 0.0001]
        opt.o_margin = 0.0
        opt.cone = "elliptic"
        opt.impratio = 10
        opt.noslip_iterations = 0
        self._mjcf_root.size.nconmax = 200
        self._mjcf_root.size.njmax = 1000
        self._mjcf_root.asset.add(
            "texture", name="grid", type="2d", builtin="checker", width=256, height=256,
            rgb1=[0.85, 0.85, 0.85], rgb2=[0.75, 0.75, 0.75])
        self._mjcf_root.asset.add("material", name="grid", texture="grid",
                                  texrepeat=[4, 4], reflectance=0.0)
        self._floor = self._mjcf_root.worldbody.add(
            "geom", name="floor", type="plane", size=[1.5, 1.5, 0.1],
            pos=[0.0, 0.0, floor_height], material="grid", **CONTACT)
        self._mjcf_root.worldbody.add("light", pos=[0, 0, 3], dir=[0, 0, -1])
        self._mjcf_root.worldbody.add("camera", name="top", pos=[0, 0, 3.2],
                                      xyaxes=[1, 0, 0, 0, 1, 0])
        self._mjcf_root.worldbody.add("camera", name="side", pos=[2.4, -2.4, 2.0],
                                      xyaxes=[0.707, 0.707, 0, -0.35, 0.35, 0.87])


class BoxAgent(composer.Entity):
    """The insertion object: a cube of ``size`` m and ``mass`` kg.

    MuJoCo derives the inertia from the geom (solid cube: I = m s^2 / 6 about every axis).
    The joints are not part of the entity: the task adds them to the attachment frame.
    """

    def _build(self, name="box", size=BOX_SIZE, mass=BOX_MASS):
        self._size = float(size)
        self._mjcf_root = mjcf.RootElement(model=name)
        self._body = self._mjcf_root.worldbody.add("body", name="body")
        self._geom = self._body.add("geom", name="geom", type="box",
                                    size=[size / 2] * 3, mass=mass,
                                    rgba=[0.8, 0.15, 0.15, 1.0], **CONTACT)

    @property
    def mjcf_model(self):
        return self._mjcf_root

    @property
    def body(self):
        return self._body

    @property
    def geom(self):
        return self._geom

    @property
    def size(self):
        return self._size


def add_slide_joints(frame, axes):
    """Slide joints on ``frame`` along the given world axes, limited to the workspace."""
    return [frame.add("joint", type="slide", name=n, axis=ax, limited=True,
                      range=[-WORKSPACE, WORKSPACE])
            for n, ax in axes]


def box_geom(parent, name, lo, hi, rgba, **kw):
    """A box geom spanning the corners ``lo`` and ``hi`` (frame of ``parent``), fixture contact."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return parent.add("geom", name=name, type="box", pos=(lo + hi) / 2, size=(hi - lo) / 2,
                      rgba=rgba, **CONTACT, **kw)


class StaticGeoms(composer.Entity):
    """Base of the static scenery (fixtures, boards): an MJCF root and the geoms that make
    contact with the inserted object; subclasses fill ``self._geoms`` in ``_build``."""

    @property
    def mjcf_model(self):
        return self._mjcf_root

    @property
    def geoms(self):
        return self._geoms


class _Fixture(StaticGeoms):
    """A static block with a pocket of width ``box_size + clearance``; welded to the world."""

    def _build(self, name, box_size=BOX_SIZE, clearance=0.005, extent=0.5, thickness=0.1):
        if not clearance > 0:
            raise ValueError(f"clearance must be > 0, got {clearance!r}")
        self._mjcf_root = mjcf.RootElement(model=name)
        self._h = box_size / 2
        self._w = (box_size + clearance) / 2  # half width of the opening
        self._extent = extent
        self._t = thickness
        self._geoms = []
        self._add_blocks()

    def _block(self, name, lo, hi):
        self._geoms.append(box_geom(self._mjcf_root.worldbody, name, lo, hi, [0.3, 0.45, 0.75, 1.0]))


class SlotFixture(_Fixture):
    """2D slot opening towards +x: the box centred at the origin sits fully inside.

    Two side blocks (y beyond +-(s + c)/2, x in [-s/2, s/2]) and a back block
    (x in [-s/2 - t, -s/2]) span y in [-extent, extent]. Their common front face x = s/2 is
    the rim: a box that approaches off-centre (|y| > c/2 at the opening) lands on it.
    """

    def _build(self, name="slot", **kw):
        super()._build(name, **kw)

    def _add_blocks(self):
        h, w, e, t = self._h, self._w, self._extent, self._t
        zh = h + 0.05
        self._block("side_pos", [-h, w, -zh], [h, e, zh])
        self._block("side_neg", [-h, -e, -zh], [h, -w, zh])
        self._block("back", [-h - t, -e, -zh], [-h, e, zh])


class HoleFixture(_Fixture):
    """3D hole opening towards +z, bottom at z = -s/2, top face (the rim) at z = +s/2.

    Four wall blocks around an opening of (s + c) x (s + c) and a bottom plate; the top face
    spans [-extent, extent]^2 so straight-line approaches from the start region land on it.
    """

    def _build(self, name="hole", **kw):
        super()._build(name, **kw)

    def _add_blocks(self):
        h, w, e, t = self._h, self._w, self._extent, self._t
        self._block("bottom", [-e, -e, -h - t], [e, e, -h])
        self._block("wall_xpos", [w, -e, -h], [e, e, h])
        self._block("wall_xneg", [-e, -e, -h], [-w, e, h])
        self._block("wall_ypos", [-w, w, -h], [w, e, h])
        self._block("wall_yneg", [-w, -e, -h], [w, -w, h])

    @property
    def floor_height(self):
        return -self._h - self._t
