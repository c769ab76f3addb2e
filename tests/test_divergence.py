"""A learner that diverges stops the run with one clear error before the optimiser step writes
NaN into the weights; the last epoch's checkpoint stays loadable."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from msvf_rl.api import compose_config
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
    assert msg.startswith("epoch 7: the update diverged (x=nan); run/checkpoint.pt holds epoch 6. resume= would "
                          "repeat it")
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


def _update_and_batch(cap):
    """The PPO update (make_update) of the box3d MSVF run kept under tests/data, with
    ppo.max_importance_ratio=``cap``, and a batch of 64 states with actions sampled by its actor
    and a positive advantage."""
    from omegaconf import OmegaConf
    from tensordict import TensorDict

    from msvf_rl.build import build_models
    from msvf_rl.training import run_files
    from msvf_rl.training.checkpoint import load_resume_state
    from msvf_rl.training.config import TrainConfig
    from msvf_rl.training.ppo import make_update

    run = Path(__file__).resolve().parent / "data/old_critic_run"
    cfg = OmegaConf.merge(OmegaConf.structured(TrainConfig), run_files.load_run_config(run))
    cfg.ppo.max_importance_ratio = cap
    info = load_resume_state(run)["info"]
    torch.manual_seed(0)
    actor, critic, value_norm = build_models(cfg, info)
    u = make_update(cfg, info, actor, critic, value_norm)
    n = 64
    pose = torch.cat([torch.randn(n, 3) * 0.2, torch.nn.functional.normalize(torch.randn(n, 4), dim=-1)], -1)
    batch = TensorDict({"pose": pose, "x_hat": torch.randn(n, 6) * 0.2}, [n])
    with torch.no_grad():
        batch = actor(batch)
    batch["advantage"] = torch.rand(n, 1) + 0.1
    batch["value_target"] = torch.randn(n, 1)
    return u, actor, batch.detach()


def test_max_importance_ratio_keeps_an_overflowing_ratio_finite():
    """One sample whose log-ratio is 200 (exp overflows float32) with a positive advantage: the
    clipped objective is finite, yet its gradient is NaN (0 * inf through exp) without a cap, as
    in the prior-arm run that stopped at epoch 48. With ppo.max_importance_ratio=100 the gradient
    is finite; on a batch whose ratios all stay below the cap, loss and gradient are exactly those
    without it (the cap changes nothing else)."""

    def loss_and_grad(cap, shift):
        u, actor, batch = _update_and_batch(cap)
        batch["action_log_prob"][0] -= shift  # the behaviour policy gave sample 0 e^-shift less mass
        losses = u.loss(batch)
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        actor.zero_grad()
        total.backward()
        return total.detach(), torch.cat([p.grad.flatten() for p in actor.parameters() if p.grad is not None])

    loss, g = loss_and_grad(None, 200.0)
    assert torch.isfinite(loss) and not torch.isfinite(g).all()
    loss, g = loss_and_grad(100.0, 200.0)
    assert torch.isfinite(loss) and torch.isfinite(g).all() and g.abs().sum() > 0
    (l0, g0), (l1, g1) = loss_and_grad(None, 2.0), loss_and_grad(100.0, 2.0)
    assert torch.equal(l0, l1) and torch.equal(g0, g1)


def _tiny_cfg(*overrides: str):
    """The composed training config of TINY (one thread) with ``overrides``, for ppo.train in-process."""
    return compose_config([*TINY, "threads=1", *overrides])


@pytest.mark.parametrize("target_kl, kl_after, expected", [(None, 3, 20), (0.5, 3, 3), (0.5, 0, 1), (2.0, 3, 20)])
def test_target_kl_stops_the_epochs_update_at_the_first_minibatch_past_it(target_kl, kl_after, expected,
                                                                          tmp_path, monkeypatch):
    """ppo.target_kl: the update stops at the first minibatch whose kl_approx passes the target,
    before that minibatch's step; the first step is always taken. The loss reports KL 0 for its
    first ``kl_after`` calls and 1.0 after that; 2 mini-epochs x 10 minibatches = 20 steps at most.
    metrics.csv gains the steps taken as ``updates`` only where target_kl is set (the header of
    existing runs stays as it was)."""
    import csv

    from msvf_rl.training import ppo

    calls = []
    real_forward = ppo.InsertionPPOLoss.forward

    def scripted_kl(self, tensordict):
        out = real_forward(self, tensordict)
        out.set("kl_approx", torch.tensor(0.0 if len(calls) < kl_after else 1.0))
        calls.append(1)
        return out

    monkeypatch.setattr(ppo.InsertionPPOLoss, "forward", scripted_kl)
    overrides = ["ppo.mini_epochs=2", "ppo.minibatch_size=10", "epochs=1"]
    if target_kl is not None:
        overrides.append(f"ppo.target_kl={target_kl}")
    ppo.train(_tiny_cfg(*overrides), tmp_path)
    with open(tmp_path / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    if target_kl is None:
        assert "updates" not in rows[0] and len(calls) == expected
    else:
        # the minibatch that passed the target was evaluated, not stepped on
        assert int(rows[0]["updates"]) == expected
        assert len(calls) == expected + (expected < 20)


def test_critic_warmup_epochs_leave_the_actor_as_it_started(tmp_path, monkeypatch):
    """ppo.critic_warmup_epochs=1: in epoch 1 the critic learns and the actor (its residual, its
    nominal, its std) stays bit-identical; from epoch 2 both learn."""
    from msvf_rl.training import ppo

    changed = []
    real_update = ppo.update

    def watched(u, data, **kw):
        before = [{k: v.clone() for k, v in m.state_dict().items()} for m in (u.actor, u.critic)]
        out = real_update(u, data, **kw)
        changed.append(tuple(any(not torch.equal(b[k], v) for k, v in m.state_dict().items())
                             for b, m in zip(before, (u.actor, u.critic))))
        return out

    monkeypatch.setattr(ppo, "update", watched)
    ppo.train(_tiny_cfg("policy=msvf_residual", "epochs=3", "ppo.critic_warmup_epochs=1"), tmp_path)
    assert changed == [(False, True), (True, True), (True, True)]
