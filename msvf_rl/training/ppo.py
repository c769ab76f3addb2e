"""PPO for residual policies with stable priors, read top to bottom.

``train(cfg, run_dir)`` builds, in this order: environment, models, loss and advantage,
optimiser, collector, logs (``make_*`` below); then runs a plain loop (``train_epoch``):
collect -> one update (q -> -q duplication, GAE, mini-epochs of ClipPPOLoss + MSVF fix-center
loss) -> metrics row -> snapshot and evaluation -> checkpoint -> log.

Settings follow thesis appendix A (see conf/ppo/thesis.yaml). Resuming restores networks,
optimisers, value normaliser, RNGs, the physics state of every environment and the collector's
current observation (``msvf_rl.training.checkpoint``), so a resumed run continues exactly
where the checkpoint was written.
"""

from __future__ import annotations

import json
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn
from torchrl.collectors import Collector
from torchrl.objectives import ClipPPOLoss, group_optimizers
from torchrl.objectives.value import GAE

from msvf_rl import registry
from msvf_rl.build import build_env, build_models, env_info
from msvf_rl.envs.transforms import QuaternionSignDuplication
from msvf_rl.modules import find_msvf, prior_diagnostics
from msvf_rl.training.divergence import TrainingDiverged, check_finite, diverged_in_epoch
from msvf_rl.training.config import ConfigError, check_minibatch
from msvf_rl.training.checkpoint import (load_resume_state, restore_collection, restore_weights, save_checkpoint,
                                         save_snapshot)
from msvf_rl.training.evaluation import run_episodes
from msvf_rl.training.interrupts import deferred_interrupt
from msvf_rl.training.logs import RunLogs
from msvf_rl.training.pretrain import init_from_prior
from msvf_rl.training.run_files import atomic_write_text, is_snapshot_epoch

__all__ = ["InsertionPPOLoss", "episode_metrics", "load_resume_state", "quick_evaluate", "train"]

# Seed of the quick evaluation at snapshot epochs, offset from the training seed.
EVAL_SEED_OFFSET = 1_000_003


# ----------------------------------------------------------------------------- loss
class InsertionPPOLoss(ClipPPOLoss):
    """ClipPPOLoss with (1) the critic regressing normalised returns and (2) the MSVF
    fix-center loss (thesis 4.2.2) as an extra ``loss_fix_center`` term."""

    def __init__(self, actor, critic, value_norm=None, msvf=None, fix_center_coef=1.0, **kwargs):
        super().__init__(actor, critic, functional=False, **kwargs)
        self._value_norm = value_norm
        self._msvf = msvf
        self.fix_center_coef = fix_center_coef

    def _critic_loss_inputs(self, target_return, state_value, old_state_value):
        vn = self._value_norm
        if vn is None:
            return target_return, state_value, old_state_value
        # Statistics are updated once per epoch by the trainer, not per minibatch.
        norm = lambda v: None if v is None else vn.normalize(v)  # noqa: E731
        return norm(target_return.detach()), norm(state_value), norm(old_state_value)

    def forward(self, tensordict):
        out = super().forward(tensordict)
        if self._msvf is not None and self.fix_center_coef > 0:
            out.set("loss_fix_center", self.fix_center_coef * self._msvf.fix_center_loss())
        return out


def recompute_log_prob(actor, data, key: str) -> None:
    """Log-probs of the collected actions under the current (pre-update) policy. Needed for
    the q -> -q copies, whose observations the behaviour policy never saw."""
    with torch.no_grad():
        dist = actor.get_dist(data)
        data.set(key, dist.log_prob(data.get("action")))


# ----------------------------------------------------------------------------- episode metrics
def episode_metrics(data, max_steps: int) -> dict:
    """Success rate and steps-to-insert of the episodes that ended in this batch."""
    done = data.get(("next", "done")).reshape(-1)
    if not done.any():
        return dict(episodes=0, success=float("nan"), steps=float("nan"), unstable=0)
    succ = data.get(("next", "success")).reshape(-1)[done]
    count = data.get(("next", "step_count")).reshape(-1)[done].to(torch.float32)
    steps = torch.where(succ, count, torch.full_like(count, float(max_steps)))
    unstable = int(data.get(("next", "unstable")).reshape(-1)[done].sum()) if ("next", "unstable") in data.keys(True) else 0
    return dict(episodes=int(done.sum()), success=float(succ.float().mean()), steps=float(steps.mean()), unstable=unstable)


def quick_evaluate(cfg, actor, info, seed: int, episodes: int, epoch: int | None = None) -> dict:
    """Stochastic evaluation on a separate env; RNG-isolated so it never changes the training
    stream (a resumed run stays identical whether or not it evaluated). With ``cfg.progress``
    it shows its own bar: on a Franka task it can take longer than the training epochs."""
    n = min(cfg.num_envs, episodes)
    env = build_env(cfg, num_envs=n, seed=seed)
    desc = "evaluation" if epoch is None else f"evaluation @{epoch}"
    try:
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            stats = run_episodes(env, actor, episodes, deterministic=False, max_steps=info["max_steps"],
                                 progress=desc if cfg.progress else None)
    finally:
        env.close()
    return stats.to_dict()


# ----------------------------------------------------------------------------- setup, in order
def configure_torch(cfg) -> torch.device:
    """Threads, the seed, and the torch device of ``device=`` (validate_config has checked
    that cuda is there)."""
    if cfg.threads > 0:  # 0: torch's default (TrainConfig.threads)
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    if cfg.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(cfg.device)


def make_env(cfg):
    """The training env and its task info (read from a one-env probe when it runs in workers)."""
    env = build_env(cfg, num_envs=cfg.num_envs, seed=cfg.seed, workers=cfg.env.workers)
    probe = env if cfg.env.workers == 1 else build_env(cfg, num_envs=1, seed=cfg.seed)
    info = env_info(probe)
    if probe is not env:
        probe.close()
    return env, info


def close_collection(collector, env) -> None:
    """Shut the collector and the env down, after an error too: the live worker processes of
    a ``ParallelEnv`` (``env.workers > 1``) would otherwise keep the process from exiting."""
    try:
        collector.shutdown()
    finally:
        env.close(raise_if_closed=False)  # the collector may have closed it already


def make_models(cfg, info: dict, run_dir: Path, fresh: bool, device: torch.device):
    """Actor, critic, value normaliser; a fresh run may start from a prior fitted to
    demonstrations (``policy.nominal_init``/``bc_init``; what was done goes to prior_init.json)."""
    actor, critic, value_norm = build_models(cfg, info)
    if fresh:
        prior = init_from_prior(cfg, actor, info)
        if prior:
            atomic_write_text(run_dir / "prior_init.json", json.dumps(prior, indent=2))
    return actor.to(device), critic.to(device), value_norm


@dataclass
class Update:
    """What one PPO update needs besides the batch."""

    cfg: object
    actor: nn.Module
    critic: nn.Module
    value_norm: nn.Module | None
    loss: InsertionPPOLoss
    gae: GAE
    duplicate: QuaternionSignDuplication | None
    optim: torch.optim.Optimizer


def make_update(cfg, info: dict, actor, critic, value_norm) -> Update:
    """Loss and advantage, the q -> -q duplication, and one Adam over the actor's and the
    critic's parameter groups with their own learning rates (thesis appendix A)."""
    loss = InsertionPPOLoss(
        actor, critic, value_norm=value_norm, msvf=find_msvf(actor), fix_center_coef=cfg.ppo.fix_center_coef,
        clip_epsilon=cfg.ppo.clip_epsilon, entropy_coeff=cfg.ppo.entropy_coef, critic_coeff=cfg.ppo.critic_coef,
        normalize_advantage=cfg.ppo.normalize_advantage, loss_critic_type="l2",
        max_importance_ratio=cfg.ppo.get("max_importance_ratio"),  # absent in older runs' configs: none
    )
    # deactivate_vmap: the modules check their input for NaN rows (data-dependent control flow).
    gae = GAE(gamma=cfg.ppo.gamma, lmbda=cfg.ppo.gae_lambda, value_network=critic, average_gae=False,
              deactivate_vmap=True)
    duplicate = (QuaternionSignDuplication(pose_key="pose", quat_slice=slice(3, 7))
                 if cfg.ppo.quaternion_duplication and info["has_quaternion"] else None)
    opt_actor = torch.optim.Adam(actor.parameters(), lr=cfg.ppo.lr_actor, weight_decay=cfg.ppo.weight_decay)
    opt_critic = torch.optim.Adam(critic.parameters(), lr=cfg.ppo.lr_critic, weight_decay=cfg.ppo.weight_decay)
    # One Adam over both param groups (its state, not the two inputs', is what steps).
    optim = group_optimizers(opt_actor, opt_critic)
    return Update(cfg, actor, critic, value_norm, loss, gae, duplicate, optim)


def make_collector(cfg, env, actor, device: torch.device, resume_state: dict | None) -> Collector:
    """The collector of ``num_envs * horizon`` frames per batch; on resume, it continues the
    episodes in flight (built after the weights are loaded: it starts from the trained policy)."""
    # The policy is memoryless: it needs none of the transforms (InitTracker) TorchRL may add.
    collector = Collector(env, actor, frames_per_batch=cfg.num_envs * cfg.ppo.horizon, total_frames=-1,
                          device=device, auto_register_policy_transforms=False)
    if resume_state is not None:
        restore_collection(resume_state, env, collector)
    return collector


# ----------------------------------------------------------------------------- one epoch
def update(u: Update, data, actor_learns: bool = True):
    """One PPO update on the batch: duplication, GAE, value statistics, then ``mini_epochs``
    passes of shuffled minibatches (fewer with ``ppo.target_kl``). Returns the batch as trained
    on (duplicated where asked) and ClipPPOLoss's outputs averaged over the minibatches stepped
    on, with their number (``updates``) where ``ppo.target_kl`` is set. ``actor_learns`` False
    (``ppo.critic_warmup_epochs``): only the critic's loss is stepped."""
    if u.duplicate is not None:
        data = u.duplicate(data)
        recompute_log_prob(u.actor, data, u.loss.tensor_keys.sample_log_prob)
    with torch.no_grad():
        u.gae(data)
    if u.value_norm is not None:
        u.value_norm.update(data.get("value_target").reshape(-1, 1))
    flat = data.reshape(-1)
    target_kl = u.cfg.ppo.get("target_kl")  # absent in older runs' configs: none
    sums: dict[str, float] = {}
    n_updates = 0
    stop = False
    for _ in range(u.cfg.ppo.mini_epochs):
        for idx in torch.randperm(flat.numel(), device=flat.device).split(u.cfg.ppo.minibatch_size):
            losses = u.loss(flat[idx])
            # The first step is always taken: on fresh data the KL is 0 up to rounding.
            if target_kl is not None and n_updates and float(losses["kl_approx"]) > target_kl:
                stop = True
                break
            total = sum(v for k, v in losses.items() if k.startswith("loss_") and (actor_learns or k == "loss_critic"))
            u.optim.zero_grad()
            total.backward()
            norms = {"grad_norm_actor": nn.utils.clip_grad_norm_(list(u.actor.parameters()), u.cfg.ppo.max_grad_norm),
                     "grad_norm_critic": nn.utils.clip_grad_norm_(list(u.critic.parameters()), u.cfg.ppo.max_grad_norm)}
            check_finite(losses, norms)  # before the step: the weights stay finite
            u.optim.step()
            for k, v in losses.items():
                if k.startswith("loss_") or k in ("entropy", "kl_approx", "clip_fraction"):
                    sums[k] = sums.get(k, 0.0) + float(v.detach())
            n_updates += 1
        if stop:
            break
    out = {k: v / n_updates for k, v in sums.items()}
    if target_kl is not None:
        out["updates"] = n_updates
    return data, out


def _mean_log_std(actor) -> float:
    vals = [p.detach().mean() for n, p in actor.named_parameters() if n.endswith("log_std")]
    return float(vals[0]) if vals else float("nan")


def prior_metrics(actor, x_hat, info: dict) -> dict:
    """The nominal's diagnostics on the epoch's states, measured after the update (the prior
    the epoch's snapshot would hold), and the MSVF's center error."""
    row = {} if x_hat is None else prior_diagnostics(actor, x_hat, info["command_limits"])
    msvf = find_msvf(actor)
    if msvf is not None:
        with torch.no_grad():
            row["center_error"] = float(msvf.diffeo(torch.zeros(1, msvf.dim)).norm())
    return row


def snapshot_and_evaluate(cfg, run_dir: Path, epoch: int, actor, info: dict) -> dict:
    """At snapshot epochs: ``policy/epoch_N.pt`` and, with ``eval_episodes``, the quick
    evaluation (``eval/train_epoch_N.json``); returns the row's eval columns."""
    if not is_snapshot_epoch(cfg, epoch):
        return {}
    save_snapshot(run_dir, epoch, actor, info)
    if cfg.eval_episodes == 0:
        return {}
    ev = quick_evaluate(cfg, actor, info, seed=cfg.seed + EVAL_SEED_OFFSET, episodes=cfg.eval_episodes, epoch=epoch)
    atomic_write_text(run_dir / "eval" / f"train_epoch_{epoch}.json", json.dumps({"epoch": epoch, **ev}, indent=2))
    return {"eval_success": ev["success_rate"], "eval_steps": ev["mean_steps"]}


@dataclass
class Progress:
    """Where the run is: epochs done, frames collected, training seconds (checkpointed)."""

    epoch: int = 0
    frames: int = 0
    elapsed: float = 0.0


def train_epoch(u: Update, batches, progress: Progress, info: dict) -> tuple[dict, dict]:
    """Collect one batch and update on it; returns the epoch's metrics row (without the
    evaluation columns) and its finished episodes' figures."""
    t0 = time.perf_counter()
    data = next(batches)
    data = data.reshape(-1, data.shape[-1])  # [envs, time], also for ParallelEnv's [W, n, T]
    t_collect = time.perf_counter() - t0
    progress.frames += data.numel()
    ep = episode_metrics(data, info["max_steps"])
    x_hat = data.get("x_hat") if registry.method(u.cfg.policy.method).nominal is not None else None
    data, losses = update(u, data, actor_learns=progress.epoch >= u.cfg.ppo.get("critic_warmup_epochs", 0))
    progress.elapsed += time.perf_counter() - t0
    row = dict(
        epoch=progress.epoch + 1, frames=progress.frames, success=ep["success"], steps=ep["steps"],
        episodes=ep["episodes"], unstable=ep["unstable"], reward=float(data.get(("next", "reward")).mean()),
        **losses, log_std=_mean_log_std(u.actor), fps=data.numel() / max(time.perf_counter() - t0, 1e-9),
        collect_s=t_collect, wall_s=progress.elapsed,
    )
    row.update(prior_metrics(u.actor, x_hat, info))
    return row, ep


# ----------------------------------------------------------------------------- the run
def train(cfg, run_dir: Path, resume_state: dict | None = None, stop_after_epochs: int | None = None) -> dict:
    """Train with PPO; returns the last epoch's metrics row. ``resume_state`` is a loaded
    checkpoint of this run (``load_resume_state``). ``stop_after_epochs`` ends the call early
    (tests use it to simulate an interruption)."""
    run_dir = Path(run_dir)
    device = configure_torch(cfg)
    env, info = make_env(cfg)
    if resume_state is None:  # (python -m msvf_rl.train checked it before the run dir; a run resumes as it trained)
        try:
            check_minibatch(cfg, info["has_quaternion"])
        except ConfigError:
            env.close()
            raise
    actor, critic, value_norm = make_models(cfg, info, run_dir, fresh=resume_state is None, device=device)
    u = make_update(cfg, info, actor, critic, value_norm)
    progress = Progress(*restore_weights(resume_state, actor, critic, u.optim)) if resume_state else Progress()
    collector = make_collector(cfg, env, actor, device, resume_state)
    logs = RunLogs(cfg, run_dir, progress.epoch, resumed=resume_state is not None)
    end_epoch = cfg.epochs if stop_after_epochs is None else min(cfg.epochs, progress.epoch + stop_after_epochs)
    batches, row = iter(collector), {}
    # try/finally: an interrupted run (Ctrl-C) still ends its bar and flushes its logs; the
    # checkpoint of the last finished epoch is on disk already (train.py says how to resume).
    # Ctrl-C raises at once; the flag re-raises at the next epoch if a finaliser swallowed it.
    try:
        with deferred_interrupt((signal.SIGINT,), raise_at_once=True) as ctrl_c:
            while progress.epoch < end_epoch:
                ctrl_c.check()
                try:
                    row, ep = train_epoch(u, batches, progress, info)
                except TrainingDiverged as exc:
                    raise diverged_in_epoch(exc, progress.epoch + 1, run_dir) from exc
                collector.update_policy_weights_()
                progress.epoch += 1
                # Checkpoint before anything else can fail, so a kill loses at most this epoch.
                row.update(snapshot_and_evaluate(cfg, run_dir, progress.epoch, actor, info))
                logs.csv.write(row)
                save_checkpoint(run_dir, epoch=progress.epoch, frames=progress.frames, elapsed=progress.elapsed,
                                actor=actor, env=env, collector=collector, info=info,
                                critic=critic.state_dict(), optim=u.optim.state_dict())
                logs.scalars(row, progress.epoch, ep)
    finally:
        logs.close()
        close_collection(collector, env)
    return row
