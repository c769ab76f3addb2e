"""Action specs generic TorchRL losses read right, make_env options and errors."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type
from torchrl.modules import ValueOperator
from torchrl.objectives import SACLoss, TD3Loss

import msvf_rl
from msvf_rl.envs import make_env, task_options
from msvf_rl.modules import make_actor


@pytest.fixture
def box2d_vic():
    env = make_env("box2d", num_envs=4, seed=0, vic=True)
    yield env
    env.close(raise_if_closed=False)


def test_action_spec_is_bounded_box_around_the_norm_limits(box2d_vic):
    spec = box2d_vic.action_spec
    base = box2d_vic.base_env
    lin, ang = base.command_limits
    assert isinstance(spec, Bounded) and spec.shape == (4, 6)
    torch.testing.assert_close(spec.space.high[0], torch.tensor([lin, lin, ang, 1.0, 1.0, 1.0]))
    torch.testing.assert_close(spec.space.low, -spec.space.high)
    assert base.per_env_action_spec.shape == (6,)
    check_env_specs(box2d_vic)
    env = make_env("box3d", num_envs=1, seed=0, learn_rotation=False)
    try:
        torch.testing.assert_close(env.action_spec.space.high[0], torch.full((3,), env.base_env.command_limits[0]))
    finally:
        env.close()


class _Q(nn.Module):
    def __init__(self, in_dim):
        super().__init__()
        self.net = nn.Linear(in_dim, 1)

    def forward(self, pose, action):
        return self.net(torch.cat([pose, action], -1))


def test_sac_target_entropy_and_td3_bounds_per_env(box2d_vic):
    actor = make_actor("msvf_residual", "R2xSO2", 3, 3, 3, spec=box2d_vic.action_spec)
    assert actor.spec["action"].shape == (6,)
    q = ValueOperator(_Q(9), in_keys=["pose", "action"], out_keys=["state_action_value"])
    assert float(SACLoss(actor, q).target_entropy) == -6.0
    td3 = TD3Loss(actor, q, action_spec=actor.spec)
    torch.testing.assert_close(td3.max_action, box2d_vic.action_spec.space.high[0])  # per-env bounds
    # full_action_spec (a Composite) works too
    actor = make_actor("msvf_residual", "R2xSO2", 3, 3, 3, spec=box2d_vic.full_action_spec)
    assert float(SACLoss(actor, q).target_entropy) == -6.0
    with pytest.raises(ValueError, match="spec has shape \\(4, 6\\); the actor's actions have 3"):
        make_actor("msvf_residual", "R2xSO2", 3, 0, 3, spec=box2d_vic.action_spec)


def test_spec_never_clamps_sampled_actions(box2d_vic):
    """PPO samples the unbounded Normal; a spec on the actor must not change that."""
    td = box2d_vic.reset()
    actions = []
    for spec in (None, box2d_vic.action_spec):
        torch.manual_seed(0)
        actor = make_actor("msvf_residual", "R2xSO2", 3, 3, 3, spec=spec, log_std_init=2.0)
        with set_exploration_type(ExplorationType.RANDOM):
            actions.append(actor(td.clone())["action"])
    torch.testing.assert_close(actions[0], actions[1])
    assert actions[0].abs().max() > 2.0  # far outside the box: not projected


def test_closed_env_raises_on_step_and_reset():
    env = make_env("box2d", num_envs=2, seed=0)
    td = env.rand_step(env.reset())
    env.close()
    with pytest.raises(RuntimeError, match="reset on a closed InsertionEnv \\('box2d'\\)"):
        env.reset()
    with pytest.raises(RuntimeError, match="step on a closed InsertionEnv"):
        env.step(td)


def test_unknown_make_env_option_names_it_and_the_valid_ones():
    with pytest.raises(ValueError, match=r"unknown option 'colour'; valid: \[.*'clearance'.*'force_obs'.*'vic'"):
        make_env("box2d", num_envs=1, seed=0, colour="red")
    with pytest.raises(ValueError, match="unknown option 'full_osc'"):  # a Franka-only option
        make_env("box2d", num_envs=1, seed=0, full_osc=True)
    # the list the error names is the one the package exports (docs/ARCHITECTURE.md, envs)
    assert "full_osc" in task_options("franka_box") and "full_osc" not in task_options("box2d")
    assert {"clearance", "vic", "learn_rotation"} <= set(task_options("box2d"))


def test_force_obs_sets_the_policy_keys():
    env = make_env("box2d", num_envs=1, seed=0, force_obs=True)
    try:
        assert env.policy_keys == ("pose", "force_normalised")
        models = msvf_rl.build_actor(env=env)
        assert models.input_keys == ["x_hat", "pose", "force_normalised"]
        assert models.actor(env.reset())["action"].shape == (1, 3)
    finally:
        env.close()
    env = make_env("box2d", num_envs=1, seed=0)
    try:
        assert env.policy_keys == ("pose",)
    finally:
        env.close()
