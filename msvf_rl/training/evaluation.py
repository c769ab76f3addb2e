"""Evaluation with the thesis protocol (section 5.1.3).

Every environment of the batch runs its share of the episodes back to back, each until it
inserts or hits the step limit; steps-to-insert counts the step limit for failures, as in thesis
tables 5.1/5.2.
"""

from __future__ import annotations

import contextlib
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

    @classmethod
    def from_rounds(cls, steps: torch.Tensor, success: torch.Tensor, *, deterministic: bool, max_steps: int,
                    unstable: int) -> "EpisodeStats":
        """From (rounds, envs) tables of steps and success; -1 steps: a round an env did not run."""
        valid = steps >= 0
        steps_all, success_all = steps[valid].tolist(), success[valid].tolist()  # row-major: episode order
        ok = [s for s, k in zip(steps_all, success_all) if k]
        return cls(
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

    def to_dict(self, with_episodes: bool = False) -> dict:
        d = asdict(self)
        if not with_episodes:
            d.pop("steps"), d.pop("success")
        return d


def _flat(td: TensorDictBase, key) -> torch.Tensor:
    return td.get(key).reshape(-1)


@torch.no_grad()
def run_episodes(env, policy, episodes: int, deterministic: bool, max_steps: int,
                 progress: str | None = None) -> EpisodeStats:
    """Run ``episodes`` episodes of ``policy`` on the batched ``env`` of n envs.

    Env i runs episodes i, i + n, i + 2n, ... back to back (the env resets itself when an
    episode ends), so a failing episode holds up only its own env instead of the whole batch,
    and the start states an env draws depend only on the seed, not on how long the episodes
    were: every policy evaluated after the same ``env.set_seed`` sees the same starts. Results
    are listed in episode order (k-th round, env i = episode k n + i).

    ``progress``: the description of a bar over the finished episodes (None: no bar), so a
    long evaluation (minutes on a Franka task) shows that it moves."""
    if episodes < 1:
        raise ValueError(f"episodes={episodes}: need at least 1")
    n = math.prod(env.batch_size)
    quota = torch.tensor([episodes // n + (i < episodes % n) for i in range(n)])
    done_count = torch.zeros(n, dtype=torch.long)
    t_episode = torch.zeros(n, dtype=torch.long)
    steps = torch.full((int(quota.max()), n), -1, dtype=torch.long)
    success = torch.zeros((int(quota.max()), n), dtype=torch.bool)
    unstable = 0
    explore = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    bar = None
    if progress is not None:
        from tqdm.auto import tqdm

        bar = tqdm(total=episodes, desc=progress, unit="episode", leave=False)
    with set_exploration_type(explore), (bar if bar is not None else contextlib.nullcontext()):  # closes the bar
        td = env.reset()
        # Each env's episodes end within max_steps + 1 steps each: a bound against a done flag
        # that never comes.
        for _ in range(int(quota.max()) * (max_steps + 1)):
            td = policy(td)
            td, td_next = env.step_and_maybe_reset(td)
            t_episode += 1
            done = _flat(td, ("next", "done")).cpu()
            counted = done & (done_count < quota)
            if counted.any():
                succ = _flat(td, ("next", "success")).cpu()
                idx = counted.nonzero().squeeze(-1)
                success[done_count[idx], idx] = succ[idx]
                steps[done_count[idx], idx] = torch.where(succ[idx], t_episode[idx], torch.full_like(idx, max_steps))
                if ("next", "unstable") in td.keys(True):
                    unstable += int((_flat(td, ("next", "unstable")).cpu() & counted).sum())
                done_count += counted.long()
                if bar is not None:
                    bar.update(int(counted.sum()))
            t_episode[done] = 0
            if bool((done_count >= quota).all()):
                break
            td = td_next
        else:
            raise RuntimeError(f"evaluation did not finish {episodes} episodes within the step limit {max_steps}")
    return EpisodeStats.from_rounds(steps, success, deterministic=deterministic, max_steps=max_steps,
                                    unstable=unstable)
