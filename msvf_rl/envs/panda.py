"""Franka Emika Panda as a composer entity (its controller: ``msvf_rl.control.OperationalSpaceController``).

The model is derived at first use from the installed ``example-robot-data`` package (nothing of
the robot is vendored): MuJoCo's URDF importer reads ``panda.urdf`` (collision STL meshes, the
URDF inertials and joint ranges) and PyMJCF edits the result:

- the DAE visuals are converted to OBJ with trimesh once and cached outside the repository
  (``$MSVF_RL_CACHE`` or ``~/.cache/msvf_rl``), one mesh per material colour so the rendering
  keeps Franka's white/grey look, decimated by vertex clustering (``_cluster_vertices``); if
  the conversion fails the collision meshes are drawn;
- one torque motor per arm joint, limited to Franka's 87 Nm (joints 1-4) / 12 Nm (joints 5-7);
- armature 0.1 and damping 1 on the arm joints (the values of the MuJoCo Menagerie Panda,
  standing in for the reflected rotor inertia and joint friction the URDF lacks): with the
  URDF's damping of 0.003 and no armature, random task commands whip the light wrist joints to
  85 rad/s (measured; 23 rad/s with these values);
- the fingers are fixed at a chosen opening (no finger joints, no mimic equality): the tasks
  hold their object rigidly, so finger actuation would only add stiff constraint dynamics;
- ``gravcomp=1`` on every robot body: the thesis removes gravity from the robot, and
  compensating it per body keeps that true whatever the world's gravity is;
- robot geoms have contype 2 / conaffinity 1: they collide with the task's fixtures (default
  contype 1) but not with each other, because the coarse convex hulls of neighbouring links
  overlap in ordinary postures.
"""

from __future__ import annotations

import functools
import importlib.metadata
import json
import os
import re
import shutil
import tempfile
import warnings
from pathlib import Path

import mujoco
import numpy as np
from dm_control import composer, mjcf

# Thesis appendix A: rest pose = initial pose of the Franka tasks.
Q_REST = np.array([-0.1692, 0.4817, 0.1881, -1.8218, -0.1215, 2.3025, 0.8042])
TORQUE_LIMITS = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
ARMATURE = 0.1
JOINT_DAMPING = 1.0
# Hand frame -> centre of the fingertip pads (the URDF's panda_hand_tcp) and -> finger bodies.
TCP_OFFSET = 0.1034
FINGER_MOUNT_Z = 0.0584
MAX_FINGER_TRAVEL = 0.04
ROBOT_CONTYPE = 2
ROBOT_CONAFFINITY = 1

_DESCRIPTION = "cmeel.prefix/share/example-robot-data/robots/panda_description"
_LINKS = ("link0", "link1", "link2", "link3", "link4", "link5", "link6", "link7", "hand")
_VISUAL_CACHE_VERSION = "panda_visual_v2"
_VISUAL_CELL = 0.004


def description_dir() -> Path:
    """``panda_description`` of the installed example-robot-data distribution."""
    dist = importlib.metadata.distribution("example-robot-data")
    path = Path(dist.locate_file(_DESCRIPTION))
    if not (path / "urdf" / "panda.urdf").is_file():
        raise FileNotFoundError(f"example-robot-data is installed, but {path} has no urdf")
    return path


def cache_dir() -> Path:
    return Path(os.environ.get("MSVF_RL_CACHE", Path.home() / ".cache" / "msvf_rl"))


def _cluster_vertices(vertices: np.ndarray, faces: np.ndarray, cell: float):
    """Vertex-clustering decimation: merge all vertices in a ``cell``-sized grid cube into their
    mean and drop the faces that collapse. The DAE visuals have 134k faces, which made each
    scene compile take 0.45 s (one compile per batched env); at 4 mm cells the arm keeps its
    shape with about a third of the faces."""
    _, inv = np.unique(np.floor(vertices / cell).astype(np.int64), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    count = np.bincount(inv)
    merged = np.stack(
        [np.bincount(inv, weights=vertices[:, k]) for k in range(3)], axis=1
    ) / count[:, None]
    f = inv[faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    return merged, f[keep]


def _convert_visuals(src: Path, dst: Path) -> None:
    """DAE -> one OBJ per (link, material colour) and ``manifest.json`` with their rgba."""
    import trimesh  # only needed once per machine

    manifest = {}
    for link in _LINKS + ("finger",):
        scene = trimesh.load(src / f"{link}.dae", force="scene")
        by_colour: dict[tuple, list] = {}
        for mesh in scene.dump(concatenate=False):
            material = getattr(mesh.visual, "material", None)
            rgba = getattr(material, "baseColorFactor", None)
            if rgba is None:
                rgba = getattr(material, "diffuse", None)
            rgba = tuple(int(c) for c in (rgba if rgba is not None else (230, 230, 230, 255)))
            by_colour.setdefault(rgba, []).append(mesh)
        parts = []
        for k, (rgba, meshes) in enumerate(sorted(by_colour.items())):
            merged = trimesh.util.concatenate(
                [trimesh.Trimesh(m.vertices, m.faces, process=False) for m in meshes]
            )
            vertices, faces = _cluster_vertices(merged.vertices, merged.faces, _VISUAL_CELL)
            if len(vertices) >= 20:  # tiny parts (screws, labels) would vanish: keep them
                merged = trimesh.Trimesh(vertices, faces, process=False)
            fname = f"{link}_{k}.obj"
            merged.export(dst / fname)
            parts.append({"file": fname, "rgba": [c / 255.0 for c in rgba]})
        manifest[link] = parts
    (dst / "manifest.json").write_text(json.dumps(manifest, indent=1))


def visual_parts() -> tuple[Path, dict] | None:
    """Cached converted visuals ``(directory, {link: [{file, rgba}]})``, converting on first use.

    Several processes (ParallelEnv workers) may convert at once: each writes a private temporary
    folder and renames it into place, the first rename wins. Returns None (and warns) if the
    conversion fails, so the caller can draw the collision meshes instead.
    """
    final = cache_dir() / _VISUAL_CACHE_VERSION
    if not (final / "manifest.json").is_file():
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=final.parent, prefix=".panda_visual_"))
        try:
            _convert_visuals(description_dir() / "meshes" / "visual", tmp)
            try:
                os.rename(tmp, final)
            except OSError:
                pass  # another process won the race; its result is equivalent
        except Exception as err:  # noqa: BLE001 -- any failure means "no nice visuals"
            warnings.warn(f"Panda DAE visual conversion failed ({err!r}); drawing collision meshes")
            return None
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return final, json.loads((final / "manifest.json").read_text())


@functools.lru_cache(maxsize=1)
def _urdf_to_mjcf_xml() -> str:
    """The URDF through MuJoCo's importer. Visual tags are dropped first because MuJoCo cannot
    decode DAE; ``fusestatic=false`` keeps link0/hand as bodies we can attach to.

    Converted once per process: the result is a string (immutable), and each ``Panda`` parses
    its own mutable MJCF model from it."""
    root = description_dir()
    urdf = (root / "urdf" / "panda.urdf").read_text()
    urdf = re.sub(r"<visual>.*?</visual>", "", urdf, flags=re.S)
    urdf = urdf.replace("package://example-robot-data/robots/panda_description/meshes/", "")
    urdf = re.sub(
        r"<robot([^>]*)>",
        f'<robot name="panda"><mujoco><compiler meshdir="{root / "meshes"}" '
        'fusestatic="false" strippath="false"/></mujoco>',
        urdf,
        count=1,
    )
    return mujoco.MjSpec.from_string(urdf).to_xml()


class Panda(composer.Entity):
    """The Panda arm with fixed fingers. ``finger_gap`` is the distance between the finger pads
    (0 = closed); objects are attached by the task as child bodies of ``self.hand``."""

    def _build(self, name: str = "panda", finger_gap: float = 0.0, visual: bool = True):
        if not 0.0 <= finger_gap <= 2 * MAX_FINGER_TRAVEL:
            raise ValueError(
                f"finger_gap must be in [0, {2 * MAX_FINGER_TRAVEL}], got {finger_gap!r}")
        model = mjcf.from_xml_string(_urdf_to_mjcf_xml())
        model.model = name
        for body in model.find_all("body"):
            body.name = body.name.removeprefix("panda_")
            body.gravcomp = 1.0
        # The TCP body is massless and jointless; a site carries the same frame more cheaply.
        model.find("body", "hand_tcp").remove()
        model.find("body", "hand").add("site", name="tcp", pos=[0, 0, TCP_OFFSET], size=[0.005])
        for eq in list(model.equality.all_children()):
            eq.remove()
        for side, sign in (("leftfinger", 1.0), ("rightfinger", -1.0)):
            finger = model.find("body", side)
            for joint in finger.find_all("joint", immediate_children_only=True):
                joint.remove()
            # Finger pads' inner faces sit on the finger frame's y = 0 plane (URDF geometry).
            finger.pos = [0.0, sign * finger_gap / 2.0, FINGER_MOUNT_Z]
        self._joints = []
        self._actuators = []
        for i, limit in enumerate(TORQUE_LIMITS, start=1):
            joint = model.find("joint", f"panda_joint{i}")
            joint.name = f"joint{i}"
            joint.armature = ARMATURE
            joint.damping = JOINT_DAMPING
            joint.actuatorfrcrange = None
            self._joints.append(joint)
            self._actuators.append(
                model.actuator.add(
                    "motor", name=f"motor{i}", joint=joint, ctrlrange=[-limit, limit],
                    ctrllimited="true",
                )
            )
        for geom in model.find_all("geom"):
            geom.contype = ROBOT_CONTYPE
            geom.conaffinity = ROBOT_CONAFFINITY
            geom.group = 3
        self._add_visuals(model, visual)
        self._model = model

    @staticmethod
    def _add_visuals(model: mjcf.RootElement, visual: bool) -> None:
        parts = visual_parts() if visual else None
        if parts is None:
            for geom in model.find_all("geom"):
                geom.group = 0  # the collision meshes double as visuals
                geom.rgba = [0.9, 0.9, 0.92, 1.0]
            return
        folder, manifest = parts
        bodies = {link: link for link in _LINKS}
        bodies.update(leftfinger="finger", rightfinger="finger")
        for body_name, link in bodies.items():
            body = model.find("body", body_name)
            for k, part in enumerate(manifest[link]):
                mesh_name = f"vis_{link}_{k}"
                if model.find("mesh", mesh_name) is None:
                    model.asset.add("mesh", name=mesh_name, file=str(folder / part["file"]))
                # The URDF turns the right finger's visual by pi about z.
                quat = [0, 0, 0, 1] if body_name == "rightfinger" else [1, 0, 0, 0]
                body.add(
                    "geom", name=f"vis_{body_name}_{k}", type="mesh", mesh=mesh_name,
                    quat=quat, rgba=part["rgba"], contype=0, conaffinity=0, group=2,
                    density=0,
                )

    @property
    def mjcf_model(self) -> mjcf.RootElement:
        return self._model

    @property
    def joints(self) -> list:
        return self._joints

    @property
    def actuators(self) -> list:
        return self._actuators

    @property
    def hand(self):
        return self._model.find("body", "hand")

    @property
    def tcp_site(self):
        return self._model.find("site", "tcp")
