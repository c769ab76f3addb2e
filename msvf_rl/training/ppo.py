"""PPO for residual policies with stable priors, read top to bottom.

``train(cfg, run_dir)`` builds, in this order: environment, models, collector, loss,
optimisers, logger; then runs a plain loop: collect -> (q -> -q duplication) -> GAE ->
mini-epochs of ClipPPOLoss (+ MSVF fix-center loss) -> checkpoint -> snapshot/eval.

Settings follow thesis appendix A (see conf/ppo/thesis.yaml). Resuming restores networks,
optimisers, value normaliser, RNGs, the physics state of every environment and the collector's
current observation, so a resumed run continues exactly where the checkpoint was written.
"""

from __future__ import annotations

import functools
import json
import math
import time
import warnings
from pathlib import Path

import torch
from omegaconf import OmegaConf
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv, StepCounter, TransformedEnv
from torchrl.modules import ValueOperator
from torchrl.modules.value_norm import RunningValueNorm
from torchrl.objectives import ClipPPOLoss, group_optimizers
from torchrl.objectives.value import GAE

from msvf_rl.envs import make_env
from msvf_rl.envs.transforms import QuaternionSignDuplication
from msvf_rl.modules import find_msvf, make_actor, make_critic, prior_diagnostics
from msvf_rl.training.evaluation import run_episodes
from msvf_rl.training.pretrain import init_from_prior
from msvf_rl.training.run_files import (
    CheckpointError,
    CSVLog,
    atomic_torch_save,
    atomic_write_text,
    load_checkpoint,
    write_run_metadata,
)

CHECKPOINT_FORMAT = "msvf_rl.train/1"


# ----------------------------------------------------------------------------- environment
def env_kwargs(cfg, overrides: dict | None = None) -> dict:
    kw = dict(vic=cfg.vic, learn_rotation=cfg.learn_rotation)
    if cfg.clearance is not None:
        kw["clearance"] = cfg.clearance
    env_cfg = OmegaConf.to_container(cfg.env, resolve=True)
    if env_cfg.get("start_region"):
        kw["start_region"] = env_cfg["start_region"]
    if env_cfg.get("max_steps") is not None:
        kw["max_steps"] = env_cfg["max_steps"]
    if env_cfg.get("full_osc"):
        kw["full_osc"] = True
    kw.update(overrides or {})
    return kw


def build_env(cfg, num_envs: int, seed: int, workers: int = 1, overrides: dict | None = None):
    """The batched insertion env with a step counter, in this process or across workers."""
    kw = env_kwargs(cfg, overrides)
    if workers == 1:
        env = make_env(cfg.env.name, num_envs=num_envs, seed=seed, **kw)
        env.append_transform(StepCounter())
        return env
    factory = functools.partial(make_env, cfg.env.name, num_envs=num_envs // workers, seed=seed, **kw)
    env = ParallelEnv(workers, factory, mp_start_method="spawn")
    env.set_seed(seed)
    return TransformedEnv(env, StepCounter())


def runtime_state(env) -> dict | None:
    """The physics state of the env, for exact resume (``restore_runtime_state``)."""
    from msvf_rl.envs.torchrl_env import InsertionEnv

    base = env.base_env
    if isinstance(base, ParallelEnv):
        # A ParallelEnv forwards method calls to its workers and returns their results in order.
        return {"workers": base.get_runtime_state()}
    return base.get_runtime_state() if isinstance(base, InsertionEnv) else None


def restore_runtime_state(env, state: dict) -> None:
    # Every worker receives the whole list and takes its own part (InsertionEnv.set_runtime_state).
    env.base_env.set_runtime_state(state["workers"] if "workers" in state else state)


def env_info(env) -> dict:
    """Task metadata (manifold, action layout, keys) read from a single-process env."""
    base = env
    while not hasattr(base, "manifold"):
        base = base.base_env
    spec = env.observation_spec
    return dict(
        manifold=base.manifold,
        command_dim=base.command_dim,
        gain_dim=base.gain_dim,
        max_steps=base.max_steps,
        command_limits=tuple(base.command_limits),
        pose_dim=spec["pose"].shape[-1],
        force_dim=spec["force_normalised"].shape[-1],
        has_quaternion=spec["pose"].shape[-1] == 7,
    )


# ----------------------------------------------------------------------------- models
def policy_keys(cfg) -> tuple[str, ...]:
    """The MLP/residual and critic observe the raw pose (plus the force with force_obs); the
    nominal only ever sees the goal-frame tangent vector ``x_hat`` (thesis 4.4)."""
    return ("pose", "force_normalised") if cfg.force_obs else ("pose",)


class DenormalisedValue(nn.Module):
    """Critic head in return units for GAE, while the network itself regresses normalised
    returns (rl_games' value normalisation): value = net(x) * std + mean."""

    def __init__(self, net: nn.Module, value_norm: RunningValueNorm | None):
        super().__init__()
        self.net = net
        self.value_norm = value_norm

    def forward(self, *xs):
        v = self.net(*xs)
        return v if self.value_norm is None else self.value_norm.denormalize(v)


def build_models(cfg, info: dict):
    keys = policy_keys(cfg)
    in_dim = info["pose_dim"] + (info["force_dim"] if cfg.force_obs else 0)
    actor = make_actor(
        cfg.policy.method,
        manifold=info["manifold"],
        command_dim=info["command_dim"],
        gain_dim=info["gain_dim"],
        residual_in_dim=in_dim,
        nominal_key="x_hat",
        residual_keys=keys,
        residual_output=cfg.policy.residual_output,
        lam=cfg.policy.lam,
        msvf_kwargs=OmegaConf.to_container(cfg.policy.msvf, resolve=True),
        residual_zero_init=cfg.policy.residual_zero_init,
        log_std_init=cfg.policy.log_std_init,
        nominal_limits=info["command_limits"] if cfg.policy.get("nominal_limit") else None,
    )
    critic_op = make_critic(in_keys=keys, in_dim=in_dim)
    value_norm = RunningValueNorm(shape=1) if cfg.ppo.normalize_value else None
    critic = ValueOperator(DenormalisedValue(critic_op.module, value_norm), in_keys=list(critic_op.in_keys))
    return actor, critic, value_norm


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


# ----------------------------------------------------------------------------- metrics.csv
# ClipPPOLoss's outputs averaged over the epoch's updates, in the order it returns them.
PPO_LOSS_COLUMNS = ("loss_objective", "clip_fraction", "kl_approx", "entropy", "loss_entropy", "loss_critic")
EVAL_COLUMNS = ("eval_success", "eval_steps")  # filled at snapshot epochs only


def metrics_columns(cfg) -> list[str]:
    """The columns of metrics.csv, fixed by the configuration before the first row, so every
    row of a run (evaluated or not, resumed or not) has the same, complete header. A row with
    a key not listed here is an error of this function (CSVLog refuses it), never a lost column."""
    method = cfg.policy.method
    has_msvf = method in ("msvf", "msvf_residual")
    cols = ["epoch", "frames", "success", "steps", "episodes", "unstable", "reward", *PPO_LOSS_COLUMNS]
    if has_msvf and cfg.ppo.fix_center_coef > 0:
        cols.append("loss_fix_center")
    cols += ["log_std", "fps", "collect_s", "wall_s"]
    if method != "mlp":  # policies with a nominal (modules.prior_diagnostics)
        cols.append("prior_over_limit")
        if has_msvf:
            cols += ["msvf_speed", "msvf_gain", "msvf_angle_deg"]
    if has_msvf:
        cols.append("center_error")
    return cols + list(EVAL_COLUMNS)


def _progress_postfix(ep: dict, fps: float) -> str:
    """The bar's figures of the epoch's finished episodes; an epoch in which no episode ended
    (the first epochs of a horizon shorter than an episode) has none, and says so."""
    if ep["episodes"] == 0:
        return f"fps={fps:.0f}, success=- (no episode ended this epoch)"
    return f"fps={fps:.0f}, success={ep['success']:.2f}, steps={ep['steps']:.1f}"


# ----------------------------------------------------------------------------- training
def _mean_log_std(actor) -> float:
    vals = [p.detach().mean() for n, p in actor.named_parameters() if n.endswith("log_std")]
    return float(vals[0]) if vals else float("nan")


def _select_device(name: str) -> torch.device:
    """The torch device of ``device=`` (validate_config has checked that cuda is there)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _loggers(cfg, run_dir: Path):
    tb = None
    if cfg.tensorboard:
        try:
            from torch.utils.tensorboard import SummaryWriter

            tb = SummaryWriter(log_dir=str(run_dir / "tensorboard"))
        except ImportError:  # a dependency since issue 28; an older environment may lack it
            warnings.warn("tensorboard is not installed: this run writes no tensorboard/ logs "
                          "(pip install tensorboard, or tensorboard=false to silence this)", stacklevel=2)
            tb = None
    wandb_run = None
    if cfg.wandb:
        import wandb  # optional dependency: pip install msvf_rl[wandb]

        wandb_run = wandb.init(config=OmegaConf.to_container(cfg, resolve=True), dir=str(run_dir))
    return tb, wandb_run


def train(cfg, run_dir: Path, resume_state: dict | None = None, stop_after_epochs: int | None = None) -> dict:
    """Train with PPO. ``resume_state`` is a loaded checkpoint of this run (see train.py).
    ``stop_after_epochs`` ends the call early (tests use it to simulate an interruption)."""
    run_dir = Path(run_dir)
    if cfg.threads > 0:  # 0: torch's default (TrainConfig.threads)
        torch.set_num_threads(cfg.threads)
    device = _select_device(cfg.device)
    torch.manual_seed(cfg.seed)

    # 1. environment
    env = build_env(cfg, num_envs=cfg.num_envs, seed=cfg.seed, workers=cfg.env.workers)
    probe = env if cfg.env.workers == 1 else build_env(cfg, num_envs=1, seed=cfg.seed)
    info = env_info(probe)
    if probe is not env:
        probe.close()

    # 2. models (a fresh run may start from a prior fitted to demonstrations)
    actor, critic, value_norm = build_models(cfg, info)
    if resume_state is None:
        prior = init_from_prior(cfg, actor, info)
        if prior:
            atomic_write_text(run_dir / "prior_init.json", json.dumps(prior, indent=2))
    actor, critic = actor.to(device), critic.to(device)
    msvf = find_msvf(actor)

    # 3. loss and advantage
    loss_module = InsertionPPOLoss(
        actor,
        critic,
        value_norm=value_norm,
        msvf=msvf,
        fix_center_coef=cfg.ppo.fix_center_coef,
        clip_epsilon=cfg.ppo.clip_epsilon,
        entropy_coeff=cfg.ppo.entropy_coef,
        critic_coeff=cfg.ppo.critic_coef,
        normalize_advantage=cfg.ppo.normalize_advantage,
        loss_critic_type="l2",
    )
    # deactivate_vmap: the modules check their input for NaN rows (data-dependent control flow).
    gae = GAE(gamma=cfg.ppo.gamma, lmbda=cfg.ppo.gae_lambda, value_network=critic, average_gae=False, deactivate_vmap=True)
    log_prob_key = loss_module.tensor_keys.sample_log_prob
    duplicate = (
        QuaternionSignDuplication(pose_key="pose", quat_slice=slice(3, 7))
        if cfg.ppo.quaternion_duplication and info["has_quaternion"]
        else None
    )

    # 4. optimisers: separate learning rates for actor and critic (thesis appendix A)
    actor_params = list(actor.parameters())
    critic_params = list(critic.parameters())
    opt_actor = torch.optim.Adam(actor_params, lr=cfg.ppo.lr_actor, weight_decay=cfg.ppo.weight_decay)
    opt_critic = torch.optim.Adam(critic_params, lr=cfg.ppo.lr_critic, weight_decay=cfg.ppo.weight_decay)
    # One Adam over both param groups (its state, not the two inputs', is what steps).
    optim = group_optimizers(opt_actor, opt_critic)

    # 5. resume: weights first, so the collector starts from the trained policy
    start_epoch, frames, elapsed = 0, 0, 0.0
    if resume_state is not None:
        actor.load_state_dict(resume_state["actor"])
        critic.load_state_dict(resume_state["critic"])
        optim.load_state_dict(resume_state["optim"])
        start_epoch, frames, elapsed = resume_state["epoch"], resume_state["frames"], resume_state["elapsed"]

    # 6. collector
    frames_per_batch = cfg.num_envs * cfg.ppo.horizon
    # The policy is memoryless: it needs none of the transforms (InitTracker) TorchRL may add.
    collector = Collector(env, actor, frames_per_batch=frames_per_batch, total_frames=-1, device=device,
                          auto_register_policy_transforms=False)
    if resume_state is not None:
        if resume_state["env_runtime"] is not None:
            # The collector reset the envs when it was built: put back the episodes in flight
            # and the observation they were at (the collector keeps it in its private carrier).
            restore_runtime_state(env, resume_state["env_runtime"])
            collector._carrier = resume_state["carrier"].to(collector._carrier.device)
        else:
            # Checkpoints of multi-worker runs written before their env state was saved.
            warnings.warn("this checkpoint holds no env state: the resumed run restarts the episodes "
                          "that were in flight")
        torch.set_rng_state(resume_state["torch_rng"])

    # 7. loggers
    csv_log = CSVLog(run_dir / "metrics.csv", metrics_columns(cfg), resume_epoch=start_epoch if resume_state else None)
    if resume_state is None:
        write_run_metadata(run_dir, cfg)
    tb, wandb_run = _loggers(cfg, run_dir)
    bar = None
    if cfg.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.epochs, initial=start_epoch, desc=f"{cfg.env.name}/{cfg.policy.method}", unit="epoch")

    # 8. loop
    row = {}
    collector_iter = iter(collector)
    end_epoch = cfg.epochs if stop_after_epochs is None else min(cfg.epochs, start_epoch + stop_after_epochs)
    # try/finally: an interrupted run (Ctrl-C) still ends its bar and flushes its logs; the
    # checkpoint of the last finished epoch is on disk already (train.py says how to resume).
    try:
        for epoch in range(start_epoch, end_epoch):
            t0 = time.perf_counter()
            data = next(collector_iter)
            data = data.reshape(-1, data.shape[-1])  # [envs, time], also for ParallelEnv's [W, n, T]
            t_collect = time.perf_counter() - t0
            frames += data.numel()
            ep = episode_metrics(data, info["max_steps"])
            x_hat = data.get("x_hat") if cfg.policy.method != "mlp" else None

            if duplicate is not None:
                data = duplicate(data)
                recompute_log_prob(actor, data, log_prob_key)
            with torch.no_grad():
                gae(data)
            if value_norm is not None:
                value_norm.update(data.get("value_target").reshape(-1, 1))

            flat = data.reshape(-1)
            sums: dict[str, float] = {}
            n_updates = 0
            for _ in range(cfg.ppo.mini_epochs):
                for idx in torch.randperm(flat.numel(), device=flat.device).split(cfg.ppo.minibatch_size):
                    losses = loss_module(flat[idx])
                    total = sum(v for k, v in losses.items() if k.startswith("loss_"))
                    optim.zero_grad()
                    total.backward()
                    nn.utils.clip_grad_norm_(actor_params, cfg.ppo.max_grad_norm)
                    nn.utils.clip_grad_norm_(critic_params, cfg.ppo.max_grad_norm)
                    optim.step()
                    for k, v in losses.items():
                        if k.startswith("loss_") or k in ("entropy", "kl_approx", "clip_fraction"):
                            sums[k] = sums.get(k, 0.0) + float(v.detach())
                    n_updates += 1
            collector.update_policy_weights_()
            elapsed += time.perf_counter() - t0

            row = dict(
                epoch=epoch + 1,
                frames=frames,
                success=ep["success"],
                steps=ep["steps"],
                episodes=ep["episodes"],
                unstable=ep["unstable"],
                reward=float(data.get(("next", "reward")).mean()),
                **{k: v / n_updates for k, v in sums.items()},
                log_std=_mean_log_std(actor),
                fps=data.numel() / max(time.perf_counter() - t0, 1e-9),
                collect_s=t_collect,
                wall_s=elapsed,
            )
            if x_hat is not None:
                # Measured after the update: the prior the epoch's snapshot would hold.
                row.update(prior_diagnostics(actor, x_hat, info["command_limits"]))
            if msvf is not None:
                with torch.no_grad():
                    row["center_error"] = float(msvf.diffeo(torch.zeros(1, msvf.dim)).norm())

            # Checkpoint before anything else can fail, so a kill loses at most this epoch.
            snapshot = (epoch + 1) % cfg.eval_every == 0 or epoch + 1 == cfg.epochs
            if snapshot:
                atomic_torch_save(
                    {"format": CHECKPOINT_FORMAT, "epoch": epoch + 1, "actor": actor.state_dict(), "info": info},
                    run_dir / "policy" / f"epoch_{epoch + 1}.pt",
                )
                if cfg.eval_episodes > 0:
                    ev = quick_evaluate(cfg, actor, info, seed=cfg.seed + 1_000_003, episodes=cfg.eval_episodes,
                                        epoch=epoch + 1)
                    row["eval_success"], row["eval_steps"] = ev["success_rate"], ev["mean_steps"]
                    atomic_write_text(
                        run_dir / "eval" / f"train_epoch_{epoch + 1}.json", json.dumps({"epoch": epoch + 1, **ev}, indent=2)
                    )
            csv_log.write(row)
            atomic_torch_save(
                {
                    "format": CHECKPOINT_FORMAT,
                    "epoch": epoch + 1,
                    "frames": frames,
                    "elapsed": elapsed,
                    "actor": actor.state_dict(),
                    "critic": critic.state_dict(),
                    "optim": optim.state_dict(),
                    "env_runtime": runtime_state(env),
                    "carrier": collector._carrier.clone(),
                    "torch_rng": torch.get_rng_state(),
                    "info": info,
                },
                run_dir / "checkpoint.pt",
            )
            if tb is not None:
                for k, v in row.items():
                    if isinstance(v, (int, float)) and math.isfinite(v):
                        tb.add_scalar(k, v, epoch + 1)
            if wandb_run is not None:
                wandb_run.log(row, step=epoch + 1)
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(_progress_postfix(ep, row["fps"]))
    finally:
        if bar is not None:
            bar.close()
        if tb is not None:
            tb.close()
        if wandb_run is not None:
            wandb_run.finish()
    collector.shutdown()
    env.close(raise_if_closed=False)  # the collector may have closed it already
    return row


def load_resume_state(run_dir: Path) -> dict:
    state = load_checkpoint(Path(run_dir) / "checkpoint.pt", required=("format", "epoch", "actor", "env_runtime"))
    if state["format"] != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint format {state['format']!r} is not {CHECKPOINT_FORMAT!r}")
    return state
