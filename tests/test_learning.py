"""A CI-sized learning check: 40,000 frames of PPO must make the Box2D policy insert more often
than the untrained one (the linear-like nominal, which sticks on the rim), measured as the
project's tables measure success: sampled actions, not the mean action."""

from __future__ import annotations

import pytest
import torch

from msvf_rl import build
from msvf_rl.api import compose_config
from msvf_rl.training import ppo
from msvf_rl.training.evaluation import run_episodes

EPOCHS, ENVS, EVAL_EPISODES, EVAL_SEED = 20, 20, 100, 777
# Measured with this budget (seed 0, 1 thread, 2026-12-24, the default MSVF since #23, the
# thesis-faithful one): sampled-action success 0.00 -> 0.21 (0.03 after 10 epochs, 0.08 after 15;
# the MSVF before #23 reached 0.14 after 10, the budget this test had). Half of that is asked.
# The mean action is too fragile a measure this early: it still stalls at the rim (0.01 -> 0.01
# on this machine's CPU, 0.02 -> 0.42 on an earlier one, the same code and packages: a short run
# diverges with the floating-point rounding of the CPU).
MARGIN = 0.10


@pytest.mark.slow
def test_ppo_raises_box2d_success_over_the_untrained_policy(tmp_path):
    overrides = [
        "env=box2d", "policy=msvf_residual", f"num_envs={ENVS}", "ppo.horizon=100",
        "ppo.minibatch_size=500", f"epochs={EPOCHS}", f"eval_every={EPOCHS}", "eval_episodes=0",
        "progress=false", "tensorboard=false", "threads=1", "seed=0",
    ]
    cfg = compose_config(overrides)
    torch.manual_seed(cfg.seed)
    env = build.build_env(cfg, num_envs=EVAL_EPISODES, seed=EVAL_SEED)
    info = build.env_info(env)
    untrained, _, _ = build.build_models(cfg, info)

    def success(actor) -> float:
        env.set_seed(EVAL_SEED)  # the same start states and action noise for both policies
        with torch.random.fork_rng():
            torch.manual_seed(EVAL_SEED)
            return run_episodes(env, actor, EVAL_EPISODES, deterministic=False,
                                max_steps=info["max_steps"]).success_rate

    before = success(untrained)
    ppo.train(cfg, tmp_path)
    trained, _, _ = build.build_models(cfg, info)
    trained.load_state_dict(torch.load(tmp_path / "checkpoint.pt", weights_only=False)["actor"])
    after = success(trained)
    env.close()
    assert after >= before + MARGIN, f"success {before:.2f} -> {after:.2f}, expected a gain of {MARGIN}"
