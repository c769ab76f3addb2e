"""Evaluation with the thesis protocol (section 5.1.3).

Each environment of the batch runs exactly one episode per round, until it inserts or hits the
step limit; steps-to-insert counts the step limit for failures, as in thesis tables 5.1/5.2.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type


@dataclass
class EpisodeStats:
    episodes: int
    deterministic: bool
    success_rate: float
    mean_steps: float  # steps to insert, failures counted as the step limit
    mean_steps_success: float | None  # over successful episodes only
    max_steps: int
    unstable: int  # episodes ended by a physics blow-up
    steps: list[int] = field(default_factory=list, repr=False)
    success: list[bool] = field(default_factory=list, repr=False)

    def to_dict(self, with_episodes: bool = False) -> dict:
        d = asdict(self)
        if not with_episodes:
            d.pop("steps"), d.pop("success")
        return d


def _flat(td: TensorDictBase, key) -> torch.Tensor:
    return td.get(key).reshape(-1)


@torch.no_grad()
def run_episodes(env, policy, episodes: int, deterministic: bool, max_steps: int) -> EpisodeStats:
    """Run ``episodes`` episodes of ``policy`` on the batched ``env`` (one per env per round)."""
    n = math.prod(env.batch_size)
    steps_all: list[int] = []
    success_all: list[bool] = []
    unstable = 0
    explore = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with set_exploration_type(explore):
        while len(steps_all) < episodes:
            td = env.reset()
            finished = torch.zeros(n, dtype=torch.bool)
            steps = torch.full((n,), max_steps, dtype=torch.long)
            success = torch.zeros(n, dtype=torch.bool)
            for t in range(max_steps + 1):
                td = policy(td)
                td, td_next = env.step_and_maybe_reset(td)
                done = _flat(td, ("next", "done"))
                new = done & ~finished
                if new.any():
                    succ = _flat(td, ("next", "success"))
                    success[new] = succ[new]
                    steps[new & succ] = t + 1
                    if ("next", "unstable") in td.keys(True):
                        unstable += int((_flat(td, ("next", "unstable")) & new).sum())
                finished |= done
                if finished.all():
                    break
                td = td_next
            take = min(n, episodes - len(steps_all))
            steps_all += steps[:take].tolist()
            success_all += success[:take].tolist()
    ok = [s for s, k in zip(steps_all, success_all) if k]
    return EpisodeStats(
        episodes=len(steps_all),
        deterministic=deterministic,
        success_rate=sum(success_all) / len(success_all),
        mean_steps=sum(steps_all) / len(steps_all),
        mean_steps_success=(sum(ok) / len(ok)) if ok else None,
        max_steps=max_steps,
        unstable=unstable,
        steps=steps_all,
        success=success_all,
    )
