"""The Python API: config -> env + actor + critic, and a run's trained policy, without the CLI.

::

    import msvf_rl
    cfg = msvf_rl.compose_config(["env=box3d", "policy=msvf_residual", "vic=true"])
    env = msvf_rl.build_env(cfg, num_envs=4)          # or build_env(task="box3d", num_envs=4, vic=True)
    models = msvf_rl.build_actor(cfg, env)            # .actor (stochastic), .deterministic, .critic
    td = env.rollout(100, models.actor)
    action = models.deterministic(td[..., 0]["x_hat"], td[..., 0]["pose"])   # mean action, plain tensors
    policy = msvf_rl.load_policy("outputs/.../run_dir")   # .actor, .deterministic, .cfg, .info, .epoch

See the README section "Python API" and docs/ARCHITECTURE.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from torch import nn

__all__ = ["CONFIG_DIR", "compose_config", "build_env", "build_actor", "load_policy", "Models", "LoadedPolicy"]

# The packaged Hydra configs (msvf_rl/conf in the wheel; the repository's conf/ in a checkout,
# mapped to the same package by pyproject.toml).
from msvf_rl.training.cli import CONF_DIR as CONFIG_DIR  # noqa: E402


def compose_config(overrides: list[str] | tuple[str, ...] = (), config_name: str = "config"):
    """The training config (``conf/config.yaml`` with ``overrides``, as on the command line,
    e.g. ``["env=box3d", "vic=true", "policy.lam=0.5"]``), typed and validated. Registers the
    schemas and runs Hydra's compose API itself, so it works in any process (it does not touch
    an already initialised Hydra)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from msvf_rl.training.config import register_configs, validate_config

    register_configs()
    if GlobalHydra.instance().is_initialized():
        # e.g. inside a @hydra.main app: compose with a fresh instance, then restore it
        saved = GlobalHydra.instance().hydra
        GlobalHydra.instance().clear()
    else:
        saved = None
    try:
        with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
            cfg = compose(config_name=config_name, overrides=list(overrides))
    finally:
        if saved is not None:
            GlobalHydra.instance().initialize(saved)
    if config_name == "config":
        validate_config(cfg)
    return cfg


def build_env(cfg=None, *, num_envs: int | None = None, seed: int | None = None, **kwargs):
    """The training env: from a config (``compose_config``/a run's), or from keywords
    (``task=...`` plus any :func:`msvf_rl.envs.make_env` option). ``num_envs`` and ``seed``
    default to the config's (keywords: 1 and 0). Returns a ``TransformedEnv`` whose
    observation has ``pose``, ``force``, ``x_hat``, ``force_normalised`` and ``step_count``."""
    from torchrl.envs import StepCounter

    from msvf_rl.envs import make_env
    from msvf_rl.training import ppo

    if cfg is not None:
        if "task" in kwargs:
            raise TypeError("give either cfg or task=..., not both")
        # force_obs: so that env.policy_keys says what the config's residual reads
        return ppo.build_env(cfg, num_envs=cfg.num_envs if num_envs is None else num_envs,
                             seed=cfg.seed if seed is None else seed,
                             overrides={"force_obs": bool(cfg.force_obs), **kwargs})
    if "task" not in kwargs:
        raise TypeError("build_env needs a config or task=<name>")
    env = make_env(kwargs.pop("task"), num_envs=1 if num_envs is None else num_envs,
                   seed=0 if seed is None else seed, **kwargs)
    env.append_transform(StepCounter())
    return env


@dataclass
class Models:
    """``actor``: the stochastic ``ProbabilisticActor`` (TensorDict in, writes ``action``,
    ``loc``, ``scale``, ``nominal``, ``residual``, ``action_log_prob``); ``deterministic``: its
    mean action as a plain module ``f(*inputs) -> action`` reading ``input_keys`` in order
    (a copy: reload it after training the actor); ``critic``: the state-value ``ValueOperator``
    (``state_value``, in return units); ``value_norm``: the critic's running return
    normaliser (None without ``ppo.normalize_value``)."""

    actor: nn.Module
    deterministic: nn.Module
    critic: nn.Module
    value_norm: nn.Module | None
    input_keys: list[str]
    info: dict


def _env_info(env) -> dict:
    from msvf_rl.training.ppo import env_info

    return env_info(env)


def build_actor(cfg=None, env=None, *, info: dict | None = None, **policy_kwargs) -> Models:
    """Actor (stochastic and deterministic) and critic for ``env`` (or its ``info``, the
    dict :func:`msvf_rl.training.ppo.env_info` returns, as saved in every checkpoint).

    With ``cfg`` (a training config): exactly the models ``msvf_rl.train`` builds. Without:
    :func:`msvf_rl.modules.make_actor` keywords (``method`` (default "msvf_residual"),
    ``msvf_kwargs``, ``lam``, ``spec``, ...; the task-dependent ones come from the env or info)
    and the default critic on the residual's keys (``env.policy_keys``: ``pose``, plus
    ``force_normalised`` for an env made with ``force_obs=True``).
    """
    from msvf_rl.export import deterministic_policy
    from msvf_rl.modules import make_actor, make_critic

    if info is None:
        if env is None:
            raise TypeError("build_actor needs env=... or info=...")
        info = _env_info(env)
    if cfg is not None:
        if policy_kwargs:
            raise TypeError(f"give either cfg or make_actor keywords, not both (got {sorted(policy_kwargs)})")
        from msvf_rl.training.ppo import build_models

        actor, critic, value_norm = build_models(cfg, info)
    else:
        # the env's force_obs decides what the residual reads, as in training
        kw = dict(method="msvf_residual", residual_keys=tuple(getattr(env, "policy_keys", ("pose",))))
        kw.update(policy_kwargs)
        keys = tuple(kw["residual_keys"])
        in_dim = sum(info["pose_dim"] if k == "pose" else info["force_dim"] for k in keys)
        actor = make_actor(manifold=info["manifold"], command_dim=info["command_dim"], gain_dim=info["gain_dim"],
                           residual_in_dim=in_dim, **kw)
        critic, value_norm = make_critic(keys, in_dim), None
    det = deterministic_policy(actor)
    return Models(actor, det, critic, value_norm, list(det.input_keys), dict(info))


@dataclass
class LoadedPolicy:
    """A run's snapshot: ``actor`` (stochastic, weights loaded), ``deterministic`` (its mean,
    plain tensors in ``input_keys`` order), the run's ``cfg`` and task ``info``, ``epoch``."""

    actor: nn.Module
    deterministic: nn.Module
    input_keys: list[str]
    cfg: object
    info: dict
    epoch: int


_INFO_KEYS = {"manifold", "command_dim", "gain_dim", "max_steps", "command_limits", "pose_dim", "force_dim",
              "has_quaternion"}


def load_policy(run_dir, epoch: int | None = None) -> LoadedPolicy:
    """Load ``<run_dir>/policy/epoch_<epoch>.pt`` (default: the last snapshot) into the actor
    the run's ``config.yaml`` describes. The task info is read from the checkpoint (no env is
    built) when it holds every field (checkpoints written before ``command_limits`` was saved
    build a one-env env to read it)."""
    from msvf_rl.training.run_files import load_run_snapshot

    cfg, epoch, state = load_run_snapshot(Path(run_dir), epoch)
    info = state.get("info")
    # Older checkpoints saved fewer fields (no command_limits before nominal_limit existed).
    if info is None or not _INFO_KEYS <= set(info):
        env = build_env(cfg, num_envs=1)
        try:
            info = _env_info(env)
        finally:
            env.close()
    from msvf_rl.export import deterministic_policy
    from msvf_rl.training.ppo import build_models

    actor, _, _ = build_models(cfg, info)
    actor.load_state_dict(state["actor"])
    actor.eval()
    det = deterministic_policy(actor)
    return LoadedPolicy(actor, det, list(det.input_keys), cfg, dict(info), epoch)
