"""The evaluation protocol (msvf_rl.training.evaluation.run_episodes): exactly the requested
episodes, failures counted at the step limit, and the same start states for every policy."""

from __future__ import annotations

import pytest
import torch

from msvf_rl.envs import make_env
from msvf_rl.training.evaluation import run_episodes

MAX_STEPS = 30
# Aligned starts just outside the slot: the nominal direction inserts in a few steps, a zero
# command never does.
NEAR = {"x": (0.2, 0.3), "y": (-0.001, 0.001), "theta": (-0.01, 0.01)}


class Recorder:
    """A policy that logs each env's start pose (step_count 0) and commands ``gain * -x_hat``."""

    def __init__(self, gain: float):
        self.gain, self.starts = gain, {}

    def __call__(self, td):
        first = td["step_count"].reshape(-1) == 0
        for i in first.nonzero().squeeze(-1).tolist():
            self.starts.setdefault(i, []).append(td["pose"][i].clone())
        td["action"] = (-self.gain * td["x_hat"]).clamp(-1.0, 1.0)
        return td


@pytest.fixture(scope="module")
def env():
    e = make_env("box2d", num_envs=4, seed=0, start_region=NEAR, max_steps=MAX_STEPS)
    yield e
    e.close()


def test_counts_failures_at_the_step_limit_and_returns_exactly_the_episodes(env):
    env.set_seed(3)
    stats = run_episodes(env, Recorder(0.0), episodes=10, deterministic=True, max_steps=MAX_STEPS)
    assert stats.episodes == 10 and len(stats.steps) == 10
    assert stats.success_rate == 0.0 and stats.steps == [MAX_STEPS] * 10 and stats.mean_steps == MAX_STEPS
    env.set_seed(3)
    good = run_episodes(env, Recorder(5.0), episodes=10, deterministic=True, max_steps=MAX_STEPS)
    assert good.success_rate == 1.0 and max(good.steps) < MAX_STEPS
    assert good.mean_steps_success == pytest.approx(sum(good.steps) / 10)
    with pytest.raises(ValueError, match="episodes=0"):
        run_episodes(env, Recorder(1.0), episodes=0, deterministic=True, max_steps=MAX_STEPS)


def test_every_policy_sees_the_same_starts(env):
    """Short and long episodes draw the same start states per env after the same seed (episodes
    that end early do not shift the later starts), so snapshots and methods are compared on
    the same 1,000 starts."""
    runs = {}
    for gain in (0.0, 5.0):  # every episode MAX_STEPS long / a few steps long
        rec = Recorder(gain)
        env.set_seed(11)
        run_episodes(env, rec, episodes=10, deterministic=True, max_steps=MAX_STEPS)
        runs[gain] = rec.starts
    quota = [3, 3, 2, 2]  # 10 episodes over 4 envs, in episode order
    for i, q in enumerate(quota):
        slow, fast = runs[0.0][i][:q], runs[5.0][i][:q]
        assert len(slow) == len(fast) == q
        for a, b in zip(slow, fast):
            assert torch.equal(a, b)
    assert not torch.equal(runs[0.0][0][0], runs[0.0][0][1])  # successive starts differ
