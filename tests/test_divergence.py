"""A learner that diverges stops the run with one clear error before the optimiser step writes
NaN into the weights; the last epoch's checkpoint stays loadable."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from msvf_rl.training.divergence import TrainingDiverged, check_finite, diverged_in_epoch

REPO = Path(__file__).resolve().parents[1]
TINY = ["env=box2d", "policy=mlp", "num_envs=4", "ppo.horizon=25", "ppo.mini_epochs=1", "ppo.minibatch_size=50",
        "eval_episodes=0", "tensorboard=false", "progress=false"]


def test_check_finite_names_what_diverged_and_ignores_finite_metrics():
    check_finite({"loss_objective": torch.tensor(1.0), "kl_approx": torch.tensor(float("nan"))},
                 {"grad_norm_actor": torch.tensor(3.0)})  # a NaN diagnostic alone is not a divergence
    with pytest.raises(TrainingDiverged, match=r"\(grad_norm_critic=inf, loss_objective=nan\)"):
        check_finite({"loss_objective": torch.tensor(float("nan"), requires_grad=True)},
                     {"grad_norm_critic": torch.tensor(float("inf"))})
    msg = str(diverged_in_epoch(TrainingDiverged("the update diverged (x=nan)"), 7, Path("run")))
    assert msg.startswith("epoch 7: the update diverged (x=nan); run/checkpoint.pt holds epoch 6.")
    assert "nothing to resume" in str(diverged_in_epoch(TrainingDiverged("d"), 1, Path("run")))


def test_a_diverging_run_stops_with_one_error_and_writes_no_nan_checkpoint(tmp_path):
    """An absurd step (lr 1e12) makes the first update non-finite: the command says so in one
    line (exit 1, no traceback) and no checkpoint with NaN weights is written."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "msvf_rl.train", *TINY, "ppo.lr_actor=1e12", "epochs=3", f"hydra.run.dir={run}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO, timeout=900)
    assert proc.returncode == 1, proc.stderr[-3000:]
    line = [ln for ln in proc.stderr.splitlines() if ln.startswith("msvf_rl.train: error:")]
    assert len(line) == 1 and "epoch 1: the update diverged (" in line[0] and "nothing to resume" in line[0]
    assert "Traceback" not in proc.stderr
    assert not (run / "checkpoint.pt").exists() and not list((run / "policy").glob("*.pt"))
