"""Evaluation with the thesis protocol (section 5.1.3).

Every environment of the batch runs its share of the episodes back to back, each until it
inserts or hits the step limit; steps-to-insert counts the step limit for failures, as in thesis
tables 5.1/5.2.
"""

from __future__ import annotations

import contextlib
import json
import math
import re
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from omegaconf import OmegaConf
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from msvf_rl.training.config import EVAL_ENV_OVERRIDES, ConfigError, TrainConfig, validate_config
from msvf_rl.training.run_files import (CheckpointError, atomic_write_text, load_checkpoint, load_run_config,
                                        result_path, select_epoch, snapshots)


@dataclass
class EpisodeStats:
    episodes: int
    deterministic: bool
    success_rate: float
    mean_steps: float  # steps to insert, failures counted as the step limit
    mean_steps_success: float | None  # over successful episodes only
    max_steps: int
    unstable: int  # episodes ended by a physics blow-up
    # Where the failed episodes ended: the goal-frame error x_hat (m, rad) of their last state,
    # per dim its median and 10th / 90th percentiles (None: no failure, or no x_hat). Tells a
    # policy that jams at the opening (one tight cluster) from one that never gets there.
    failures_end: dict | None = None
    steps: list[int] = field(default_factory=list, repr=False)
    success: list[bool] = field(default_factory=list, repr=False)

    @classmethod
    def from_rounds(cls, steps: torch.Tensor, success: torch.Tensor, *, deterministic: bool, max_steps: int,
                    unstable: int, final_x_hat: torch.Tensor | None = None) -> "EpisodeStats":
        """From (rounds, envs) tables of steps and success; -1 steps: a round an env did not run.
        ``final_x_hat``: (rounds, envs, dim), each episode's last goal-frame error."""
        valid = steps >= 0
        steps_all, success_all = steps[valid].tolist(), success[valid].tolist()  # row-major: episode order
        ok = [s for s, k in zip(steps_all, success_all) if k]
        failures_end = None
        if final_x_hat is not None:
            x = final_x_hat[valid & ~success].double()
            x = x[torch.isfinite(x).all(-1)]  # a physics blow-up's last state says nothing
            if len(x):
                q = torch.quantile(x, torch.tensor([0.1, 0.5, 0.9], dtype=x.dtype), dim=0)
                failures_end = {"episodes": len(x), **{name: [round(v, 5) for v in row.tolist()] for name, row
                                                       in zip(("x_hat_p10", "x_hat_median", "x_hat_p90"), q)}}
        return cls(
            episodes=len(steps_all),
            deterministic=deterministic,
            success_rate=sum(success_all) / len(success_all),
            mean_steps=sum(steps_all) / len(steps_all),
            mean_steps_success=(sum(ok) / len(ok)) if ok else None,
            max_steps=max_steps,
            unstable=unstable,
            failures_end=failures_end,
            steps=steps_all,
            success=success_all,
        )

    def to_dict(self, with_episodes: bool = False) -> dict:
        d = asdict(self)
        if not with_episodes:
            d.pop("steps"), d.pop("success")
        return d


def _flat(td: TensorDictBase, key) -> torch.Tensor:
    return td.get(key).reshape(-1)


@torch.no_grad()
def run_episodes(env, policy, episodes: int, deterministic: bool, max_steps: int,
                 progress: str | None = None) -> EpisodeStats:
    """Run ``episodes`` episodes of ``policy`` on the batched ``env`` of n envs.

    Env i runs episodes i, i + n, i + 2n, ... back to back (the env resets itself when an
    episode ends), so a failing episode holds up only its own env instead of the whole batch,
    and the start states an env draws depend only on the seed, not on how long the episodes
    were: every policy evaluated after the same ``env.set_seed`` sees the same starts. Results
    are listed in episode order (k-th round, env i = episode k n + i).

    ``progress``: the description of a bar over the finished episodes (None: no bar), so a
    long evaluation (minutes on a Franka task) shows that it moves."""
    if episodes < 1:
        raise ValueError(f"episodes={episodes}: need at least 1")
    n = math.prod(env.batch_size)
    quota = torch.tensor([episodes // n + (i < episodes % n) for i in range(n)])
    done_count = torch.zeros(n, dtype=torch.long)
    t_episode = torch.zeros(n, dtype=torch.long)
    steps = torch.full((int(quota.max()), n), -1, dtype=torch.long)
    success = torch.zeros((int(quota.max()), n), dtype=torch.bool)
    final_x_hat = None  # (rounds, envs, dim), where the env observes x_hat
    unstable = 0
    explore = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    bar = None
    if progress is not None:
        from msvf_rl.training.logs import progress_bar

        bar = progress_bar(episodes, progress, "episode", leave=False)
    with set_exploration_type(explore), (bar if bar is not None else contextlib.nullcontext()):  # closes the bar
        td = env.reset()
        # Each env's episodes end within max_steps + 1 steps each: a bound against a done flag
        # that never comes.
        for _ in range(int(quota.max()) * (max_steps + 1)):
            td = policy(td)
            td, td_next = env.step_and_maybe_reset(td)
            t_episode += 1
            done = _flat(td, ("next", "done")).cpu()
            counted = done & (done_count < quota)
            if counted.any():
                succ = _flat(td, ("next", "success")).cpu()
                idx = counted.nonzero().squeeze(-1)
                success[done_count[idx], idx] = succ[idx]
                if ("next", "x_hat") in td.keys(True):
                    x_end = td.get(("next", "x_hat")).reshape(n, -1).cpu()
                    if final_x_hat is None:
                        final_x_hat = torch.full((int(quota.max()), n, x_end.shape[-1]), float("nan"))
                    final_x_hat[done_count[idx], idx] = x_end[idx].float()
                steps[done_count[idx], idx] = torch.where(succ[idx], t_episode[idx], torch.full_like(idx, max_steps))
                if ("next", "unstable") in td.keys(True):
                    unstable += int((_flat(td, ("next", "unstable")).cpu() & counted).sum())
                done_count += counted.long()
                if bar is not None:
                    bar.update(int(counted.sum()))
            t_episode[done] = 0
            if bool((done_count >= quota).all()):
                break
            td = td_next
        else:
            raise RuntimeError(f"evaluation did not finish {episodes} episodes within the step limit {max_steps}")
    return EpisodeStats.from_rounds(steps, success, deterministic=deterministic, max_steps=max_steps,
                                    unstable=unstable, final_x_hat=final_x_hat)


# ----------------------------------------------------------------------------- evaluating a run's snapshots
EVALUATE_PROG = "msvf_rl.evaluate"
# noise_dims: the dims without noise get their std times this (under 1e-6 m/s: the mean action
# in effect; a zero std is not a valid Normal).
MEAN_ACTION_STD_FACTOR = 1e-6


def evaluation_config(run_dir: Path, ecfg):
    """The run's training config with the evaluation's env overrides (clearance, start region,
    step limit) applied and validated; returns it and the push option (or None)."""
    cfg = OmegaConf.merge(OmegaConf.structured(TrainConfig), load_run_config(run_dir))
    if ecfg.clearance is not None:
        cfg.clearance = ecfg.clearance
    overrides = OmegaConf.to_container(ecfg.env, resolve=True)
    for key in overrides:
        if key not in EVAL_ENV_OVERRIDES:
            raise ConfigError(f"env.{key} is not an evaluation override; "
                              f"valid: {', '.join('env.' + k for k in EVAL_ENV_OVERRIDES)}")
    push = overrides.get("push")
    if push is not None and (not isinstance(push, dict) or set(push) != {"step", "impulse"}):
        raise ConfigError(f"env.push={push!r} is not valid; give env.push.step=<control step> and "
                          "env.push.impulse=[velocity change per task dim]")
    changed = [f"env.{k}" for k in overrides] + (["clearance"] if ecfg.clearance is not None else [])
    if changed and not ecfg.tag:
        # the untagged file is the policy's own result on its training task, which reports read
        verb = "changes" if len(changed) == 1 else "change"
        raise ConfigError(f"{', '.join(changed)} {verb} the task the policy is evaluated on: give a tag=<name> "
                          "for the result file (e.g. tag=stress), so it does not overwrite the policy's own result")
    if "start_region" in overrides:
        cfg.env.start_region = overrides["start_region"]
    if "max_steps" in overrides:
        cfg.env.max_steps = overrides["max_steps"]
    validate_config(cfg)
    return cfg, push


def noise_settings(ecfg) -> tuple[float, list[int] | None]:
    """(noise_scale, noise_dims) of an evaluation config, validated."""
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
    return noise, dims


# A tag is one file-name word; its first "_"-part may not read as the name's own parts
# (``_det``, ``_noise<S>``), or ``tag=det`` sampled would overwrite the mean action's result.
_TAG = re.compile(r"[A-Za-z0-9][A-Za-z0-9.-]*(_[A-Za-z0-9.-]+)*")
_TAG_TAKEN = re.compile(r"(det|noise[0-9][0-9.e+-]*)(_.*)?")


def check_tag(tag) -> str:
    """``tag`` of an evaluation config: a suffix of the result file name, validated."""
    tag = "" if tag is None else str(tag)
    if tag and not _TAG.fullmatch(tag):
        raise ConfigError(f"tag={tag!r} is not valid; give letters, digits, '.', '-' and '_' "
                          "(it names the result file eval/epoch_N[_det][_noiseS]_<tag>.json), e.g. tag=behind")
    if _TAG_TAKEN.fullmatch(tag):
        raise ConfigError(f"tag={tag!r} is not valid: the result file's name would read as another "
                          "evaluation's (_det: the mean action, _noise<S>: a scaled std); give another tag")
    return tag


def check_residual_command(ecfg) -> bool:
    """``residual_command`` of an evaluation config: false needs a tag for its result file."""
    on = bool(ecfg.residual_command)
    if not on and not ecfg.tag:
        raise ConfigError("residual_command=false needs a tag=<name> for its result file "
                          "(e.g. tag=nominal), so it does not overwrite the policy's own result")
    return on


def std_factors(noise: float, dims: list[int] | None, action_dim: int):
    """The action-std multiplier: ``noise`` on every dim, or only on ``dims`` (the others take
    the mean action in effect)."""
    if dims is None:
        return noise
    if not dims or any(not 0 <= d < action_dim for d in dims):
        raise ConfigError(f"noise_dims={dims} is not valid; give action dimensions in 0..{action_dim - 1}")
    return [noise if d in dims else MEAN_ACTION_STD_FACTOR for d in range(action_dim)]


def evaluate_run(run_dir: Path, ecfg) -> list[dict]:
    """Evaluate the snapshots of ``run_dir`` (all, or ``ecfg.epoch``) and write one result file
    each (``run_files.result_path``); returns the results. ``ecfg``: an ``EvaluateConfig``."""
    from msvf_rl.build import build_env, build_models, env_info
    from msvf_rl.modules import scale_action_std, switch_off_residual_command

    run_dir = Path(run_dir)
    check_tag(ecfg.tag)
    cfg, push = evaluation_config(run_dir, ecfg)
    noise, dims = noise_settings(ecfg)
    residual_on = check_residual_command(ecfg)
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
        factors = std_factors(noise, dims, info["command_dim"] + info["gain_dim"])
        if not residual_on:  # lam is not in the state dict: loading a snapshot keeps it off
            try:
                switch_off_residual_command(actor)
            except ValueError as exc:
                raise ConfigError(str(exc)) from exc
        for epoch, state in states.items():
            actor.load_state_dict(state["actor"])
            if factors != 1.0:
                scale_action_std(actor, factors)
            env.set_seed(ecfg.seed)  # every snapshot sees the same start states
            torch.manual_seed(ecfg.seed)
            # A bar on a terminal only: scripts that capture the output (the experiments runner)
            # get the one result line per snapshot.
            stats = run_episodes(env, actor, ecfg.episodes, ecfg.deterministic, info["max_steps"],
                                 progress=f"{EVALUATE_PROG} epoch {epoch}" if sys.stderr.isatty() else None)
            res = _result_record(epoch, stats, run_dir, cfg, ecfg, push, noise, dims)
            atomic_write_text(result_path(run_dir, epoch, ecfg.deterministic, ecfg.tag, noise),
                              json.dumps(res, indent=2))
            print(f"{EVALUATE_PROG}: epoch {epoch}: success {res['success_rate']:.3f}, mean steps "
                  f"{res['mean_steps']:.2f} ({res['episodes']} episodes{', deterministic' if ecfg.deterministic else ''}"
                  f"{f', action std x {noise:g}' if noise != 1.0 else ''}"
                  f"{f', noise only on dims {dims}' if dims is not None else ''}"
                  f"{', residual command off' if not residual_on else ''})")
            if res["failures_end"] is not None:
                fe = res["failures_end"]
                print(f"{EVALUATE_PROG}: epoch {epoch}: the {fe['episodes']} failures end at goal-frame error "
                      f"x_hat median {fe['x_hat_median']} (10-90 %: {fe['x_hat_p10']} to {fe['x_hat_p90']}; m, rad)")
            results.append(res)
    finally:
        env.close()
    return results


def _result_record(epoch: int, stats: EpisodeStats, run_dir: Path, cfg, ecfg, push, noise: float, dims) -> dict:
    return {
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
        "residual_command": bool(ecfg.residual_command),
        "eval_seed": ecfg.seed,
        # Results without this field ran one episode per env per round (same estimator, but
        # starts after the first round depended on episode lengths).
        "protocol": "back_to_back",
        "tag": ecfg.tag,
        "command": f"python -m {EVALUATE_PROG} " + " ".join(sys.argv[1:]),
    }
