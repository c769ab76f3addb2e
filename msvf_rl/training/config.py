"""Typed configuration schema for training, evaluation and recording.

The dataclasses are registered in Hydra's ConfigStore as the schema of ``conf/config.yaml``,
so a typo'd key or a wrong type (``vic=maybe``, ``epochs=ten``) is rejected by Hydra before
anything runs. Semantic checks (an unknown env name, ``epochs=-1``) live in
``validate_config`` and raise ``ConfigError`` with one line naming the value and what is
allowed.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, fields
from typing import Any, Dict, List, Optional

from hydra.core.config_store import ConfigStore

from msvf_rl import registry
from msvf_rl.registry import METHODS, RESIDUAL_OUTPUTS
from msvf_rl.seeding import seed_problem

# The built-in tasks, in table order (reports); a valid env.name is any of registry.task_names().
ENVS = registry.BUILTIN_TASKS
DEVICES = ("cpu", "cuda", "auto")


class ConfigError(ValueError):
    """A configuration value or override that is not allowed (its message names it and what is)."""


@dataclass
class EnvConfig:
    name: str = "box2d"
    # Override of the task's start region, e.g. {x: [-0.99, -0.8]} (stress tests).
    start_region: Dict[str, List[float]] = field(default_factory=dict)
    max_steps: Optional[int] = None
    # Worker processes for the batched env (1 = all envs in this process).
    workers: int = 1
    # Franka tasks: the full OSC (Coriolis, joint damping and Jdot qdot cancelled, torques
    # scaled uniformly into the limits) instead of the default per-joint clipped one.
    full_osc: bool = False


@dataclass
class PolicyConfig:
    method: str = "msvf_residual"
    # "both": residual outputs velocity (+ gains with vic); "gains": gains only (thesis fig. 5.9).
    residual_output: str = "both"
    lam: float = 1.0
    residual_zero_init: bool = True
    log_std_init: float = -0.5
    # The exploration std: "constant" (learned, the same in every state) or "nominal_relative"
    # (scaled per command part by |nominal| / limit, at least noise_floor: noise that keeps its
    # size relative to a fitted prior's command as it slows down at the opening).
    noise: str = "constant"
    noise_floor: float = 0.05
    # Scale the nominal command into the task's velocity limits before the residual is added
    # (residual authority); false keeps the nominal unclipped (the grid's runs).
    nominal_limit: bool = False
    # Start from a fitted nominal (python -m msvf_rl.pretrain): its checkpoint; freeze_nominal
    # keeps it fixed during PPO. bc_init=<demos>: behaviour-clone the mlp policy first.
    nominal_init: Optional[str] = None
    freeze_nominal: bool = False
    bc_init: Optional[str] = None
    # Extra keyword arguments for MSVFNominal (hidden, steps, solver, ...).
    msvf: Dict[str, Any] = field(default_factory=dict)


@dataclass
class PPOConfig:
    horizon: int = 100  # conf/ppo/thesis.yaml (thesis appendix A: 100 envs x 100 steps)
    gamma: float = 0.995
    gae_lambda: float = 0.95
    clip_epsilon: float = 0.2
    entropy_coef: float = 0.01
    critic_coef: float = 1.0
    lr_actor: float = 3e-4
    lr_critic: float = 1e-3
    weight_decay: float = 1e-6
    mini_epochs: int = 4
    minibatch_size: int = 1000
    normalize_advantage: bool = True
    normalize_value: bool = True
    # Duplicate batches with q -> -q (thesis 5.1.2); only where the pose holds a quaternion.
    quaternion_duplication: bool = True
    fix_center_coef: float = 1.0
    max_grad_norm: float = 1.0
    # Cap on pi_theta / pi_behav (TorchRL ClipPPOLoss's max_importance_ratio; null: none, as in
    # the thesis). With a small std a sample's log-ratio can pass 88, exp overflows, and the
    # clipped branch's zero gradient times that inf is NaN: the run stops (a prior arm did at epoch 48).
    max_importance_ratio: Optional[float] = None
    # Stop an epoch's update at the first minibatch whose approximate KL to the behaviour policy
    # (ClipPPOLoss's kl_approx) passes this, before its step (CleanRL/SB3's target_kl; null: all
    # mini_epochs, as in the thesis). A prior arm's KL per epoch grew to 0.2-2.1 after epoch ~25.
    # The stop ends the critic's update too: at a small starting std one actor step can pass 0.02,
    # and a franka_box prior arm at log-std -3 with 0.02 then collapsed (docs/results.md, "Seeds 2").
    target_kl: Optional[float] = None
    # Epochs at the start in which only the critic learns (the actor's losses are not stepped):
    # a fresh critic's advantages are noise, and PPO steps on them can bend a prior that already
    # inserts. The residual-RL burn-in of Silver et al. 2018. 0: none, as in the thesis.
    critic_warmup_epochs: int = 0


ALGOS = ("ppo", "sac")
SAC_STORAGES = ("memory", "memmap")


@dataclass
class AlgoConfig:
    """Which learner trains the policy (``algo=ppo``/``algo=sac``, conf/algo/): PPO's settings
    are the ``ppo:`` node, SAC's the ``sac:`` node; the other algorithm's node is unused and may
    not be overridden (``check_algo_overrides``)."""

    name: str = "ppo"


@dataclass
class SACConfig:
    """Soft actor-critic (``algo=sac``, msvf_rl/training/sac.py). One epoch collects
    ``num_envs * horizon`` frames, then takes ``round(utd_ratio * frames)`` gradient steps on
    minibatches of ``batch_size`` drawn from the replay buffer (none before ``warmup_frames``
    frames are in it)."""

    horizon: int = 20
    gamma: float = 0.99
    # n-step returns (training/sac.py n_step); the discount of each sample is gamma^k with k
    # its actual look-ahead (shorter at episode ends and at a batch's end).
    n_steps: int = 3
    batch_size: int = 256
    utd_ratio: float = 0.1
    buffer_size: int = 1_000_000
    # memory: LazyTensorStorage; memmap: LazyMemmapStorage in <run_dir>/replay_memmap (large buffers).
    storage: str = "memory"
    warmup_frames: int = 5_000
    # Critic burn-in (residual RL, Johannink et al. 2019): until this many frames are collected
    # only the Q-networks learn, so the untrained critic cannot pull the zero-initialised
    # residual (and the prior) away from the nominal; 0 = the actor learns from the first update.
    critic_warmup_frames: int = 0
    lr_actor: float = 3e-4
    lr_critic: float = 3e-4
    lr_alpha: float = 3e-4
    alpha_init: float = 0.05
    # null: -action_dim + sum(log half-width) (SAC's usual -action_dim for actions scaled to
    # [-1, 1]; here the action keeps the env's units, so the log half-widths shift it).
    target_entropy: Optional[float] = None
    tau: float = 0.005  # soft target update (torchrl SoftUpdate)
    q_hidden: List[int] = field(default_factory=lambda: [128, 128])
    max_grad_norm: float = 10.0
    fix_center_coef: float = 1.0  # the MSVF fix-center loss (thesis 4.2.2), as ppo.fix_center_coef
    # Demonstrations (python -m msvf_rl.demos) sampled beside the online data: demo_ratio of
    # every minibatch comes from them.
    demos: Optional[str] = None
    demo_ratio: float = 0.25


@dataclass
class TrainConfig:
    env: EnvConfig = field(default_factory=EnvConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    sac: SACConfig = field(default_factory=SACConfig)
    seed: int = 0
    device: str = "cpu"
    vic: bool = False
    force_obs: bool = False
    learn_rotation: bool = True
    clearance: Optional[float] = None
    num_envs: int = 100
    epochs: int = 300
    eval_every: int = 50
    # Episodes of the quick stochastic evaluation at each snapshot (the thesis protocol's
    # 1000 episodes is `python -m msvf_rl.evaluate`).
    eval_episodes: int = 100
    resume: Optional[str] = None
    # torch intra-op threads of this process (env.workers processes get one each). One per
    # process: the batches are small, and torch's default (one per core) oversubscribes the
    # cores as soon as anything else runs on them (issue 28: a first epoch of 78 s on two busy
    # cores, against 3.9 s per epoch quiet with threads=1). 0 = torch's default.
    threads: int = 1
    tensorboard: bool = True
    wandb: bool = False
    progress: bool = True


# The Hydra config groups of the training config (conf/<group>/).
CONFIG_GROUPS = ("env", "policy", "ppo", "algo", "experiment")

# The env options an evaluation may override (EvaluateConfig.env); the task itself is the run's.
EVAL_ENV_OVERRIDES = ("start_region", "max_steps", "push")


@dataclass
class EvaluateConfig:
    run: Optional[str] = None
    episodes: int = 1000
    deterministic: bool = False
    # null = every snapshot; N = the snapshot of epoch N; "last" = the latest (a string field,
    # so that both spellings parse: epoch=300 arrives as "300").
    epoch: Optional[str] = None
    num_envs: int = 100
    seed: int = 12345
    clearance: Optional[float] = None
    env: Dict[str, Any] = field(default_factory=dict)  # start_region / max_steps overrides
    tag: str = ""  # suffix of the result file, for stress tests with env overrides
    # Multiplies the policy's learned action std: how much exploration noise a policy needs
    # (deterministic=true is the limit 0).
    noise_scale: float = 1.0
    # Only these action dims keep their (scaled) noise; the others take the mean action. Needs
    # a tag naming the result.
    noise_dims: Optional[List[int]] = None
    # false: the residual's command is switched off (gains stay): what the trained nominal does
    # on its own. Needs a tag naming the result.
    residual_command: bool = True
    threads: int = 1  # torch intra-op threads, as TrainConfig.threads


@dataclass
class RecordConfig:
    run: Optional[str] = None
    episodes: int = 3
    epoch: Optional[str] = None  # null or "last": the latest snapshot; N: epoch N (as EvaluateConfig.epoch)
    deterministic: bool = True
    seed: int = 0
    out: Optional[str] = None
    video: bool = True
    overwrite: bool = False  # record: replace an existing recording (else refused, naming it)
    threads: int = 1  # torch intra-op threads, as TrainConfig.threads


def register_configs() -> None:
    cs = ConfigStore.instance()
    cs.store(name="train_schema", node=TrainConfig)
    cs.store(name="evaluate_schema", node=EvaluateConfig)
    cs.store(name="record_schema", node=RecordConfig)


def _choice(name: str, value: Any, allowed) -> None:
    if value not in allowed:
        raise ConfigError(registry.unknown_name_message(name, value, allowed))


def _positive(name: str, value, allow_zero: bool = False) -> None:
    ok = value >= 0 if allow_zero else value > 0
    if not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise ConfigError(f"{name}={value!r} is not valid; it must be {bound}")


def flat_options(node, prefix: str = "", lists: bool = False) -> dict:
    """``{"a.b": leaf}`` of a nested dict (a config's container); an empty dict is a leaf. With
    ``lists``, a list's items are leaves too, keyed ``a.b[i]``; without, the list is one leaf."""
    out = {}
    items = node.items() if isinstance(node, dict) else enumerate(node)
    for k, v in items:
        key = f"{prefix}[{k}]" if isinstance(node, list) else f"{prefix}.{k}" if prefix else str(k)
        if (isinstance(v, dict) and v) or (lists and isinstance(v, list)):
            out.update(flat_options(v, key, lists))
        else:
            out[key] = v
    return out


@functools.lru_cache(maxsize=None)
def shipped_defaults(algo: str, method: str) -> dict:
    """The shipped conf's values (conf/config.yaml, conf/algo/<algo>.yaml and
    conf/policy/<method>.yaml, which sets some) as :func:`flat_options`, composed once per pair."""
    from omegaconf import OmegaConf

    from msvf_rl.api import compose_config

    # unvalidated: validating the MSVF options compares them with these
    return flat_options(OmegaConf.to_container(compose_config([f"algo={algo}", f"policy={method}"], validate=False),
                                               resolve=True))


def shipped_msvf(algo: str, method: str) -> dict:
    """The ``policy.msvf`` options the shipped conf sets for ``method`` (:func:`shipped_defaults`)."""
    return {k[len("policy.msvf."):]: v for k, v in shipped_defaults(algo, method).items()
            if k.startswith("policy.msvf.")}


def nonfinite_problem(cfg) -> Optional[str]:
    """Why a number in ``cfg`` (a config or a dict) is not valid, or None: the first NaN or
    infinite one, at any depth. No option takes either, and one (policy.log_std_init=nan) was
    a traceback from inside the env, after the run directory was made."""
    import math

    from omegaconf import OmegaConf

    container = OmegaConf.to_container(cfg, resolve=False) if OmegaConf.is_config(cfg) else cfg
    for key, v in flat_options(container, lists=True).items():
        if isinstance(v, float) and not math.isfinite(v):
            return f"{key}={v!r} is not valid; it must be a finite number"
    return None


def validate_config(cfg) -> None:
    """Semantic checks of a composed TrainConfig; raises ConfigError on the first problem."""
    if problem := nonfinite_problem(cfg):
        raise ConfigError(problem)
    if cfg.env.name not in registry.task_names():
        raise ConfigError(registry.unknown_name_message("env", cfg.env.name, registry.task_names())
                          + f" (another package's task is listed once that package is installed: entry-point "
                          f"group {registry.ENTRY_POINT_GROUP!r}, README 'Your own task')")
    _choice("policy", cfg.policy.method, METHODS)
    _choice("policy.residual_output", cfg.policy.residual_output, RESIDUAL_OUTPUTS)
    _choice("device", cfg.device, DEVICES)
    if cfg.device == "cuda":
        import torch  # here, not at the top: the other checks run before torch is imported

        if not torch.cuda.is_available():
            raise ConfigError("device=cuda but torch.cuda.is_available() is False; use device=cpu or device=auto")
    if problem := seed_problem(cfg.seed):
        raise ConfigError(problem)
    _positive("epochs", cfg.epochs)
    _positive("eval_every", cfg.eval_every)
    _positive("eval_episodes", cfg.eval_episodes, allow_zero=True)
    _positive("num_envs", cfg.num_envs)
    _positive("threads", cfg.threads, allow_zero=True)
    _positive("env.workers", cfg.env.workers)
    if cfg.env.get("max_steps") is not None:  # null: the task's own limit
        _positive("env.max_steps", cfg.env.max_steps)
    _positive("ppo.horizon", cfg.ppo.horizon)
    _positive("ppo.mini_epochs", cfg.ppo.mini_epochs)
    _positive("ppo.minibatch_size", cfg.ppo.minibatch_size)
    _positive("policy.lam", cfg.policy.lam, allow_zero=True)  # the residual's leverage (thesis eq. 4.1)
    _positive("ppo.lr_actor", cfg.ppo.lr_actor)
    _positive("ppo.lr_critic", cfg.ppo.lr_critic)
    _positive("ppo.clip_epsilon", cfg.ppo.clip_epsilon)  # 0 pins the clipped ratio at 1: no trust region left
    _positive("ppo.critic_coef", cfg.ppo.critic_coef)
    _positive("ppo.max_grad_norm", cfg.ppo.max_grad_norm)
    for key in ("entropy_coef", "weight_decay", "fix_center_coef"):
        _positive(f"ppo.{key}", cfg.ppo[key], allow_zero=True)
    cap = cfg.ppo.get("max_importance_ratio")
    if cap is not None and not cap > 1.0:
        raise ConfigError(f"ppo.max_importance_ratio={cap!r} is not valid; it must be > 1 (a cap on the "
                          "importance ratio pi / pi_behav, which is 1 on fresh data), or null for none")
    _positive("ppo.critic_warmup_epochs", cfg.ppo.get("critic_warmup_epochs", 0), allow_zero=True)
    target_kl = cfg.ppo.get("target_kl")
    if target_kl is not None and not target_kl > 0.0:
        raise ConfigError(f"ppo.target_kl={target_kl!r} is not valid; it must be > 0 (the approximate KL "
                          "at which an epoch's update stops), or null for none")
    _validate_sac(cfg)
    if cfg.env.get("full_osc") and not registry.has_arm(cfg.env.name):
        # (tasks whose has_arm is not known yet are not imported for the message)
        arms = " or ".join(f"env={t}" for t in registry.task_names() if registry.task(t).has_arm)
        raise ConfigError(f"env.full_osc=true is a Franka controller option; env={cfg.env.name!r} has no "
                          f"arm: use {arms}")
    if cfg.num_envs % cfg.env.workers:
        raise ConfigError(
            f"num_envs={cfg.num_envs} must be a multiple of env.workers={cfg.env.workers}"
        )
    if not 0.0 < cfg.ppo.gamma <= 1.0:
        raise ConfigError(f"ppo.gamma={cfg.ppo.gamma!r} is not valid; it must be in (0, 1]")
    if not 0.0 <= cfg.ppo.gae_lambda <= 1.0:
        raise ConfigError(f"ppo.gae_lambda={cfg.ppo.gae_lambda!r} is not valid; it must be in [0, 1]")
    if cfg.clearance is not None and not 0.0 < cfg.clearance < 0.05:
        raise ConfigError(f"clearance={cfg.clearance!r} is not valid; it must be in (0, 0.05) metres")
    try:
        registry.check_policy_options(cfg.policy.method, residual_output=cfg.policy.residual_output,
                                      gains=bool(cfg.vic), nominal_limit=bool(cfg.policy.get("nominal_limit")),
                                      noise=cfg.policy.get("noise", "constant"),
                                      noise_floor=cfg.policy.get("noise_floor", 0.05))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    _validate_msvf_options(cfg)


def check_minibatch(cfg, has_quaternion: bool) -> None:
    """A PPO minibatch no larger than the batch it is drawn from (num_envs x ppo.horizon frames,
    twice that where quaternion duplication doubles it). A larger one was silently the whole
    batch: one step per mini-epoch instead of the minibatches asked for. Needs the task's pose
    (``has_quaternion``), so it runs where the task is built."""
    if cfg.algo.name != "ppo":
        return
    doubled = bool(has_quaternion and cfg.ppo.quaternion_duplication)
    batch = cfg.num_envs * cfg.ppo.horizon * (2 if doubled else 1)
    if cfg.ppo.minibatch_size > batch:
        raise ConfigError(
            f"ppo.minibatch_size={cfg.ppo.minibatch_size} is larger than a PPO batch: num_envs={cfg.num_envs} x "
            f"ppo.horizon={cfg.ppo.horizon}{' x 2 (quaternion duplication)' if doubled else ''} = {batch} frames; "
            f"use ppo.minibatch_size<={batch} (={batch}: full-batch steps), or more envs or a longer horizon")


def _validate_msvf_options(cfg) -> None:
    """``policy.msvf.<option>`` (an open dict: conf/policy/<method>.yaml sets speed, center and
    lipschitz, other options take Hydra's ``+``): only for a method with an MSVF nominal, and only
    MSVFNominal's options with values it takes."""
    from omegaconf import OmegaConf

    options = cfg.policy.get("msvf") or {}
    method = registry.method(cfg.policy.method)
    given = OmegaConf.to_container(options, resolve=True) if OmegaConf.is_config(options) else dict(options)
    if not options or (method.has_msvf and given == shipped_msvf((cfg.get("algo") or {}).get("name", "ppo"),
                                                                 method.name)):
        return  # none, or the shipped ones, which build: a bad value elsewhere fails before torch is imported
    first = next(iter(options))
    if not method.has_msvf:
        with_msvf = " or ".join(m for m in METHODS if registry.method(m).has_msvf)
        raise ConfigError(f"policy.msvf.{first}: the policy.msvf options configure the MSVF nominal; "
                          f"policy={method.name!r} has none: use policy={with_msvf}, or drop them")
    from msvf_rl.modules.nominal import msvf_from_options  # torch: only when options are given

    try:
        msvf_from_options(given)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _validate_sac(cfg) -> None:
    _choice("algo", cfg.algo.name, ALGOS)
    if cfg.algo.name != "sac":
        return
    s = cfg.sac
    _choice("sac.storage", s.storage, SAC_STORAGES)
    for key in ("horizon", "n_steps", "batch_size", "buffer_size", "lr_actor", "lr_critic", "lr_alpha", "alpha_init",
                "tau", "max_grad_norm"):
        _positive(f"sac.{key}", s[key])
    _positive("sac.utd_ratio", s.utd_ratio, allow_zero=True)
    _positive("sac.warmup_frames", s.warmup_frames, allow_zero=True)
    _positive("sac.critic_warmup_frames", s.critic_warmup_frames, allow_zero=True)
    _positive("sac.fix_center_coef", s.fix_center_coef, allow_zero=True)
    if not 0.0 < s.gamma <= 1.0:
        raise ConfigError(f"sac.gamma={s.gamma!r} is not valid; it must be in (0, 1]")
    if not 0.0 < s.tau <= 1.0:
        raise ConfigError(f"sac.tau={s.tau!r} is not valid; it must be in (0, 1]")
    if not s.q_hidden or any(h <= 0 for h in s.q_hidden):
        raise ConfigError(f"sac.q_hidden={list(s.q_hidden)!r} is not valid; give layer widths > 0, e.g. [256, 256]")
    if s.demos is not None:
        # without demonstrations the share is never read (a new run refuses the override:
        # check_algo_overrides); a run that was given one still loads
        if not 0.0 < s.demo_ratio < 1.0:
            raise ConfigError(f"sac.demo_ratio={s.demo_ratio!r} is not valid; it must be in (0, 1)")
        if cfg.force_obs:
            raise ConfigError("sac.demos with force_obs=true: demonstrations hold no force observation "
                              "(force_normalised); train without force_obs or without sac.demos")
    if s.buffer_size < s.batch_size:
        raise ConfigError(f"sac.buffer_size={s.buffer_size} is smaller than sac.batch_size={s.batch_size}")


def check_algo_overrides(cfg, keys) -> None:
    """An override of the other algorithm's settings (``ppo.*`` with ``algo=sac``, ``sac.*``
    with ``algo=ppo``, ``sac.demo_ratio`` without ``sac.demos``) would be silently ignored:
    refuse it, naming what applies."""
    name = cfg.algo.name
    if name not in ALGOS:
        return  # validate_config names the valid choices
    other = {"ppo": "sac", "sac": "ppo"}[name]
    wrong = sorted(k for k in keys if k.lstrip("+~").split(".")[0] == other)
    if wrong:
        raise ConfigError(f"{', '.join(wrong)}: {other} settings, but algo={name} trains with the {name}.* "
                          f"settings; drop them, or use algo={other}")
    if name == "sac" and cfg.sac.demos is None and any(k.lstrip("+~") == "sac.demo_ratio" for k in keys):
        raise ConfigError(f"sac.demo_ratio={cfg.sac.demo_ratio!r} sets the demonstrations' share of each minibatch, "
                          "but this run has none: give sac.demos=<dir>, or drop sac.demo_ratio")


def top_level_keys(schema=TrainConfig) -> list[str]:
    return [f.name for f in fields(schema)]
