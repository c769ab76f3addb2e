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

# The factory (msvf_rl/build.py) is the one place that builds env, actor and critic; the API
# re-exports it under the documented names.
from msvf_rl.build import Models, build_actor, build_env

__all__ = ["CONFIG_DIR", "compose_config", "build_env", "build_actor", "load_policy", "Models", "LoadedPolicy"]

# The packaged Hydra configs (msvf_rl/conf in the wheel; the repository's conf/ in a checkout,
# mapped to the same package by pyproject.toml).
from msvf_rl.training.cli import CONF_DIR as CONFIG_DIR  # noqa: E402


def compose_config(overrides: list[str] | tuple[str, ...] = (), config_name: str = "config", *,
                   return_hydra_config: bool = False, validate: bool = True):
    """The training config (``conf/config.yaml`` with ``overrides``, as on the command line,
    e.g. ``["env=box3d", "vic=true", "policy.lam=0.5"]``), typed and validated. Registers the
    schemas and runs Hydra's compose API itself, so it works in any process (it does not touch
    an already initialised Hydra). ``return_hydra_config``: with the ``hydra`` node too (the
    sweeper's and launcher's settings, as ``python -m msvf_rl.train -m`` sees them).
    Override keys and values are checked as on the command line: a misspelt or ``+`` key the
    config does not read, a value of the wrong type or a missing group option (``env=box9``)
    is a ``ConfigError`` with the command line's message. ``validate=False``: composed and typed
    only, for a caller that edits the config first and then runs
    ``msvf_rl.training.config.validate_config`` itself."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    from msvf_rl.training.cli import composition_problem, override_problem
    from msvf_rl.training.config import (CONFIG_GROUPS, ConfigError, TrainConfig, check_algo_overrides, register_configs,
                                         validate_config)

    if validate and config_name == "config":
        # the CLI's check: Hydra would take "+ppo.entropy_coeff=0" silently and answer "vicc=true"
        # with "use +vicc=true"
        problem = override_problem(overrides, TrainConfig, CONFIG_GROUPS)
        if problem:
            raise ConfigError(problem)
    register_configs()
    if GlobalHydra.instance().is_initialized():
        # e.g. inside a @hydra.main app: compose with a fresh instance, then restore it
        saved = GlobalHydra.instance().hydra
        GlobalHydra.instance().clear()
    else:
        saved = None
    try:
        with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
            cfg = compose(config_name=config_name, overrides=list(overrides), return_hydra_config=return_hydra_config)
    except (HydraException, OmegaConfBaseException) as exc:  # epochs=abc, env=box9: the CLI's line
        raise ConfigError(composition_problem(exc, list(overrides))) from exc
    finally:
        if saved is not None:
            GlobalHydra.instance().initialize(saved)
    if validate and config_name == "config":
        validate_config(cfg)
        # ppo.* with algo=sac, sac.demo_ratio without sac.demos: read by nothing, as on the command line
        check_algo_overrides(cfg, [o.split("=", 1)[0] for o in overrides if "=" in o])
    return cfg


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


def load_policy(run_dir, epoch: int | str | None = None) -> LoadedPolicy:
    """Load ``<run_dir>/policy/epoch_<epoch>.pt`` (default or ``"last"``: the last snapshot)
    into the actor the run's ``config.yaml`` describes. The task info is read from the checkpoint (no env is
    built) when it holds every field (checkpoints written before ``command_limits`` was saved
    build a one-env env to read it)."""
    from msvf_rl.build import ENV_INFO_KEYS, env_info, load_actor
    from msvf_rl.export import deterministic_policy
    from msvf_rl.training.run_files import load_run_snapshot

    cfg, epoch, state = load_run_snapshot(Path(run_dir), epoch)
    info = state.get("info")
    # Older checkpoints saved fewer fields (no command_limits before nominal_limit existed).
    if info is None or not ENV_INFO_KEYS <= set(info):
        env = build_env(cfg, num_envs=1)
        try:
            info = env_info(env)
        finally:
            env.close()
    actor = load_actor(cfg, info, state["actor"])
    det = deterministic_policy(actor)
    return LoadedPolicy(actor, det, list(det.input_keys), cfg, dict(info), epoch)
