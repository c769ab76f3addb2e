"""A learner that diverged: a non-finite loss or gradient stops the run with one clear error,
before the optimiser step writes NaN into the weights (the last epoch's checkpoint is intact)."""

from __future__ import annotations

import math
from pathlib import Path

import torch

__all__ = ["TrainingDiverged", "check_finite", "diverged_in_epoch"]


class TrainingDiverged(RuntimeError):
    """A non-finite loss or gradient norm in an update."""


def check_finite(losses: dict, grad_norms: dict[str, torch.Tensor]) -> None:
    """Raise :class:`TrainingDiverged` naming the non-finite losses / gradient norms."""
    values = {k: float(torch.as_tensor(v).detach()) for k, v in {**losses, **grad_norms}.items()
              if k.startswith("loss_") or k in grad_norms}
    bad = {k: v for k, v in values.items() if not math.isfinite(v)}
    if bad:
        shown = ", ".join(f"{k}={v}" for k, v in sorted(bad.items()))
        raise TrainingDiverged(f"the update diverged ({shown})")


def diverged_in_epoch(exc: TrainingDiverged, epoch: int, run_dir) -> TrainingDiverged:
    """``exc`` with where it happened and what is kept: the run's checkpoint of the epoch before."""
    kept = (f"{Path(run_dir) / 'checkpoint.pt'} holds epoch {epoch - 1}" if epoch > 1
            else "no epoch had finished, there is nothing to resume")
    again = (" resume= would repeat it (a resumed run replays the same updates, and keeps its options):"
             " train a new run with a change." if epoch > 1 else "")
    return TrainingDiverged(f"epoch {epoch}: {exc}; {kept}.{again} A policy that already inserts is usually started "
                            "with too little noise for the update's step (policy.log_std_init: benchmarks/prior_noise.py; ppo.lr_actor; "
                            "ppo.max_importance_ratio=100 where the losses are finite and a gradient is not)")
