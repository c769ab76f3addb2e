"""``python -m msvf_rl.pretrain demos=<dir|recording.mcap> [policy.msvf.<option>=...] [out=<file>]``

Fits the MSVF nominal to demonstrations (``msvf_rl.training.pretrain.fit_msvf``), writes a
nominal checkpoint with its fit error (default ``<demos>/nominal.pt``), then runs the fitted
nominal alone in the task (``eval_episodes`` episodes, default 1,000; 0 skips) and prints its
success and steps. Train from it with ``python -m msvf_rl.train env=<task> policy=msvf_residual
policy.nominal_limit=true policy.nominal_init=<out> [policy.freeze_nominal=true]``.

``demos=<a>,<b>`` fits to several sets at once (e.g. demonstrations from the training region and
from behind the fixture; same task), ``out`` then required; the first set's env options (its
start region) are those of the evaluation.

Options: ``env=<task>`` (needed for an MCAP recording made elsewhere, whose metadata does not
name its task; else read from the demonstrations and checked), ``learn_rotation`` (must match the demonstrations), ``iterations`` (2000), ``lr``,
``seed``, ``eval_episodes``, ``num_envs``, ``threads``, ``overwrite`` (false: an existing
checkpoint at ``out`` is kept and the command refused), ``loss`` (``relative``, the default: each
pair's squared error divided by its target's squared size, so the slow, precise commands in front
of the opening count as much as the fast approach; ``scaled``: the plain squared error of the
limited commands, each dim scaled by its limit, which the far field dominates: seed-0 fits alone,
scaled -> relative, box3d 0.800 -> 0.993, franka_box 0.000 -> 0.897, franka_ubongo 0.561 -> 1.000,
of 1,000 episodes each). ``policy.msvf`` defaults to ``speed=min_softplus`` (a gain without
a cap, so the fitted field can be as fast as the demonstrator near the goal) and ``latent_gain=diagonal`` (one convergence rate per direction:
an isotropic MSVF approaches the goal along straight lines and cannot line the object up
before it reaches the opening; measured in docs/results.md "Priors from demonstrations");
any MSVFNominal option may be given.
"""

from __future__ import annotations

import json
import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Optional

from msvf_rl.registry import FIT_LOSSES
from msvf_rl.training.cli import default_sigpipe, fail, parse_dotlist

PROG = "msvf_rl.pretrain"


@dataclass
class PretrainPolicy:
    msvf: Dict[str, Any] = field(default_factory=lambda: {"speed": "min_softplus", "latent_gain": "diagonal"})


@dataclass
class PretrainConfig:
    demos: Optional[str] = None
    env: Optional[str] = None
    learn_rotation: bool = True
    out: Optional[str] = None
    policy: PretrainPolicy = field(default_factory=PretrainPolicy)
    iterations: int = 2000
    lr: float = 3e-3
    loss: str = "relative"
    seed: int = 0
    eval_episodes: int = 1000
    num_envs: int = 100
    threads: int = 1
    progress: bool = True
    overwrite: bool = False  # replace an existing checkpoint at out (runs may name it as nominal_init)


def main(argv: list[str]) -> None:
    cfg = parse_dotlist(PROG, argv, PretrainConfig, doc=__doc__)
    if not cfg.demos:
        fail(PROG, "demos=<dir> is required (written by python -m msvf_rl.demos, or an .mcap recording)")
    if cfg.iterations < 1 or cfg.eval_episodes < 0 or cfg.num_envs < 1:
        fail(PROG, f"iterations={cfg.iterations} (>= 1), eval_episodes={cfg.eval_episodes} (>= 0) and "
                   f"num_envs={cfg.num_envs} (>= 1) must be valid")
    if cfg.loss not in FIT_LOSSES:
        fail(PROG, f"loss={cfg.loss!r} is not valid; choose one of {list(FIT_LOSSES)}")
    import torch
    from omegaconf import OmegaConf

    from msvf_rl.demos import DemoError, load_demos
    from msvf_rl.envs import make_env
    from msvf_rl.modules import find_msvf, make_actor
    from msvf_rl.modules.nominal import msvf_from_options
    from msvf_rl.training.evaluation import run_episodes
    from msvf_rl.training.pretrain import fit_msvf, save_nominal

    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    several = "," in cfg.demos
    if several and not cfg.out:
        fail(PROG, f"demos={cfg.demos!r} names several sets: give out=<file> for the nominal checkpoint")
    demos_path = Path(cfg.demos.split(",")[0])
    try:
        td, meta = load_demos(cfg.demos, task=cfg.env)
    except DemoError as exc:
        fail(PROG, str(exc))
    task = meta["task"]
    manifold = meta["manifold"]
    if not cfg.learn_rotation:
        fail(PROG, "learn_rotation=false: the demonstrations hold full-pose commands; fit a full-pose prior")
    msvf_kwargs = OmegaConf.to_container(cfg.policy.msvf, resolve=True)
    try:
        msvf = msvf_from_options(msvf_kwargs, manifold)
    except ValueError as exc:
        fail(PROG, str(exc))
    out = Path(cfg.out) if cfg.out else (demos_path / "nominal.pt" if demos_path.is_dir()
                                         else demos_path.with_suffix(".nominal.pt"))
    if out.suffix != ".pt":  # out=fit.json was overwritten by its own report (fit.json beside fit.pt)
        fail(PROG, f"out={out} is not valid; it must end in .pt (the checkpoint; the fit's report is written "
                   f"beside it as {out.stem}.json)")
    if out.exists() and not cfg.overwrite:
        # training runs name it (policy.nominal_init=<out>): a new fit there would change what
        # their configuration starts from, without a word
        fail(PROG, f"out={out} already holds a nominal checkpoint; give another out= or overwrite=true "
                   "to replace it (nothing was written)")
    # The env gives the limits (and checks the task exists) before minutes of fitting.
    env = make_env(task, num_envs=min(cfg.num_envs, max(cfg.eval_episodes, 1)), seed=cfg.seed + 1,
                   **meta.get("env_options", {}))
    try:
        limits = tuple(env.base_env.command_limits)
        if cfg.eval_episodes and env.base_env.gain_dim:  # before minutes of fitting, not after
            fail(PROG, "the demonstrations were recorded with vic=true; the nominal alone outputs no gains, so it "
                       "cannot be run in their env: give eval_episodes=0 (nothing was written)")
        n_eps = len(set(td["episode"].tolist()))
        n_ok = len(set(td["episode"][td["episode_success"]].tolist()))
        if n_ok == 0:  # a recording of a policy that never inserted is accepted as demonstrations too
            print(f"{PROG}: note: none of the {n_eps} demonstrations inserted; the prior is fitted to what "
                  "they did", flush=True)
        try:
            fit = fit_msvf(msvf, td["x_hat"], td["command"], limits, iterations=cfg.iterations, lr=cfg.lr,
                           seed=cfg.seed, progress=cfg.progress, loss=cfg.loss)
        except FloatingPointError as exc:
            fail(PROG, f"{exc}; nothing written")
        print(f"{PROG}: {task}: fitted to {fit['transitions']} transitions of {n_eps} demonstrations "
              f"({n_ok} inserted) in "
              f"{fit['fit_seconds']:.1f} s: error {fit['initial_error']:.4f} -> {fit['final_error']:.4f}, "
              f"median cosine {fit['median_cosine']:.3f}")
        if cfg.eval_episodes:
            actor = make_actor("msvf", manifold, env.base_env.command_dim, 0, residual_in_dim=0,
                               msvf_kwargs=msvf_kwargs, nominal_limits=limits)
            find_msvf(actor).load_state_dict(msvf.state_dict())
            stats = run_episodes(env, actor, cfg.eval_episodes, True, env.base_env.max_steps)
            fit["nominal_alone"] = stats.to_dict()
            print(f"{PROG}: the fitted nominal alone: success {stats.success_rate:.3f}, mean steps "
                  f"{stats.mean_steps:.1f} ({stats.episodes} episodes)")
    finally:
        env.close()
    save_nominal(out, msvf, task=task, msvf_kwargs=msvf_kwargs, limits=limits, fit=fit, demos=str(cfg.demos))
    (out.with_suffix(".json")).write_text(json.dumps({"task": task, "manifold": manifold, "msvf": msvf_kwargs,
                                                      "command": "python -m msvf_rl.pretrain " + " ".join(argv),
                                                      **fit}, indent=2))
    print(f"{PROG}: wrote {out}")
    # the setting the prior was fitted in (nominal_limit) is one a train command must repeat
    print(f"{PROG}: train from it: python -m msvf_rl.train env={task} policy=msvf_residual "
          f"policy.nominal_limit=true {shlex.quote(f'policy.nominal_init={out}')}")


if __name__ == "__main__":
    default_sigpipe()
    main(sys.argv[1:])
