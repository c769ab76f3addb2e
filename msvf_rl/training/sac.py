"""Soft actor-critic for residual policies with stable priors, read top to bottom.

``train(cfg, run_dir)`` builds, in this order: environment, actor (the PPO actor: nominal +
residual mean, state-independent Normal), Q-networks, loss and target updater, optimisers,
replay buffer (and demonstrations), collector, logs; then runs a plain loop
(``train_epoch``): collect ``num_envs * sac.horizon`` frames -> n-step returns -> replay buffer -> ``utd_ratio * frames`` updates of ``SACLoss`` (+ the MSVF
fix-center loss) with soft target updates -> metrics row -> snapshot and evaluation ->
checkpoint -> log.

The actor is exactly the one PPO trains (``msvf_rl.build.build_models``), so ``evaluate``,
``record``, ``report``, ``export`` and the API load a SAC run as they load a PPO run. Its
Normal is not squashed: the env scales the command into its norm limits, as for PPO, and the
Q-networks see the action as sampled.

Exact resume: besides what a PPO checkpoint holds (networks, optimisers, RNG, physics state
of every env, the collector's observation), each epoch's transitions are written to
``replay/epoch_N.pt`` before the checkpoint; a resume refills the buffer from them in order,
which rebuilds its storage and write cursor exactly (the sampler draws from torch's global
RNG, which the checkpoint holds). tests/test_sac.py kills and resumes a run to check it.
"""

from __future__ import annotations

import math
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate, ValueEstimators

from msvf_rl import registry
from msvf_rl.build import _in_dim, policy_keys
from msvf_rl.modules import CommandLimit, find_msvf
from msvf_rl.training.checkpoint import restore_collection, save_checkpoint
from msvf_rl.training.config import ConfigError
from msvf_rl.training.divergence import TrainingDiverged, check_finite, diverged_in_epoch
from msvf_rl.training.interrupts import deferred_interrupt
from msvf_rl.training.logs import SAC_LOSS_COLUMNS, RunLogs
from msvf_rl.training.ppo import (Progress, _mean_log_std, close_collection, configure_torch, episode_metrics,
                                  make_env, make_models, prior_metrics, snapshot_and_evaluate)
from msvf_rl.training.run_files import (REPLAY_DIR, CheckpointError, atomic_torch_save, missing_replay,
                                       replay_chunks)

__all__ = ["InsertionSACLoss", "make_qvalue", "replay_keys", "target_entropy", "train"]


# ----------------------------------------------------------------------------- loss
class InsertionSACLoss(SACLoss):
    """TorchRL's ``SACLoss`` with (1) a per-sample discount read from the batch's ``gamma``
    (``n_step`` writes ``gamma ** k``, k the sample's actual look-ahead, shorter where an
    episode or the collected batch ends) and (2) the MSVF fix-center loss (thesis 4.2.2) as
    ``loss_fix_center``."""

    def __init__(self, actor, qvalue, msvf=None, fix_center_coef: float = 0.0, **kwargs):
        super().__init__(actor, qvalue, **kwargs)
        self._msvf = msvf
        self.fix_center_coef = fix_center_coef

    def forward(self, tensordict):
        est = self.value_estimator
        scalar_gamma = est.gamma
        # TD0Estimator multiplies the next value by its ``gamma`` buffer; a [B, 1] tensor
        # broadcasts against the [B, 1] values. Put back the scalar before anything can fail.
        est.gamma = tensordict.get("gamma").to(scalar_gamma.dtype)
        try:
            out = super().forward(tensordict)
        finally:
            est.gamma = scalar_gamma
        if self._msvf is not None and self.fix_center_coef > 0:
            out.set("loss_fix_center", self.fix_center_coef * self._msvf.fix_center_loss())
        return out


def make_qvalue(cfg, info: dict) -> ValueOperator:
    """Q(observation, action): an MLP with LayerNorm after every hidden layer (stabilises
    the critic at high update-to-data ratios) on the residual's observation and the action."""
    keys = policy_keys(cfg)
    in_dim = _in_dim(info, keys) + info["command_dim"] + info["gain_dim"]
    net = MLP(in_features=in_dim, out_features=1, num_cells=list(cfg.sac.q_hidden), activation_class=nn.ReLU,
              norm_class=nn.LayerNorm, norm_kwargs=[{"normalized_shape": int(h)} for h in cfg.sac.q_hidden])
    return ValueOperator(net, in_keys=[*keys, "action"], out_keys=["state_action_value"])


def action_half_widths(info: dict) -> torch.Tensor:
    """Per action dimension, the half-width of what the env executes: the linear / angular
    norm limit for the command, 1 for the gains (mapped from [-1, 1])."""
    n_lin = CommandLimit(info["manifold"], info["command_limits"]).n_lin
    lin, ang = info["command_limits"]
    widths = [lin] * n_lin + [ang] * (info["command_dim"] - n_lin) + [1.0] * info["gain_dim"]
    return torch.tensor(widths, dtype=torch.float32)


def target_entropy(cfg, info: dict) -> float:
    """``sac.target_entropy``, or by default SAC's usual ``-action_dim`` for actions scaled to
    [-1, 1], in the env's units: ``-action_dim + sum(log half-width)`` (a Gaussian's entropy
    shifts by ``log c`` when its variable is scaled by ``c``)."""
    if cfg.sac.target_entropy is not None:
        return float(cfg.sac.target_entropy)
    widths = action_half_widths(info)
    return float(-widths.numel() + widths.log().sum())


@dataclass
class Update:
    """What the SAC updates need besides the batch."""

    cfg: object
    actor: nn.Module
    loss: InsertionSACLoss
    target: SoftUpdate
    optim: dict[str, torch.optim.Optimizer]
    updates: int = 0


def make_update(cfg, info: dict, actor) -> Update:
    loss = InsertionSACLoss(
        actor, make_qvalue(cfg, info), msvf=find_msvf(actor), fix_center_coef=cfg.sac.fix_center_coef,
        num_qvalue_nets=2, loss_function="l2", alpha_init=cfg.sac.alpha_init, target_entropy=target_entropy(cfg, info),
        delay_qvalue=True,
    )
    # TD(0) on the n-step transitions; the per-sample discount comes from the batch (loss docstring).
    loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.sac.gamma)
    target = SoftUpdate(loss, tau=cfg.sac.tau)
    optim = {
        "actor": torch.optim.Adam([p for p in loss.actor_network_params.values(True, True) if p.requires_grad],
                                  lr=cfg.sac.lr_actor),
        "critic": torch.optim.Adam(list(loss.qvalue_network_params.values(True, True)), lr=cfg.sac.lr_critic),
        "alpha": torch.optim.Adam([loss.log_alpha], lr=cfg.sac.lr_alpha),
    }
    return Update(cfg, actor, loss, target, optim)


# ----------------------------------------------------------------------------- replay
def replay_keys(cfg) -> list:
    """What a transition keeps: the actor's and the Q-networks' inputs now and next, the
    action, reward, done flags and the sample's discount (``gamma``)."""
    obs = ["x_hat", *policy_keys(cfg)] if registry.method(cfg.policy.method).nominal is not None else list(policy_keys(cfg))
    obs = list(dict.fromkeys(obs))
    return [*obs, "action", "gamma", *[("next", k) for k in obs], ("next", "reward"), ("next", "done"),
            ("next", "terminated"), ("next", "truncated")]


def make_buffer(cfg, run_dir: Path, batch_size: int) -> TensorDictReplayBuffer:
    if cfg.sac.storage == "memmap":
        storage = LazyMemmapStorage(cfg.sac.buffer_size, scratch_dir=Path(run_dir) / "replay_memmap", existsok=True)
    else:
        storage = LazyTensorStorage(cfg.sac.buffer_size)
    # The default sampler draws uniformly with torch's global RNG (in the checkpoint).
    return TensorDictReplayBuffer(storage=storage, batch_size=batch_size)


def load_demo_transitions(cfg, info: dict) -> TensorDict | None:
    """``sac.demos`` as transitions with the online data's keys (one-step discount), or None."""
    if cfg.sac.demos is None:
        return None
    from msvf_rl.demos import load_demo_option

    td, _ = load_demo_option("sac.demos", Path(cfg.sac.demos), cfg.env.name, info["manifold"])
    action_dim = info["command_dim"] + info["gain_dim"]
    if td["action"].shape[-1] != action_dim:
        raise ConfigError(f"sac.demos={cfg.sac.demos}: actions have {td['action'].shape[-1]} dimensions, this run's "
                          f"policy has {action_dim} (vic={cfg.vic}); record the demonstrations with the same vic")
    td = td.clone()
    td["gamma"] = torch.full((*td.batch_size, 1), float(cfg.sac.gamma))
    missing = [k for k in replay_keys(cfg) if k not in td.keys(True)]
    if missing:
        raise ConfigError(f"sac.demos={cfg.sac.demos} lacks {missing}: not a transition set of python -m msvf_rl.demos")
    return td.select(*replay_keys(cfg)).to(torch.get_default_device())


def n_step(data: TensorDict, n: int, gamma: float) -> TensorDict:
    """n-step transitions of a collected [envs, time] batch: from step t, the discounted sum of
    up to ``n`` rewards, stopping after the step that ends an episode or the batch; ``next``
    (observation and done flags) of the last step summed, and ``gamma = gamma ** k`` with k the
    steps summed, so the target ``R + gamma * (1 - terminated) * V(next)`` is exact everywhere.
    (TorchRL's ``MultiStep`` keeps the first step's done flags, which would bootstrap from a
    terminal state reached within the n steps.)"""
    E, T = data.batch_size
    reward = data.get(("next", "reward"))
    done = data.get(("next", "done")).bool()
    total = torch.zeros_like(reward)
    k = torch.zeros_like(reward)
    t = torch.arange(T)
    last = t.expand(E, T).clone()
    alive = torch.ones_like(done)
    for j in range(n):
        idx = (t + j).clamp(max=T - 1)
        step = alive & (t + j < T).view(1, T, 1)
        total = total + step * (gamma ** j) * reward[:, idx]
        k = k + step
        last = torch.where(step.squeeze(-1), idx.expand(E, T), last)
        alive = step & ~done[:, idx]
    out = data.clone(False)
    out.set("next", data.get("next")[torch.arange(E).unsqueeze(-1), last])
    out.set(("next", "reward"), total)
    out.set("gamma", gamma ** k)
    return out


def transitions(cfg, data: TensorDict) -> TensorDict:
    """A collected [envs, time] batch as flat transitions to store (n-step, with each
    sample's discount in ``gamma``)."""
    data = n_step(data, cfg.sac.n_steps, float(cfg.sac.gamma))
    return data.select(*replay_keys(cfg)).reshape(-1)


def save_replay_chunk(run_dir: Path, epoch: int, chunk: TensorDict) -> None:
    atomic_torch_save({"batch_size": list(chunk.batch_size), "transitions": chunk.to_dict()},
                      Path(run_dir) / REPLAY_DIR / f"epoch_{epoch}.pt")


def restore_buffer(run_dir: Path, epoch: int, buffer) -> None:
    """Refill the buffer with the transitions of epochs 1..epoch, in order (exactly the state
    it had when checkpoint.pt was written); chunks of later epochs (a kill between chunk and
    checkpoint) are deleted."""
    chunks = replay_chunks(run_dir)
    missing = missing_replay(chunks, epoch)
    if missing:
        raise CheckpointError(f"{Path(run_dir) / REPLAY_DIR} lacks the transitions of epoch(s) {missing[:5]}"
                              f"{' ...' if len(missing) > 5 else ''}: the replay buffer cannot be restored")
    for n in range(1, epoch + 1):
        try:
            saved = torch.load(chunks[n], weights_only=True)
            chunk = TensorDict.from_dict(saved["transitions"], batch_size=saved["batch_size"])
        except Exception as exc:  # a truncated or foreign file
            raise CheckpointError(f"{chunks[n]} is not a readable replay chunk ({type(exc).__name__}: {exc})") from None
        buffer.extend(chunk)
    for n, path in chunks.items():
        if n > epoch:
            path.unlink()


# ----------------------------------------------------------------------------- one epoch
def update(u: Update, buffer, demos, n_updates: int, critic_only: bool = False) -> dict:
    """``n_updates`` gradient steps (of the Q-networks alone with ``critic_only``: the critic
    burn-in); returns SACLoss' outputs averaged over them."""
    sums: dict[str, float] = {}
    params = {k: [p for g in o.param_groups for p in g["params"]] for k, o in u.optim.items()}
    stepped = ("critic",) if critic_only else tuple(u.optim)
    for _ in range(n_updates):
        batch = buffer.sample()
        if demos is not None:
            batch = torch.cat([batch, demos.sample()], 0)
        losses = u.loss(batch)
        total = sum(v for k, v in losses.items() if k.startswith("loss_") and (k == "loss_qvalue" or not critic_only))
        for o in u.optim.values():
            o.zero_grad()
        total.backward()
        norms = {f"grad_norm_{k}": nn.utils.clip_grad_norm_(params[k], u.cfg.sac.max_grad_norm)
                 for k in ("actor", "critic")}
        check_finite(losses, norms)  # before the step: the weights stay finite
        for k in stepped:
            u.optim[k].step()
        u.target.step()
        u.updates += 1
        for k, v in losses.items():
            if k.startswith("loss_") or k in ("alpha", "entropy"):
                sums[k] = sums.get(k, 0.0) + float(v.detach())
    return {k: v / max(n_updates, 1) for k, v in sums.items()}


def train_epoch(u: Update, batches, buffer, demos, progress: Progress, info: dict, run_dir: Path):
    """Collect one batch, store it (buffer and ``replay/epoch_N.pt``), update; returns the
    epoch's metrics row (without the evaluation columns) and its finished episodes' figures."""
    cfg = u.cfg
    t0 = time.perf_counter()
    data = next(batches)
    data = data.reshape(-1, data.shape[-1])  # [envs, time], also for ParallelEnv's [W, n, T]
    t_collect = time.perf_counter() - t0
    chunk = transitions(cfg, data)
    buffer.extend(chunk)
    save_replay_chunk(run_dir, progress.epoch + 1, chunk)
    progress.frames += chunk.numel()
    flat = data.reshape(-1)
    ep = episode_metrics(flat, info["max_steps"])
    n_updates = round(cfg.sac.utd_ratio * chunk.numel()) if len(buffer) >= cfg.sac.warmup_frames else 0
    t1 = time.perf_counter()
    losses = update(u, buffer, demos, n_updates, critic_only=progress.frames <= cfg.sac.critic_warmup_frames)
    t_update = time.perf_counter() - t1
    progress.elapsed += time.perf_counter() - t0
    x_hat = flat.get("x_hat") if registry.method(cfg.policy.method).nominal is not None else None
    row = dict(epoch=progress.epoch + 1, frames=progress.frames, success=ep["success"], steps=ep["steps"],
               episodes=ep["episodes"], unstable=ep["unstable"], reward=float(flat.get(("next", "reward")).mean()))
    row.update({k: losses.get(k, math.nan) for k in SAC_LOSS_COLUMNS})
    if find_msvf(u.actor) is not None and cfg.sac.fix_center_coef > 0:
        row["loss_fix_center"] = losses.get("loss_fix_center", math.nan)
    row.update(log_std=_mean_log_std(u.actor), updates=u.updates, buffer=len(buffer),
               fps=chunk.numel() / max(time.perf_counter() - t0, 1e-9), collect_s=t_collect, update_s=t_update,
               wall_s=progress.elapsed)
    row.update(prior_metrics(u.actor, x_hat, info))
    return row, ep


# ----------------------------------------------------------------------------- the run
def make_collector(cfg, env, actor, device, resume_state):
    collector = Collector(env, actor, frames_per_batch=cfg.num_envs * cfg.sac.horizon, total_frames=-1,
                          device=device, auto_register_policy_transforms=False)
    if resume_state is not None:
        restore_collection(resume_state, env, collector)
    return collector


def restore_learner(resume_state: dict, u: Update) -> Progress:
    if resume_state.get("algo") != "sac":
        raise CheckpointError(f"checkpoint of algo={resume_state.get('algo', 'ppo')!r} cannot resume with algo=sac")
    u.loss.load_state_dict(resume_state["loss"])
    for k, o in u.optim.items():
        o.load_state_dict(resume_state["optim"][k])
    u.updates = resume_state["updates"]
    return Progress(resume_state["epoch"], resume_state["frames"], resume_state["elapsed"])


def train(cfg, run_dir: Path, resume_state: dict | None = None, stop_after_epochs: int | None = None) -> dict:
    """Train with SAC; returns the last epoch's metrics row. Arguments as
    :func:`msvf_rl.training.ppo.train`."""
    run_dir = Path(run_dir)
    device = configure_torch(cfg)
    env, info = make_env(cfg)
    actor, _, _ = make_models(cfg, info, run_dir, fresh=resume_state is None, device=device)
    u = make_update(cfg, info, actor)
    demos = load_demo_transitions(cfg, info)
    n_demo = round(cfg.sac.batch_size * cfg.sac.demo_ratio) if demos is not None else 0
    buffer = make_buffer(cfg, run_dir, cfg.sac.batch_size - n_demo)
    demo_buffer = None
    if demos is not None:
        demo_buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(demos.numel()), batch_size=n_demo)
        demo_buffer.extend(demos)
    progress = Progress()
    if resume_state is not None:
        progress = restore_learner(resume_state, u)
        restore_buffer(run_dir, progress.epoch, buffer)
    collector = make_collector(cfg, env, actor, device, resume_state)
    logs = RunLogs(cfg, run_dir, progress.epoch, resumed=resume_state is not None)
    end_epoch = cfg.epochs if stop_after_epochs is None else min(cfg.epochs, progress.epoch + stop_after_epochs)
    batches, row = iter(collector), {}
    try:
        with deferred_interrupt((signal.SIGINT,), raise_at_once=True) as ctrl_c:
            while progress.epoch < end_epoch:
                ctrl_c.check()
                try:
                    row, ep = train_epoch(u, batches, buffer, demo_buffer, progress, info, run_dir)
                except TrainingDiverged as exc:
                    raise diverged_in_epoch(exc, progress.epoch + 1, run_dir) from exc
                collector.update_policy_weights_()
                progress.epoch += 1
                row.update(snapshot_and_evaluate(cfg, run_dir, progress.epoch, actor, info))
                logs.csv.write(row)
                save_checkpoint(run_dir, epoch=progress.epoch, frames=progress.frames, elapsed=progress.elapsed,
                                actor=actor, env=env, collector=collector, info=info, algo="sac",
                                loss=u.loss.state_dict(), optim={k: o.state_dict() for k, o in u.optim.items()},
                                updates=u.updates)
                logs.scalars(row, progress.epoch, ep)
    finally:
        logs.close()
        close_collection(collector, env)
    return row
