"""The one factory of env, actor and critic: from a training config, or from a few keywords.

Training (``msvf_rl.training.ppo``), evaluation, recording, export, the Python API
(``msvf_rl.build_env``/``msvf_rl.build_actor`` are these functions) and the tests all build
through here, so a run's snapshot is always loaded into the actor it was trained with.

::

    env = build_env(cfg, num_envs=4)                    # a config (compose_config / a run's)
    env = build_env(task="box3d", num_envs=4, vic=True)  # or make_env keywords
    models = build_actor(cfg, env)                       # .actor, .deterministic, .critic, .value_norm
    actor, critic, value_norm = build_models(cfg, env_info(env))   # what training uses
"""

from __future__ import annotations

import functools
import inspect
from dataclasses import dataclass, field

from omegaconf import OmegaConf
from torch import nn

from msvf_rl import registry

__all__ = ["ENV_INFO_KEYS", "Models", "DenormalisedValue", "build_actor", "build_env", "build_models", "env_info",
           "env_kwargs", "load_actor", "policy_keys"]


# ----------------------------------------------------------------------------- environment
def env_kwargs(cfg, overrides: dict | None = None) -> dict:
    """The :func:`msvf_rl.envs.make_env` keywords of a training config (plus ``overrides``)."""
    # force_obs: so that env.policy_keys says what the config's residual reads
    kw = dict(vic=cfg.vic, learn_rotation=cfg.learn_rotation, force_obs=bool(cfg.force_obs))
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


def build_env(cfg=None, *, num_envs: int | None = None, seed: int | None = None, workers: int = 1, **options):
    """The batched insertion env with a step counter, in this process or across ``workers``
    processes (a ``ParallelEnv``).

    From a config (``compose_config``/a run's): ``options`` are env overrides (e.g.
    ``push=...``); ``num_envs`` and ``seed`` default to the config's. From keywords:
    ``task=<name>`` plus any :func:`msvf_rl.envs.make_env` option; ``num_envs`` defaults to 1,
    ``seed`` to 0. Returns :func:`msvf_rl.envs.make_env`'s ``TransformedEnv`` (with ``workers``
    > 1 a ``ParallelEnv`` of them), whose observation has ``pose``, ``force``, ``x_hat``,
    ``force_normalised`` and ``step_count``; its ``StepCounter`` ends episodes at the step limit."""
    from torchrl.envs import ParallelEnv

    from msvf_rl.envs import make_env

    if cfg is not None:
        if "task" in options:
            raise TypeError("give either cfg or task=..., not both")
        task, kw = cfg.env.name, env_kwargs(cfg, options)
        num_envs = cfg.num_envs if num_envs is None else num_envs
        seed = cfg.seed if seed is None else seed
    else:
        if "task" not in options:
            raise TypeError("build_env needs a config or task=<name>")
        task, kw = options.pop("task"), options
        num_envs = 1 if num_envs is None else num_envs
        seed = 0 if seed is None else seed
    if workers == 1:
        return make_env(task, num_envs=num_envs, seed=seed, **kw)
    if workers < 1 or num_envs % workers:
        raise ValueError(f"num_envs={num_envs} and workers={workers}: workers must be >= 1 and divide num_envs "
                         "(each worker process steps num_envs // workers envs)")
    factory = functools.partial(make_env, task, num_envs=num_envs // workers, seed=seed, **kw)
    env = ParallelEnv(workers, factory, mp_start_method="spawn")
    env.set_seed(seed)
    return env


def env_info(env) -> dict:
    """Task metadata (manifold, action layout, keys) read from a single-process env; saved in
    every checkpoint, so a snapshot's actor can be built without an env."""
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


# The fields env_info returns (a checkpoint written before one of them existed lacks it).
ENV_INFO_KEYS = frozenset({"manifold", "command_dim", "gain_dim", "max_steps", "command_limits", "pose_dim",
                           "force_dim", "has_quaternion"})


# ----------------------------------------------------------------------------- models
def policy_keys(cfg) -> tuple[str, ...]:
    """The MLP/residual and critic observe the raw pose (plus the force with force_obs); the
    nominal only ever sees the goal-frame tangent vector ``x_hat`` (thesis 4.4)."""
    return ("pose", "force_normalised") if cfg.force_obs else ("pose",)


class DenormalisedValue(nn.Module):
    """Critic head in return units for GAE, while the network itself regresses normalised
    returns (rl_games' value normalisation): value = net(x) * std + mean."""

    def __init__(self, net: nn.Module, value_norm: nn.Module | None):
        super().__init__()
        self.net = net
        self.value_norm = value_norm

    def forward(self, *xs):
        v = self.net(*xs)
        return v if self.value_norm is None else self.value_norm.denormalize(v)


def _in_dim(info: dict, keys) -> int:
    return sum(info["pose_dim"] if k == "pose" else info["force_dim"] for k in keys)


def build_models(cfg, info: dict, spec=None):
    """``(actor, critic, value_norm)`` of a training config for a task's ``info``
    (:func:`env_info`): exactly the models ``msvf_rl.train`` trains. ``spec``: the env's action
    spec for TorchRL losses that read it (:func:`msvf_rl.modules.make_actor`; training passes none)."""
    from torchrl.modules import ValueOperator
    from torchrl.modules.value_norm import RunningValueNorm

    from msvf_rl.modules import make_actor, make_critic

    keys = policy_keys(cfg)
    in_dim = _in_dim(info, keys)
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
        noise=cfg.policy.get("noise", "constant"),
        noise_limits=info["command_limits"] if cfg.policy.get("noise") == "nominal_relative" else None,
        noise_floor=cfg.policy.get("noise_floor", 0.05),
        spec=spec,
    )
    critic_op = make_critic(in_keys=keys, in_dim=in_dim)
    value_norm = RunningValueNorm(shape=1) if cfg.ppo.normalize_value else None
    critic = ValueOperator(DenormalisedValue(critic_op.module, value_norm), in_keys=list(critic_op.in_keys))
    return actor, critic, value_norm


def load_actor(cfg, info: dict, actor_state: dict) -> nn.Module:
    """The actor of ``cfg`` with a snapshot's weights (``policy/epoch_N.pt``'s ``actor``), in
    eval mode: how evaluation, recording and the API load a trained policy."""
    actor, _, _ = build_models(cfg, info)
    actor.load_state_dict(actor_state)
    return actor.eval()


@dataclass
class Models:
    """``actor``: the stochastic ``ProbabilisticActor`` (TensorDict in, writes ``action``,
    ``loc``, ``scale``, ``nominal``, ``residual``, ``action_log_prob``); ``deterministic``: its
    mean action as a plain module ``f(*inputs) -> action`` reading ``input_keys`` in order,
    always with the actor's current weights; ``critic``: the state-value ``ValueOperator``
    (``state_value``, in return units); ``value_norm``: the critic's running return
    normaliser (None without ``ppo.normalize_value``)."""

    actor: nn.Module
    critic: nn.Module
    value_norm: nn.Module | None
    input_keys: list[str]
    info: dict
    _deterministic: tuple = field(default=(None, None), init=False, repr=False)

    @property
    def deterministic(self) -> nn.Module:
        # A copy (inference mode, gradients off, the MSVF's spectral-norm power iteration not
        # advanced by calls), remade once the actor's weights change: every optimiser step and
        # load_state_dict bumps a tensor's version counter in place.
        from msvf_rl.export import deterministic_policy

        key = tuple((id(t), t._version) for t in (*self.actor.parameters(), *self.actor.buffers()))
        if self._deterministic[0] != key:
            self._deterministic = (key, deterministic_policy(self.actor))
        return self._deterministic[1]


def build_actor(cfg=None, env=None, *, info: dict | None = None, **policy_kwargs) -> Models:
    """Actor (stochastic and deterministic) and critic for ``env`` (or its ``info``, the
    dict :func:`env_info` returns, as saved in every checkpoint).

    With ``cfg`` (a training config): exactly the models ``msvf_rl.train`` builds
    (:func:`build_models`). Without: :func:`msvf_rl.modules.make_actor` keywords (``method``
    (default "msvf_residual"), ``msvf_kwargs``, ``lam``, ``spec``, ...; the task-dependent ones
    come from the env or info) and the default critic on the residual's keys
    (``env.policy_keys``: ``pose``, plus ``force_normalised`` for an env made with
    ``force_obs=True``).
    """
    from msvf_rl.export import input_keys
    from msvf_rl.modules import make_actor, make_critic

    if info is None:
        if env is None:
            raise TypeError("build_actor needs env=... or info=...")
        info = env_info(env)
    if cfg is not None:
        extra = sorted(set(policy_kwargs) - {"spec"})
        if extra:
            raise TypeError(f"give either cfg or make_actor keywords, not both (got {extra}; with a cfg only "
                            "spec=env.action_spec may be given)")
        actor, critic, value_norm = build_models(cfg, info, spec=policy_kwargs.get("spec"))
    else:
        valid = set(inspect.signature(make_actor).parameters) - {"manifold", "command_dim", "gain_dim", "residual_in_dim"}
        unknown = sorted(set(policy_kwargs) - valid)
        if unknown:
            raise TypeError(f"build_actor got unknown make_actor keyword(s) {unknown}"
                            f"{registry.did_you_mean(unknown[0], sorted(valid))}; valid: {sorted(valid)} "
                            "(manifold and the dims come from the env)")
        # the env's force_obs decides what the residual reads, as in training
        kw = dict(method="msvf_residual", residual_keys=tuple(getattr(env, "policy_keys", ("pose",))))
        kw.update(policy_kwargs)
        if kw.get("noise") == "nominal_relative":
            kw.setdefault("noise_limits", info["command_limits"])
        keys = tuple(kw["residual_keys"])
        in_dim = _in_dim(info, keys)
        actor = make_actor(manifold=info["manifold"], command_dim=info["command_dim"], gain_dim=info["gain_dim"],
                           residual_in_dim=in_dim, **kw)
        critic, value_norm = make_critic(keys, in_dim), None
    return Models(actor, critic, value_norm, list(input_keys(actor)), dict(info))
