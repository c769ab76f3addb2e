"""A training run's checkpoint: what it holds, how it is written, and how a resume restores it.

``checkpoint.pt`` (written after every epoch, atomically) holds the networks, the optimiser,
the value normaliser (inside the critic), the torch RNG, the physics state of every env and
the collector's current observation, so that a resumed run continues bit for bit where the
checkpoint was written (tests/test_training_cli.py kills and resumes a run to check it).
``policy/epoch_N.pt`` snapshots hold the actor and the task info only.

Two things here go past TorchRL's public API, because it has no equivalent:
``Collector.state_dict`` does not hold the observation the next rollout starts from (its
``load_state_dict`` starts fresh trajectories), so the collector's ``_carrier`` is read and
written here; and ``ParallelEnv.state_dict`` holds the transforms' state, not the workers'
physics, so each worker's ``InsertionEnv.get_runtime_state`` is saved instead.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import torch
from torchrl.envs import ParallelEnv, TransformedEnv

from msvf_rl.training.run_files import CheckpointError, atomic_torch_save, load_checkpoint

CHECKPOINT_FORMAT = "msvf_rl.train/1"

# Critic parameters of checkpoints written while the critic was msvf_rl's MLPResidual
# (``module.net.net.<i>``); it is torchrl.modules.MLP since (``module.net.<i>``).
_OLD_CRITIC_KEY = re.compile(r"^module\.net\.net\.(\d+)\.")


def runtime_state(env) -> dict | None:
    """The physics state of the env, for exact resume (``restore_runtime_state``)."""
    from msvf_rl.envs.torchrl_env import InsertionEnv

    base = _unwrapped(env)
    if isinstance(base, ParallelEnv):
        # A ParallelEnv forwards method calls to its workers and returns their results in order.
        return {"workers": base.get_runtime_state()}
    return base.get_runtime_state() if isinstance(base, InsertionEnv) else None


def restore_runtime_state(env, state: dict) -> None:
    # Every worker receives the whole list and takes its own part (InsertionEnv.set_runtime_state).
    _unwrapped(env).set_runtime_state(state["workers"] if "workers" in state else state)


def _unwrapped(env):
    """make_env's TransformedEnv -> its InsertionEnv; a ParallelEnv of them (build_env with
    workers) stays: it forwards the runtime-state calls to its workers."""
    return env.base_env if isinstance(env, TransformedEnv) else env


def critic_state(state: dict) -> dict:
    """A checkpoint's critic state dict with the parameter names of today's critic."""
    return {_OLD_CRITIC_KEY.sub(r"module.net.\1.", k): v for k, v in state.items()}


def save_snapshot(run_dir: Path, epoch: int, actor, info: dict) -> None:
    """``policy/epoch_<epoch>.pt``: the actor and the task info (what evaluation loads)."""
    atomic_torch_save({"format": CHECKPOINT_FORMAT, "epoch": epoch, "actor": actor.state_dict(), "info": info},
                      Path(run_dir) / "policy" / f"epoch_{epoch}.pt")


def save_checkpoint(run_dir: Path, *, epoch: int, frames: int, elapsed: float, actor, env, collector, info: dict,
                    **learner) -> None:
    """``checkpoint.pt``: everything a resume needs (module docstring). ``learner``: the
    algorithm's own state, as state dicts and plain values (PPO: ``critic``, ``optim``; SAC:
    ``algo``, ``loss``, ``optim``, ``updates``)."""
    atomic_torch_save(
        {
            "format": CHECKPOINT_FORMAT,
            "epoch": epoch,
            "frames": frames,
            "elapsed": elapsed,
            "actor": actor.state_dict(),
            **learner,
            "env_runtime": runtime_state(env),
            "carrier": collector._carrier.clone(),
            "torch_rng": torch.get_rng_state(),
            "info": info,
        },
        Path(run_dir) / "checkpoint.pt",
    )


def load_resume_state(run_dir: Path) -> dict:
    state = load_checkpoint(Path(run_dir) / "checkpoint.pt", required=("format", "epoch", "actor", "env_runtime"))
    if state["format"] != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint format {state['format']!r} is not {CHECKPOINT_FORMAT!r}")
    return state


def restore_weights(resume_state: dict, actor, critic, optim) -> tuple[int, int, float]:
    """Load networks and optimiser; returns ``(epoch, frames, elapsed)`` to continue from."""
    actor.load_state_dict(resume_state["actor"])
    critic.load_state_dict(critic_state(resume_state["critic"]))
    optim.load_state_dict(resume_state["optim"])
    return resume_state["epoch"], resume_state["frames"], resume_state["elapsed"]


def restore_collection(resume_state: dict, env, collector) -> None:
    """After the collector was built (it reset the envs): put back the episodes in flight, the
    observation they were at, and the RNG."""
    if resume_state["env_runtime"] is not None:
        restore_runtime_state(env, resume_state["env_runtime"])
        collector._carrier = resume_state["carrier"].to(collector._carrier.device)
    else:
        # Checkpoints of multi-worker runs written before their env state was saved.
        warnings.warn("this checkpoint holds no env state: the resumed run restarts the episodes "
                      "that were in flight")
    torch.set_rng_state(resume_state["torch_rng"])
