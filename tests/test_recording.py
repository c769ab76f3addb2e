"""Recording: MCAP files for Foxglove (written, read back, finalised on SIGINT), videos, plots.

Untrained policies and short episodes keep this to seconds. Rendering happens only in the
``msvf_rl.record`` subprocess (the GL backend must be chosen before mujoco is imported).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from omegaconf import OmegaConf

from msvf_rl.recording.mcap_writer import (
    TOPIC_ACTION,
    TOPIC_EPISODE,
    TOPIC_FIXTURE,
    TOPIC_GAINS,
    TOPIC_JOINTS,
    TOPIC_OBJECT,
    TOPIC_PARTS,
    TOPIC_STATE,
    TOPIC_TF,
    JsonDecoderFactory,
    McapRecorder,
    cube_scene,
    frame_transforms,
    joint_states,
)
from msvf_rl.training.config import TrainConfig

ROOT = Path(__file__).resolve().parents[1]
STEPS = 12  # episode length of the test runs


def read_mcap(path):
    """(schema name per topic, decoded messages per topic as (log_time, message))."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None, "no summary: the file was not finalised"
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        messages = defaultdict(list)
        for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            messages[channel.topic].append((message.log_time, decoded))
    return schemas, messages


def assert_monotonic(messages):
    for topic, msgs in messages.items():
        times = [t for t, _ in msgs]
        assert times == sorted(times), f"{topic}: log times not monotonic"


def make_cfg(env="box2d", vic=True, method="msvf_residual", steps=STEPS):
    cfg = OmegaConf.structured(TrainConfig)
    cfg.env.name, cfg.vic, cfg.policy.method, cfg.env.max_steps = env, vic, method, steps
    return cfg


def make_run_dir(path: Path, **kw) -> Path:
    """A run directory as msvf_rl.train writes it: config.yaml and policy/epoch_0.pt."""
    from msvf_rl.build import build_env, build_models, env_info
    from msvf_rl.training.checkpoint import CHECKPOINT_FORMAT
    from msvf_rl.training.run_files import atomic_torch_save, write_run_metadata

    cfg = make_cfg(**kw)
    env = build_env(cfg, num_envs=1, seed=0)
    info = env_info(env)
    env.close()
    actor, _, _ = build_models(cfg, info)
    write_run_metadata(path, cfg)
    atomic_torch_save({"format": CHECKPOINT_FORMAT, "epoch": 0, "actor": actor.state_dict(), "info": info},
                      path / "policy" / "epoch_0.pt")
    return path


def cli(module, *args, **popen):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", module, *args], cwd=ROOT, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **popen)


# ----------------------------------------------------------------------------- writer
def test_mcap_writer_round_trip(tmp_path):
    path = tmp_path / "synthetic.mcap"
    q = np.array([1.0, 0.0, 0.0, 0.0])
    with McapRecorder(path) as rec:
        rec.write_proto(TOPIC_FIXTURE, cube_scene("fixture", [(np.zeros(3), q, np.ones(3), (0, 0, 1, 1))], 0), 0)
        for k in range(5):
            t = k * 20_000_000
            rec.write_proto(TOPIC_TF, frame_transforms({"object": (np.array([k, 0, 0.0]), q)}, t), t)
            rec.write_proto(TOPIC_JOINTS, joint_states(["j1", "j2"], [0.1, 0.2], [0, 0], [1, 2], t), t)
            rec.write_json("msvf_rl.Action", {"action": np.arange(3.0), "command": np.arange(3.0),
                                              "gains": np.zeros(0)}, t)
        with pytest.raises(ValueError, match="carries foxglove.FrameTransforms"):
            rec.write_proto(TOPIC_TF, cube_scene("x", [], 0), 0)
    schemas, msgs = read_mcap(path)
    assert schemas == {TOPIC_FIXTURE: "foxglove.SceneUpdate", TOPIC_TF: "foxglove.FrameTransforms",
                       TOPIC_JOINTS: "foxglove.JointStates", TOPIC_ACTION: "msvf_rl.Action"}
    assert {k: len(v) for k, v in msgs.items()} == {TOPIC_FIXTURE: 1, TOPIC_TF: 5, TOPIC_JOINTS: 5, TOPIC_ACTION: 5}
    assert_monotonic(msgs)
    t, tf = msgs[TOPIC_TF][3]
    assert t == 60_000_000 and tf.transforms[0].translation.x == 3.0
    assert tf.transforms[0].timestamp.nanos == 60_000_000
    assert msgs[TOPIC_ACTION][2][1]["command"] == [0.0, 1.0, 2.0]
    assert msgs[TOPIC_FIXTURE][0][1].entities[0].cubes[0].size.z == 1.0


# ----------------------------------------------------------------------------- an episode set
def test_record_episodes_box2d(tmp_path):
    from msvf_rl.recording import record_episodes
    from msvf_rl.build import build_env, build_models, env_info

    cfg = make_cfg(vic=True)
    env = build_env(cfg, num_envs=1, seed=3)
    info = env_info(env)
    actor, _, _ = build_models(cfg, info)
    path = tmp_path / "rec.mcap"
    try:
        traces = record_episodes(env, actor, 2, mcap_path=path)
    finally:
        env.close()

    steps = [tr.steps for tr in traces]
    assert steps == [STEPS, STEPS]  # untrained policy from x > 0.8: no insertion in 12 steps
    schemas, msgs = read_mcap(path)
    assert schemas[TOPIC_TF] == "foxglove.FrameTransforms"
    assert schemas[TOPIC_FIXTURE] == schemas[TOPIC_OBJECT] == "foxglove.SceneUpdate"
    assert TOPIC_JOINTS not in schemas  # no robot in the box tasks
    counts = {k: len(v) for k, v in msgs.items()}
    states, actions = sum(s + 1 for s in steps), sum(steps)
    assert counts == {TOPIC_FIXTURE: 1, TOPIC_TF: states, TOPIC_OBJECT: states, TOPIC_STATE: states,
                      TOPIC_ACTION: actions, TOPIC_PARTS: actions, TOPIC_GAINS: actions, TOPIC_EPISODE: actions}
    assert_monotonic(msgs)

    # Simulation time, the second episode one control step after the first ended.
    dt_ns = 20_000_000
    tf_times = [t for t, _ in msgs[TOPIC_TF]]
    assert tf_times[:STEPS + 1] == [k * dt_ns for k in range(STEPS + 1)]
    assert tf_times[STEPS + 1] == (STEPS + 1) * dt_ns
    assert [m["episode"] for _, m in msgs[TOPIC_EPISODE]] == [0] * STEPS + [1] * STEPS
    assert msgs[TOPIC_EPISODE][-1][1]["done"]

    fixture = msgs[TOPIC_FIXTURE][0][1].entities[0]
    assert len(fixture.cubes) == 3  # slot: two side blocks and the back block
    obj = msgs[TOPIC_OBJECT][0][1].entities[0].cubes[0]
    pose0 = msgs[TOPIC_STATE][0][1]["pose"]
    assert obj.pose.position.x == pytest.approx(pose0[0]) and obj.size.x == pytest.approx(0.25)
    tf0 = msgs[TOPIC_TF][0][1].transforms[0]
    assert tf0.child_frame_id == "object" and tf0.translation.y == pytest.approx(pose0[1])

    parts = msgs[TOPIC_PARTS][0][1]
    act = msgs[TOPIC_ACTION][0][1]
    np.testing.assert_allclose(np.add(parts["nominal"], parts["residual"]), act["loc"], atol=1e-6)
    assert act["action"] == act["loc"]  # deterministic: the mean
    assert len(parts["gains_tanh"]) == 3 and len(act["gains"]) == 3
    kp = np.array(msgs[TOPIC_GAINS][0][1]["kp"])
    # tanh 0 from the zero-initialised residual -> 1.25 x the nominal (Kp 100 N/m on 1 kg).
    assert kp[:2] == pytest.approx([125.0, 125.0])

    assert traces[0].gains_tanh.shape == (STEPS, 3)
    np.testing.assert_allclose(traces[0].pose[0], pose0, atol=1e-6)
    np.testing.assert_allclose(traces[0].action[0], act["action"], atol=1e-6)

    # Without metadata (as a recording made elsewhere) a demonstration loader needs the task,
    # and a task on another manifold is refused.
    from msvf_rl.demos import DemoError, load_demos

    with pytest.raises(DemoError, match="does not name its task: give env=<task>"):
        load_demos(path)
    with pytest.raises(DemoError, match="manifold 'R2xSO2'; task 'box3d' is on 'R3xSO3'"):
        load_demos(path, task="box3d")
    assert load_demos(path, task="box2d")[1]["episodes"] == 2



def _layout_leaves(node):
    return [node] if isinstance(node, str) else _layout_leaves(node["first"]) + _layout_leaves(node["second"])


def test_foxglove_layout_reads_only_what_a_recording_holds(tmp_path):
    # assets/foxglove/insertion_layout.json (Foxglove: Layouts -> Import from file) names topics and
    # message fields; a renamed topic or field would leave its panel silently empty.
    import json
    import re

    from msvf_rl.build import build_env, build_models, env_info
    from msvf_rl.recording import record_episodes

    layout = json.loads((ROOT / "assets" / "foxglove" / "insertion_layout.json").read_text())
    assert sorted(_layout_leaves(layout["layout"])) == sorted(layout["configById"])

    cfg = make_cfg(vic=True)  # gains are recorded with vic; box2d's command and x_hat have 3 dims
    env = build_env(cfg, num_envs=1, seed=3)
    actor, _, _ = build_models(cfg, env_info(env))
    try:
        record_episodes(env, actor, 1, mcap_path=tmp_path / "rec.mcap")
    finally:
        env.close()
    _, msgs = read_mcap(tmp_path / "rec.mcap")

    paths = []
    for panel_id, panel in layout["configById"].items():
        kind = panel_id.split("!")[0]
        if kind == "3D":
            assert set(panel["topics"]) <= set(msgs), panel["topics"]
            frames = {tf.parent_frame_id for _, m in msgs[TOPIC_TF] for tf in m.transforms}
            assert panel["followTf"] in frames
        elif kind == "Plot":
            paths += [p["value"] for p in panel["paths"]]
        elif kind == "RawMessages":
            assert panel["topicPath"] in msgs
        else:
            raise AssertionError(f"unexpected panel {panel_id}")
    assert len(paths) >= 10
    for path in paths:
        topic, field, index = re.fullmatch(r"(/[\w/]+)\.(\w+)\[(\d+)\]", path).groups()
        assert topic in msgs, f"{path}: the recording has no topic {topic}"
        message = msgs[topic][0][1]
        assert field in message and len(message[field]) > int(index), f"{path}: {topic} holds {message}"


# ----------------------------------------------------------------------------- plots
@pytest.mark.slow
def test_plots_from_callables_and_actor(tmp_path):
    from msvf_rl.recording.plots import plot_gains, plot_vector_fields, policy_fields
    from msvf_rl.build import build_models

    info = dict(manifold="R2xSO2", command_dim=3, gain_dim=3, max_steps=STEPS, pose_dim=3, force_dim=3,
                has_quaternion=False)
    actor, _, _ = build_models(make_cfg(vic=True), info)
    fields = policy_fields(actor, "msvf_residual", "R2xSO2", 3)
    assert len(fields) == 3
    xy = np.array([[0.5, -0.2], [-0.3, 0.9]])
    np.testing.assert_allclose(fields[r"linear nominal $-\hat{x}$"](xy), -xy)
    for f in fields.values():
        assert f(xy).shape == (2, 2) and np.isfinite(f(xy)).all()
    traj = np.linspace([0.9, 0.5], [0.0, 0.0], 20)
    fig = plot_vector_fields(fields, [traj], rects=[((0, 0.3), (0.25, 0.4), (0.3, 0.45, 0.75, 1))],
                             resolution=15, path=tmp_path / "f.png")
    assert len(fig.axes) == 3 and (tmp_path / "f.png").stat().st_size > 0
    gains = np.tanh(np.linspace(-2, 2, 30))[:, None] * np.array([[1.0, 0.5, -0.25]])
    fig = plot_gains(gains, 0.02, path=tmp_path / "g.png")
    assert (tmp_path / "g.png").stat().st_size > 0
    lines = fig.axes[0].get_lines()[:3]  # one line per gain dimension, then the zero line
    for i, line in enumerate(lines):
        np.testing.assert_allclose(line.get_ydata(), gains[:, i])
        np.testing.assert_allclose(line.get_xdata(), np.arange(30) * 0.02)
    assert [ln.get_label() for ln in lines] == [t.get_text() for t in fig.axes[0].get_legend().get_texts()]


@pytest.mark.slow
def test_plot_commands_on_a_run_dir(tmp_path):
    from msvf_rl.recording.commands import plot_fields_run, plot_gains_run
    from msvf_rl.training.config import ConfigError, RecordConfig

    run = make_run_dir(tmp_path / "run", vic=True)
    rcfg = OmegaConf.structured(RecordConfig(run=str(run), episodes=2))
    assert plot_fields_run(run, rcfg) == run / "plots" / "vector_field_epoch_0.png"
    assert plot_gains_run(run, rcfg).is_file()
    novic = make_run_dir(tmp_path / "novic", vic=False)
    with pytest.raises(ConfigError, match="vic=true"):
        plot_gains_run(novic, rcfg)


def test_a_late_gl_backend_is_quiet_at_import_and_named_when_rendering_fails():
    """A TorchRL pipeline that imports torchrl (and so mujoco) first gets no warning at
    ``import msvf_rl``; if rendering then fails, the error names the backend to set."""
    child = """
import warnings
warnings.simplefilter("error", UserWarning)
import mujoco, msvf_rl
from msvf_rl.recording.video import FrameRenderer
try:
    FrameRenderer(mujoco.MjModel.from_xml_string("<mujoco/>")).close()
    print("RENDERED")  # a display (GLFW) was there after all
except RuntimeError as exc:
    print("ERROR", exc)
"""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY")}
    proc = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr
    assert "RENDERED" in proc.stdout or ("imported before msvf_rl" in proc.stdout and "MUJOCO_GL=" in proc.stdout), \
        proc.stdout


# ----------------------------------------------------------------------------- command line
@pytest.mark.slow
def test_record_command_writes_mcap_and_video(tmp_path):
    """One tiny offscreen render (MUJOCO_GL=egl, else osmesa)."""
    import imageio.v2 as imageio

    run = make_run_dir(tmp_path / "run", vic=False, steps=4)
    proc = cli("msvf_rl.record", f"run={run}", "episodes=1")
    out, err = proc.communicate(timeout=600)  # ~15 s quiet; far above for a loaded machine
    assert proc.returncode == 0, err
    mcap, video = run / "recordings" / "epoch_0.mcap", run / "recordings" / "epoch_0.mp4"
    assert str(mcap) in out and str(video) in out
    _, msgs = read_mcap(mcap)
    assert len(msgs[TOPIC_TF]) == 5
    with imageio.get_reader(video) as reader:
        frames = [f for f in reader]  # not list(reader): its length hint is inf
    assert len(frames) == 3  # steps 0 and 2 (every 2nd control step) and the final state
    assert frames[0].shape == (240, 320, 3) and frames[0].std() > 0  # not a blank image
    # Again to the same paths (epoch=last: the same snapshot): refused (out= could be an MCAP
    # brought from elsewhere), unless asked.
    before = {p: p.read_bytes() for p in (mcap, video)}
    again = cli("msvf_rl.record", f"run={run}", "episodes=1", "seed=5", "epoch=last")
    _, err = again.communicate(timeout=600)
    assert again.returncode == 2 and f"{mcap} and {video} already exist; give another out= or overwrite=true" in err
    assert {p: p.read_bytes() for p in (mcap, video)} == before
    bad = cli("msvf_rl.record", f"run={run}", "episodes=1", f"out={tmp_path / 'x.txt'}")
    _, err = bad.communicate(timeout=600)
    assert bad.returncode == 2 and f"out={tmp_path / 'x.txt'} is not valid; give a recording (.mcap)" in err
    assert not (tmp_path / "x.txt").exists()
    written_at = mcap.stat().st_mtime_ns
    replaced = cli("msvf_rl.record", f"run={run}", "episodes=1", "video=false", "overwrite=true")
    _, err = replaced.communicate(timeout=600)
    assert replaced.returncode == 0, err
    assert mcap.stat().st_mtime_ns > written_at and read_mcap(mcap)[1][TOPIC_TF]


@pytest.mark.slow
def test_sigint_leaves_a_readable_recording(tmp_path):
    run = make_run_dir(tmp_path / "run", vic=False, steps=300)
    out = tmp_path / "interrupted.mcap"
    proc = cli("msvf_rl.record", f"run={run}", "episodes=1000", "video=false", f"out={out}")
    try:
        # Hydra logs to stdout too; wait for the line printed when the recording starts.
        started = any("msvf_rl.record: recording" in line for line in iter(proc.stdout.readline, ""))
        assert started, f"the recording did not start (exit status {proc.poll()})"
        # Interrupt once messages are on disk: the file stays empty (header and schemas sit in
        # the write buffer) until the first chunk of hundreds of steps is written. An event, not
        # a fixed sleep, so a loaded machine only takes longer (about 11 s after the start quiet).
        deadline = time.monotonic() + 600
        while not (out.is_file() and out.stat().st_size > 0):
            assert proc.poll() is None, f"the recording ended early (exit status {proc.returncode})"
            assert time.monotonic() < deadline, "no MCAP chunk written within 600 s"
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=300)  # it stops after the current step
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err
    schemas, msgs = read_mcap(out)
    assert schemas[TOPIC_TF] == "foxglove.FrameTransforms"
    assert len(msgs[TOPIC_TF]) > 1 and len(msgs[TOPIC_FIXTURE]) == 1
    assert_monotonic(msgs)
