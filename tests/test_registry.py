"""The one registry of tasks and methods (msvf_rl/registry.py): the config's choices and errors
come from it, and a task a user registers trains through the normal entry point."""

from __future__ import annotations

import csv
import re

import pytest

import msvf_rl
from msvf_rl import registry
from msvf_rl.envs.box_tasks import BoxInsertion
from msvf_rl.envs.entities import BOX_SIZE
from msvf_rl.training.config import ConfigError, validate_config

TASK = "box2d_wide_slot"
WIDE_CLEARANCE = 0.012  # the built-in box2d slot has 0.005 m


def make_box2d_wide_slot(*, clearance: float = WIDE_CLEARANCE, max_steps: int = 30, **options) -> BoxInsertion:
    """A user's task from the existing classes: Box2D with a wider slot and short episodes
    (its defaults apply where the config leaves clearance and env.max_steps unset)."""
    return BoxInsertion(2, clearance=clearance, max_steps=max_steps, **options)


make_box2d_wide_slot.task_class = BoxInsertion  # make_env checks options against the class


@pytest.fixture
def wide_slot_task():
    msvf_rl.register_task(TASK, make_box2d_wide_slot)
    yield TASK
    registry.unregister_task(TASK)


def test_builtin_names_are_the_packaged_ones():
    assert registry.BUILTIN_TASKS == ("box2d", "box3d", "franka_box", "franka_ubongo")
    assert registry.METHODS == ("mlp", "msvf", "linear_residual", "msvf_residual")
    assert [t for t in registry.task_names() if registry.task(t).has_arm] == ["franka_box", "franka_ubongo"]


def test_unknown_task_error_lists_the_registry(wide_slot_task):
    with pytest.raises(ConfigError) as exc:
        msvf_rl.compose_config(["env.name=box2d_wide"])  # validated like the CLI's config
    # a close match is suggested, and every registered task (the new one too) is listed
    assert f"did you mean '{TASK}'" in str(exc.value)
    for name in (*registry.BUILTIN_TASKS, TASK):
        assert name in str(exc.value)


def test_register_task_refuses_bad_names_and_duplicates():
    with pytest.raises(ValueError, match="already registered"):
        registry.register_task("box2d", make_box2d_wide_slot)
    with pytest.raises(ValueError, match="'box 2d' is not valid"):
        registry.register_task("box 2d", make_box2d_wide_slot)
    with pytest.raises(ValueError, match="not valid; give a callable"):
        registry.register_task("box2d_other", "no_colon_here")
    with pytest.raises(ValueError, match="built in"):
        registry.unregister_task("box2d")


def test_method_rules_come_from_the_method_parts():
    # the one vic rule, for the config and for make_actor alike
    with pytest.raises(ValueError, match="policy='msvf' has none: use mlp, linear_residual or msvf_residual"):
        registry.check_policy_options("msvf", gains=True)
    cfg = msvf_rl.compose_config(["env=box2d"])
    cfg.policy.method, cfg.vic = "msvf", True
    with pytest.raises(ConfigError, match="policy='msvf' has none"):
        validate_config(cfg)


def test_a_registered_task_builds_and_trains_one_epoch(wide_slot_task, tmp_path):
    from msvf_rl.envs.registry import make_task
    from msvf_rl.training.ppo import train

    assert make_task(TASK).fixture._w == pytest.approx((BOX_SIZE + WIDE_CLEARANCE) / 2)  # half the opening
    cfg = msvf_rl.compose_config([f"env.name={TASK}", "epochs=1", "num_envs=2", "ppo.horizon=10",
                                  "ppo.minibatch_size=20", "eval_every=1", "eval_episodes=2",
                                  "tensorboard=false", "progress=false"])
    env = msvf_rl.build_env(cfg)
    try:
        assert env.base_env.max_steps == 30 and env.base_env.manifold == "R2xSO2"
    finally:
        env.close()
    row = train(cfg, tmp_path)
    assert row["epoch"] == 1 and row["frames"] == 20
    with open(tmp_path / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["epoch"] for r in rows] == ["1"] and rows[0]["eval_success"] != ""
    policy = msvf_rl.load_policy(tmp_path)
    assert policy.epoch == 1 and policy.cfg.env.name == TASK and policy.info["max_steps"] == 30
    # the report has a column for a task the thesis did not have (and no thesis figure in it)
    from msvf_rl.experiments.curves import plot_learning_curves
    from msvf_rl.training.report import find_runs, tables_markdown

    runs = find_runs([tmp_path])
    table = tables_markdown(runs)
    assert f"| method | {TASK} |" in table and re.search(r"\| msvf_residual \| [0-9.]+ \(n=1\) @1 \|", table)
    assert len(plot_learning_curves(runs, tmp_path / "curves")) == 1
    # record renders from the task's own camera (it looked the camera up by built-in task name)
    import imageio.v2 as imageio
    from omegaconf import OmegaConf

    from msvf_rl.recording.commands import record_run
    from msvf_rl.training.config import RecordConfig

    assert make_task(TASK).camera == "top" and make_task("franka_box").camera == "franka"
    mcap, video = record_run(tmp_path, OmegaConf.structured(RecordConfig(run=str(tmp_path), episodes=1)))
    with imageio.get_reader(video) as reader:
        frames = [f for f in reader]
    assert mcap.is_file() and len(frames) >= 2 and frames[0].std() > 0


# ----------------------------------------------------------------------------- installed tasks
PLUGIN_MODULE = '''
from msvf_rl.envs.box_tasks import BoxInsertion


def make_box2d_plugin(*, clearance=0.012, max_steps=30, **options):
    return BoxInsertion(2, clearance=clearance, max_steps=max_steps, **options)


make_box2d_plugin.task_class = BoxInsertion


def make_armed(**options):
    return BoxInsertion(2, **options)


make_armed.has_arm = True
'''


def install_plugin(root, entries: dict[str, str], module: str = "msvf_plugin_tasks") -> None:
    """What ``pip install`` of a package declaring ``[project.entry-points."msvf_rl.tasks"]``
    leaves on sys.path: the module and a dist-info with entry_points.txt."""
    (root / f"{module}.py").write_text(PLUGIN_MODULE)
    info = root / "msvf_plugin_demo-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: msvf-plugin-demo\nVersion: 0.1\n")
    lines = "".join(f"{name} = {value}\n" for name, value in entries.items())
    (info / "entry_points.txt").write_text(f"[{registry.ENTRY_POINT_GROUP}]\n{lines}")


@pytest.fixture
def fresh_registry(monkeypatch, tmp_path):
    """The registry as a new process sees it, with tmp_path on sys.path (restored afterwards)."""
    import importlib

    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(registry, "_TASKS", {k: v for k, v in registry._TASKS.items() if k in registry.BUILTIN_TASKS})
    monkeypatch.setattr(registry, "_discovered", False)
    importlib.invalidate_caches()
    return tmp_path


def test_an_installed_task_is_found_lazily_and_a_bad_entry_is_skipped_with_a_warning(fresh_registry):
    import sys

    install_plugin(fresh_registry, {"box2d_plugin": "msvf_plugin_tasks:make_box2d_plugin",
                                    "armed_plugin": "msvf_plugin_tasks:make_armed",
                                    "box2d": "msvf_plugin_tasks:make_armed",            # a built-in name
                                    "missing_plugin": "msvf_plugin_tasks:no_such_factory"})
    with pytest.warns(UserWarning, match="entry point box2d = 'msvf_plugin_tasks:make_armed'.*msvf-plugin-demo.*already registered"):
        names = registry.task_names()
    assert names[:4] == registry.BUILTIN_TASKS and registry.task("box2d").factory != "msvf_plugin_tasks:make_armed"
    assert {"box2d_plugin", "armed_plugin", "missing_plugin"} <= set(names)
    assert "msvf_plugin_tasks" not in sys.modules  # listing the tasks imports no plugin
    # has_arm comes from the factory's attribute, read (and the module imported) when asked
    assert registry.has_arm("armed_plugin") and not registry.has_arm("box2d_plugin")
    assert "msvf_plugin_tasks" in sys.modules
    with pytest.raises(ValueError, match="task 'missing_plugin': cannot load its factory 'msvf_plugin_tasks:no_such_factory'"):
        registry.task_factory("missing_plugin")
    cfg = msvf_rl.compose_config(["env.name=armed_plugin", "env.full_osc=true"])  # allowed: it has an arm
    assert cfg.env.name == "armed_plugin"
    from msvf_rl.envs.registry import make_task

    assert make_task("box2d_plugin").fixture._w == pytest.approx((BOX_SIZE + 0.012) / 2)


@pytest.mark.slow
def test_an_installed_task_trains_from_the_command_line_with_spawned_workers(fresh_registry):
    """The reason for entry points: ``python -m msvf_rl.train`` (a fresh process) and its
    ParallelEnv workers (spawned, they run no user code) find the task by its name."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    tmp_path = plugin = fresh_registry  # on this process' sys.path too, for load_policy below
    install_plugin(plugin, {"box2d_plugin": "msvf_plugin_tasks:make_box2d_plugin"})
    repo = Path(__file__).resolve().parents[1]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join([str(plugin), str(repo)])}

    def train(*args):
        return subprocess.run([sys.executable, "-m", "msvf_rl.train", *args], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=900)

    for args in (["env=box2d_plugin"], ["-m", "env=box2d_plugin", "seed=0,1"]):  # a sweep composes first
        proc = train(*args)
        assert proc.returncode == 2 and "choose it with env.name=box2d_plugin" in proc.stderr, proc.stderr
    run = tmp_path / "run"
    proc = train("env.name=box2d_plugin", "env.workers=2", "num_envs=2", "epochs=1", "ppo.horizon=10",
                 "ppo.minibatch_size=20", "eval_every=1", "eval_episodes=2", "tensorboard=false",
                 "progress=false", f"hydra.run.dir={run}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["epoch"] for r in rows] == ["1"] and rows[0]["eval_success"] != ""
    policy = msvf_rl.load_policy(run)
    assert policy.cfg.env.name == "box2d_plugin" and policy.info["max_steps"] == 30
