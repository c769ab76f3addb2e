"""MCAP recordings of insertion episodes for Foxglove.

Geometry uses Foxglove's protobuf schemas so the 3D panel shows the scene without set-up;
numeric signals (actions, gains, forces) are JSON messages with a JSON schema, which is what
Foxglove's Plot and Raw Messages panels read directly (``/policy/action.command[0]``), with
named fields instead of KeyValuePair strings that would have to be parsed back into numbers.

Topics (log time = simulation time in ns, monotonic over the whole file: episode k starts one
control step after episode k-1 ended; actions, parts and gains carry the time of the state the
action was computed from, ``/episode`` the time of the state it led to):

==========================  ==========================  ============================================
topic                       schema                      content
==========================  ==========================  ============================================
``/tf``                     foxglove.FrameTransforms    world -> ``object`` (the task's object frame)
                                                        and, for Franka tasks, world -> every robot
                                                        link (frame id = MuJoCo body name), per step
``/scene/fixture``          foxglove.SceneUpdate        one CubePrimitive per static box geom, once
                                                        at the start (lifetime 0 = forever)
``/scene/object``           foxglove.SceneUpdate        the object's box geoms, per step
``/robot/joint_states``     foxglove.JointStates        Franka arm joints: position, velocity,
                                                        effort = motor torque (after its limits)
``/policy/action``          msvf_rl.Action (JSON)       action sent to the env, split into
                                                        ``command`` and ``gains``; ``loc``, ``scale``
``/policy/parts``           msvf_rl.PolicyParts (JSON)  ``nominal``, ``residual`` (action-sized,
                                                        loc = nominal + residual), ``gains_tanh``
                                                        (gain part of the mean, in [-1, 1])
``/controller/gains``       msvf_rl.Gains (JSON)        ``kp``, ``kd`` the controller used this step
                                                        (mass-normalised: F = Lambda (kp a - kd xdot))
``/object/state``           msvf_rl.ObjectState (JSON)  ``pose``, ``x_hat``, ``force`` (raw wrench),
                                                        ``force_normalised``
``/episode``                msvf_rl.EpisodeStep (JSON)  ``episode``, ``step``, ``reward``,
                                                        ``success``, ``done``
==========================  ==========================  ============================================

``python -m msvf_rl.record`` also writes one metadata record, ``msvf_rl.run`` (``task``,
``learn_rotation``, ``vic``, ``run``, ``epoch``), which the demonstration loader reads.

The file is always finalised (summary and footer written): ``McapRecorder.close`` runs from
``finally``, and ``deferred_interrupt`` turns SIGINT/SIGTERM into a flag that the recording
loop polls between steps, so it stops at a message boundary instead of dying mid-chunk.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, Callable

import mujoco
import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.JointState_pb2 import JointState
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.decoder import DecoderFactory
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

WORLD = "world"
OBJECT = "object"

TOPIC_TF = "/tf"
TOPIC_FIXTURE = "/scene/fixture"
TOPIC_OBJECT = "/scene/object"
TOPIC_JOINTS = "/robot/joint_states"
TOPIC_ACTION = "/policy/action"
TOPIC_PARTS = "/policy/parts"
TOPIC_GAINS = "/controller/gains"
TOPIC_STATE = "/object/state"
TOPIC_EPISODE = "/episode"
# Metadata record naming what was recorded ("task", "learn_rotation", "vic", "run", "epoch"), so
# that ``python -m msvf_rl.pretrain demos=<file>.mcap`` needs no env=<task> for our own files.
RUN_METADATA = "msvf_rl.run"

_ARRAY = {"type": "array", "items": {"type": "number"}}


def _object_schema(title: str, arrays: Sequence[str] = (), **scalars: str) -> dict:
    props = {k: _ARRAY for k in arrays} | {k: {"type": t} for k, t in scalars.items()}
    return {"title": title, "type": "object", "properties": props}


# JSON schema of every numeric topic: schema name -> (topic, schema).
JSON_SCHEMAS: dict[str, tuple[str, dict]] = {
    "msvf_rl.Action": (TOPIC_ACTION, _object_schema(
        "msvf_rl.Action", ("action", "command", "gains", "loc", "scale"))),
    "msvf_rl.PolicyParts": (TOPIC_PARTS, _object_schema(
        "msvf_rl.PolicyParts", ("nominal", "residual", "gains_tanh"))),
    "msvf_rl.Gains": (TOPIC_GAINS, _object_schema("msvf_rl.Gains", ("kp", "kd"))),
    "msvf_rl.ObjectState": (TOPIC_STATE, _object_schema(
        "msvf_rl.ObjectState", ("pose", "x_hat", "force", "force_normalised"))),
    "msvf_rl.EpisodeStep": (TOPIC_EPISODE, _object_schema(
        "msvf_rl.EpisodeStep", episode="integer", step="integer", reward="number",
        success="boolean", done="boolean")),
}


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.astype(float).ravel().tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


class McapRecorder:
    """An MCAP file with protobuf (Foxglove) and JSON channels, one channel per topic.

    Use as a context manager (or call ``close``) so the summary is written whatever happens.
    """

    def __init__(self, path: str | Path, compression: CompressionType = CompressionType.ZSTD):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, compression=compression)
        self._writer.start(profile="", library="msvf_rl")
        self._channels: dict[str, tuple[int, str]] = {}
        self._sequence: dict[str, int] = {}
        self._closed = False

    def _channel(self, topic: str, schema_name: str, register: Callable[[], int], encoding: str) -> int:
        if topic not in self._channels:
            cid = self._writer.register_channel(topic=topic, message_encoding=encoding, schema_id=register())
            self._channels[topic] = (cid, schema_name)
        cid, name = self._channels[topic]
        if name != schema_name:
            raise ValueError(f"topic {topic!r} carries {name}, cannot write a {schema_name}")
        return cid

    def _add(self, channel_id: int, topic: str, data: bytes, t_ns: int) -> None:
        seq = self._sequence.get(topic, 0)
        self._sequence[topic] = seq + 1
        self._writer.add_message(channel_id=channel_id, log_time=int(t_ns), publish_time=int(t_ns),
                                 data=data, sequence=seq)

    def write_proto(self, topic: str, message: Any, t_ns: int) -> None:
        name = type(message).DESCRIPTOR.full_name
        cid = self._channel(topic, name, lambda: register_schema(self._writer, type(message)), "protobuf")
        self._add(cid, topic, message.SerializeToString(), t_ns)

    def write_json(self, schema_name: str, payload: dict, t_ns: int, topic: str | None = None) -> None:
        """A JSON message of one of ``JSON_SCHEMAS`` (on its default topic unless given)."""
        default_topic, schema = JSON_SCHEMAS[schema_name]
        topic = topic or default_topic

        def register():
            return self._writer.register_schema(name=schema_name, encoding="jsonschema",
                                                data=json.dumps(schema).encode())

        cid = self._channel(topic, schema_name, register, "json")
        data = json.dumps({k: _jsonable(v) for k, v in payload.items()}).encode()
        self._add(cid, topic, data, t_ns)

    def write_metadata(self, name: str, values: dict) -> None:
        """An MCAP metadata record (string to string), e.g. ``RUN_METADATA``."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in values.items()})

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class JsonDecoderFactory(DecoderFactory):
    """Decoder of the JSON channels for ``mcap.reader.make_reader(decoder_factories=...)``."""

    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


# ----------------------------------------------------------------------------- message builders
def timestamp(t_ns: int) -> Timestamp:
    return Timestamp(seconds=int(t_ns) // 1_000_000_000, nanos=int(t_ns) % 1_000_000_000)


def _pose(pos, quat) -> Pose:
    return Pose(position=Vector3(x=float(pos[0]), y=float(pos[1]), z=float(pos[2])),
                orientation=Quaternion(w=float(quat[0]), x=float(quat[1]), y=float(quat[2]), z=float(quat[3])))


def frame_transforms(frames: dict[str, tuple[np.ndarray, np.ndarray]], t_ns: int,
                     parent: str = WORLD) -> FrameTransforms:
    """``{child: (position (3,), quaternion (w, x, y, z))}`` -> one FrameTransforms message."""
    ts = timestamp(t_ns)
    out = FrameTransforms()
    for child, (pos, quat) in frames.items():
        p = _pose(pos, quat)
        out.transforms.append(FrameTransform(timestamp=ts, parent_frame_id=parent, child_frame_id=child,
                                             translation=p.position, rotation=p.orientation))
    return out


def cube_scene(entity_id: str, boxes: Sequence[tuple], t_ns: int, frame_id: str = WORLD) -> SceneUpdate:
    """One SceneEntity of CubePrimitives; ``boxes`` are (position, quaternion, full size, rgba).
    Lifetime 0 (forever): a later update of the same id replaces it."""
    entity = SceneEntity(timestamp=timestamp(t_ns), frame_id=frame_id, id=entity_id, frame_locked=False)
    for pos, quat, size, rgba in boxes:
        entity.cubes.append(CubePrimitive(
            pose=_pose(pos, quat), size=Vector3(x=float(size[0]), y=float(size[1]), z=float(size[2])),
            color=Color(r=float(rgba[0]), g=float(rgba[1]), b=float(rgba[2]), a=float(rgba[3]))))
    update = SceneUpdate()
    update.entities.append(entity)
    return update


def joint_states(names: Sequence[str], position, velocity, effort, t_ns: int) -> JointStates:
    out = JointStates(timestamp=timestamp(t_ns))
    for n, p, v, e in zip(names, position, velocity, effort):
        out.joints.append(JointState(name=n, position=float(p), velocity=float(v), effort=float(e)))
    return out


# ----------------------------------------------------------------------------- MuJoCo scene
def geom_boxes(model: mujoco.MjModel, data: mujoco.MjData, geom_ids: Iterable[int]) -> list[tuple]:
    """World pose, full size and colour of the box geoms among ``geom_ids``."""
    boxes = []
    quat = np.empty(4)
    for g in geom_ids:
        if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_BOX:
            continue
        mujoco.mju_mat2Quat(quat, data.geom_xmat[g])
        boxes.append((data.geom_xpos[g].copy(), quat.copy(), 2 * model.geom_size[g], model.geom_rgba[g].copy()))
    return boxes


def static_box_geoms(model: mujoco.MjModel) -> np.ndarray:
    """Box geoms welded to the world (the fixtures, the Franka stand)."""
    ids = np.arange(model.ngeom)
    static = model.body_weldid[model.geom_bodyid] == 0
    return ids[static & (model.geom_type == mujoco.mjtGeom.mjGEOM_BOX)]


def controller_gains(task) -> tuple[np.ndarray, np.ndarray]:
    """(kp, kd) the task's controller used in its last control step (mass-normalised)."""
    return task.controller.kp.copy(), task.controller.kd.copy()


def object_frame(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Env ``pose`` (2D: x, y, theta in the z = 0 plane; 3D: x, y, z, quaternion) -> (pos, quat)."""
    pose = np.asarray(pose, dtype=float)
    if len(pose) == 3:
        half = pose[2] / 2
        return np.array([pose[0], pose[1], 0.0]), np.array([np.cos(half), 0.0, 0.0, np.sin(half)])
    return pose[:3], pose[3:7]


class SceneLogger:
    """Writes the topics of the module docstring for one dm_control composer environment of an
    insertion task (``env.task`` an ``InsertionTask``, ``env.physics``).

    The physics is looked up on every call: composer builds a new ``Physics`` on the first
    reset. Element ids stay valid (the MJCF model never changes).
    """

    def __init__(self, recorder: McapRecorder, composer_env):
        self.rec = recorder
        self._env = composer_env
        task, ph = composer_env.task, composer_env.physics
        self._object_geoms = np.atleast_1d(ph.bind(task.object_geoms).element_id)
        panda = getattr(task, "panda", None)
        self._links: list[tuple[str, int]] = []
        self._joints = None
        if panda is not None:
            ids = np.atleast_1d(ph.bind(panda.mjcf_model.find_all("body")).element_id)
            self._links = [(ph.model.ptr.body(int(i)).name, int(i)) for i in ids]
            self._joints = ([j.name for j in panda.joints], panda.joints, panda.actuators)

    @property
    def _mj(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        ph = self._env.physics
        return ph.model.ptr, ph.data.ptr

    def static_scene(self, t_ns: int = 0) -> None:
        m, d = self._mj
        boxes = geom_boxes(m, d, static_box_geoms(m))
        self.rec.write_proto(TOPIC_FIXTURE, cube_scene("fixture", boxes, t_ns), t_ns)

    def state(self, t_ns: int, obs: dict[str, np.ndarray]) -> None:
        """Physics state now plus the observation ``obs`` (pose, x_hat, force, force_normalised)."""
        m, d = self._mj
        frames = {OBJECT: object_frame(obs["pose"])}
        for name, i in self._links:
            frames[name] = (d.xpos[i], d.xquat[i])
        self.rec.write_proto(TOPIC_TF, frame_transforms(frames, t_ns), t_ns)
        boxes = geom_boxes(m, d, self._object_geoms)
        self.rec.write_proto(TOPIC_OBJECT, cube_scene("object", boxes, t_ns), t_ns)
        if self._joints is not None:
            names, joints, motors = self._joints
            ph = self._env.physics
            j, mot = ph.bind(joints), ph.bind(motors)
            self.rec.write_proto(TOPIC_JOINTS, joint_states(names, j.qpos, j.qvel, mot.force, t_ns), t_ns)
        self.rec.write_json("msvf_rl.ObjectState", {k: obs[k] for k in ("pose", "x_hat", "force", "force_normalised")
                                                    if k in obs}, t_ns)

    def action(self, t_ns: int, policy_out: dict[str, np.ndarray], command_dim: int) -> None:
        """The action of this control step and the policy parts it came from."""
        a, loc = policy_out["action"], policy_out["loc"]
        self.rec.write_json("msvf_rl.Action", {"action": a, "command": a[:command_dim], "gains": a[command_dim:],
                                               "loc": loc, "scale": policy_out["scale"]}, t_ns)
        parts = {k: policy_out[k] for k in ("nominal", "residual") if k in policy_out}
        self.rec.write_json("msvf_rl.PolicyParts", {**parts, "gains_tanh": loc[command_dim:]}, t_ns)

    def gains(self, t_ns: int) -> None:
        """Call after the env step: the gains the controller applied during it."""
        kp, kd = controller_gains(self._env.task)
        self.rec.write_json("msvf_rl.Gains", {"kp": kp, "kd": kd}, t_ns)

    def episode_step(self, t_ns: int, episode: int, step: int, reward: float, success: bool, done: bool) -> None:
        self.rec.write_json("msvf_rl.EpisodeStep", {"episode": episode, "step": step, "reward": float(reward),
                                                    "success": bool(success), "done": bool(done)}, t_ns)
