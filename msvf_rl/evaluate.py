"""Evaluate the snapshots of a run with the thesis protocol (section 5.1.3).

``python -m msvf_rl.evaluate run=<run_dir> episodes=1000 deterministic=false [epoch=N]``
writes ``<run_dir>/eval/epoch_<N>[_det][_noise<S>][_<tag>].json`` (``epoch=last``: the latest snapshot). Env overrides for stress tests:
``clearance=0.002``, ``+env.start_region.x=[-0.99,-0.8]`` (with ``tag=behind``),
``env.max_steps=N`` and a mid-episode push ``+env.push.step=25 +env.push.impulse=[0.0,0.5,0.0]``
(velocity change of the object in m/s and rad/s before control step 25 of every episode;
task option ``push``, msvf_rl/envs/task_base.py; with ``tag=push``). ``noise_scale=0.3``
multiplies the policy's learned action std (result ``epoch_<N>_noise0.3.json``): how much
exploration noise a policy needs, between ``deterministic=true`` (0) and the trained policy (1).
``noise_dims=[2] tag=z`` keeps the noise only on those action dimensions (the others take the
mean action): which dimensions' noise matters.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import hydra
import torch
from omegaconf import OmegaConf

from msvf_rl.training.cli import CONF_DIR, check_composition, check_overrides, check_run_target, fail
from msvf_rl.training.config import ConfigError, EvaluateConfig, TrainConfig, register_configs, validate_config
from msvf_rl.training.run_files import (CheckpointError, DiskFullError, atomic_write_text, load_checkpoint,
                                        load_run_config, result_path, snapshots)

PROG = "msvf_rl.evaluate"
# noise_dims: the dims without noise get their std times this (under 1e-6 m/s: the mean action
# in effect; a zero std is not a valid Normal).
MEAN_ACTION_STD_FACTOR = 1e-6
register_configs()


def select_epoch(epoch, snaps: dict[int, Path], run_dir: Path) -> int:
    """``epoch=N`` or ``epoch=last`` (the latest snapshot, whatever the run's length)."""
    if str(epoch) == "last":
        return max(snaps)
    try:
        n = int(str(epoch))
    except ValueError:
        raise ConfigError(f"epoch={epoch} is not valid; give a snapshot epoch (available: {list(snaps)}) "
                          "or epoch=last") from None
    if n not in snaps:
        raise CheckpointError(f"epoch={n} has no snapshot in {run_dir}; available: {list(snaps)} (or epoch=last)")
    return n


def evaluate_run(run_dir: Path, ecfg) -> list[dict]:
    from msvf_rl.modules import scale_action_std
    from msvf_rl.training.evaluation import run_episodes
    from msvf_rl.build import build_env, build_models, env_info

    run_dir = Path(run_dir)
    cfg = OmegaConf.merge(OmegaConf.structured(TrainConfig), load_run_config(run_dir))
    if ecfg.clearance is not None:
        cfg.clearance = ecfg.clearance
    overrides = OmegaConf.to_container(ecfg.env, resolve=True)
    for key in overrides:
        if key not in ("start_region", "max_steps", "push"):
            raise ConfigError(f"env.{key} is not an evaluation override; "
                              "valid: env.start_region, env.max_steps, env.push")
    push = overrides.get("push")
    if push is not None and (not isinstance(push, dict) or set(push) != {"step", "impulse"}):
        raise ConfigError(f"env.push={push!r} is not valid; give env.push.step=<control step> and "
                          "env.push.impulse=[velocity change per task dim]")
    if "start_region" in overrides:
        cfg.env.start_region = overrides["start_region"]
    if "max_steps" in overrides:
        cfg.env.max_steps = overrides["max_steps"]
    validate_config(cfg)
    noise = float(ecfg.noise_scale)
    if not (math.isfinite(noise) and noise > 0):
        raise ConfigError(f"noise_scale={ecfg.noise_scale} is not valid; it must be a finite number > 0 "
                          "(deterministic=true evaluates the mean action)")
    if ecfg.deterministic and noise != 1.0:
        raise ConfigError(f"noise_scale={ecfg.noise_scale} has no effect with deterministic=true; "
                          "give one of them")
    dims = None if ecfg.noise_dims is None else list(ecfg.noise_dims)
    if dims is not None and (ecfg.deterministic or not ecfg.tag):
        raise ConfigError(f"noise_dims={dims} needs deterministic=false and a tag=<name> for its result file")
    snaps = snapshots(run_dir)
    if not snaps:
        raise CheckpointError(f"{str(run_dir)!r} has no policy snapshots (policy/epoch_N.pt)")
    if ecfg.epoch is not None:
        epoch = select_epoch(ecfg.epoch, snaps, run_dir)
        snaps = {epoch: snaps[epoch]}
    # Load every snapshot first: a corrupt file fails before any result is written.
    states = {e: load_checkpoint(p, required=("format", "actor")) for e, p in snaps.items()}

    try:
        env = build_env(cfg, num_envs=min(ecfg.num_envs, ecfg.episodes), seed=ecfg.seed,
                        **({} if push is None else {"push": push}))
    except ValueError as exc:  # e.g. a push impulse of the wrong length for the task
        raise ConfigError(str(exc)) from exc
    info = env_info(env)
    actor, _, _ = build_models(cfg, info)
    results = []
    try:
        factors = noise
        if dims is not None:
            action_dim = info["command_dim"] + info["gain_dim"]
            if not dims or any(not 0 <= d < action_dim for d in dims):
                raise ConfigError(f"noise_dims={dims} is not valid; give action dimensions in 0..{action_dim - 1}")
            factors = [noise if d in dims else MEAN_ACTION_STD_FACTOR for d in range(action_dim)]
        for epoch, state in states.items():
            actor.load_state_dict(state["actor"])
            if factors != 1.0:
                scale_action_std(actor, factors)
            env.set_seed(ecfg.seed)  # every snapshot sees the same start states
            torch.manual_seed(ecfg.seed)
            # A bar on a terminal only: scripts that capture the output (benchmarks/reproduce.py)
            # get the one result line per snapshot.
            stats = run_episodes(env, actor, ecfg.episodes, ecfg.deterministic, info["max_steps"],
                                 progress=f"{PROG} epoch {epoch}" if sys.stderr.isatty() else None)
            res = {
                "epoch": epoch,
                **stats.to_dict(),
                "run": str(run_dir),
                "env": cfg.env.name,
                "method": cfg.policy.method,
                "seed": cfg.seed,
                "clearance": cfg.clearance,
                "start_region": OmegaConf.to_container(cfg.env.start_region),
                "push": push,
                "noise_scale": noise,
                "noise_dims": dims,
                "eval_seed": ecfg.seed,
                # Results without this field ran one episode per env per round (same estimator,
                # but starts after the first round depended on episode lengths).
                "protocol": "back_to_back",
                "tag": ecfg.tag,
                "command": "python -m msvf_rl.evaluate " + " ".join(sys.argv[1:]),
            }
            atomic_write_text(result_path(run_dir, epoch, ecfg.deterministic, ecfg.tag, noise), json.dumps(res, indent=2))
            print(f"{PROG}: epoch {epoch}: success {res['success_rate']:.3f}, mean steps {res['mean_steps']:.2f} "
                  f"({res['episodes']} episodes{', deterministic' if ecfg.deterministic else ''}"
                  f"{f', action std x {noise:g}' if noise != 1.0 else ''}"
                  f"{f', noise only on dims {dims}' if dims is not None else ''})")
            results.append(res)
    finally:
        env.close()
    return results


@hydra.main(config_path=CONF_DIR, config_name="evaluate", version_base="1.3")
def main(ecfg) -> None:
    check_run_target(PROG, ecfg)
    if ecfg.threads > 0:  # 0: torch's default (TrainConfig.threads)
        torch.set_num_threads(ecfg.threads)
    try:
        evaluate_run(Path(ecfg.run), ecfg)
    except (ConfigError, CheckpointError) as exc:
        fail(PROG, str(exc))
    except DiskFullError as exc:
        fail(PROG, exc.strerror, code=1)


if __name__ == "__main__":
    check_overrides(PROG, sys.argv[1:], EvaluateConfig)
    check_run_target(PROG, check_composition(PROG, sys.argv[1:], "evaluate"))
    main()
