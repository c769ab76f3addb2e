"""The one registry of tasks and methods (msvf_rl/registry.py): the config's choices and errors
come from it, and a task a user registers trains through the normal entry point."""

from __future__ import annotations

import csv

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
