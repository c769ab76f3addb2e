"""``python -m msvf_rl.demos env=<task> episodes=K out=<dir> [start_region.x=[a,b]] [seed=S] [noise=STD]``

Records K episodes of the task's scripted demonstrator (``msvf_rl.demos.demonstrator``) through
the same env and controller the policies use and writes them to ``out`` (the format of
``msvf_rl.demos.data``). Prints the demonstrator's success rate and steps; ``min_success``
(default 0) makes the command fail, writing nothing, when the demonstrator does worse.
``noise`` (default 0) adds Gaussian noise of that std to the executed command while the recorded
``command`` stays the demonstrator's (``msvf_rl.demos.data.record_demos``).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional

from msvf_rl.training.cli import check_counts, default_sigpipe, fail, parse_dotlist

PROG = "msvf_rl.demos"


@dataclass
class DemosConfig:
    env: str = "box2d"
    episodes: int = 10
    out: Optional[str] = None
    seed: int = 0
    num_envs: int = 10
    clearance: Optional[float] = None
    start_region: Dict[str, List[float]] = field(default_factory=dict)
    min_success: float = 0.0
    # Std of Gaussian noise on the executed command (command units); the recorded command stays
    # the demonstrator's (data.record_demos: states off its path, labelled with its correction).
    noise: float = 0.0
    threads: int = 1


def main(argv: list[str]) -> None:
    cfg = parse_dotlist(PROG, argv, DemosConfig, doc=__doc__)
    from msvf_rl.envs.registry import available_tasks

    if cfg.env not in available_tasks():
        fail(PROG, f"env={cfg.env!r} is not valid; choose one of: {', '.join(available_tasks())}")
    if not cfg.out:
        fail(PROG, "out=<dir> is required (a new directory for the demonstrations)")
    check_counts(PROG, cfg, ("episodes", "num_envs"))
    from msvf_rl.demos import DemoError, ScriptedInsertion, check_noise, demonstrator_for, record_demos, save_demos

    try:
        check_noise(cfg.noise)  # before the env is built
    except DemoError as exc:
        fail(PROG, str(exc))
    from pathlib import Path

    out = Path(cfg.out)
    if out.exists() and any(out.iterdir()):
        fail(PROG, f"out={cfg.out!r} exists and is not empty; give a new directory")
    import torch
    from omegaconf import OmegaConf

    from msvf_rl.envs import make_env

    torch.set_num_threads(cfg.threads)
    options = {}
    if cfg.clearance is not None:
        options["clearance"] = cfg.clearance
    if cfg.start_region:
        options["start_region"] = OmegaConf.to_container(cfg.start_region)
    try:
        geometry = demonstrator_for(cfg.env)
        env = make_env(cfg.env, num_envs=min(cfg.num_envs, cfg.episodes), seed=cfg.seed, **options)
    except ValueError as exc:
        fail(PROG, str(exc))
    base = env.base_env
    t0 = time.perf_counter()
    try:
        demo = ScriptedInsertion(base.manifold, geometry, base.gain_dim)
        td, summary = record_demos(env, demo, cfg.episodes, noise=cfg.noise,
                                   generator=torch.Generator().manual_seed(cfg.seed))
    finally:
        env.close()
    seconds = time.perf_counter() - t0
    print(f"{PROG}: {cfg.env}: {summary['episodes']} episodes, success {summary['success_rate']:.3f}, "
          f"mean steps {summary['mean_steps']:.1f}, {td.numel()} transitions in {seconds:.1f} s")
    if summary["success_rate"] < cfg.min_success:
        fail(PROG, f"the demonstrator's success {summary['success_rate']:.3f} is below min_success="
                   f"{cfg.min_success}; nothing written")
    meta = dict(task=cfg.env, manifold=base.manifold, seed=cfg.seed, env_options=options,
                demonstrator=dataclasses.asdict(geometry),
                record_seconds=seconds, command="python -m msvf_rl.demos " + " ".join(argv), **summary)
    try:
        save_demos(out, td, meta)
    except DemoError as exc:
        fail(PROG, str(exc))
    print(f"{PROG}: wrote {out}")


if __name__ == "__main__":
    default_sigpipe()
    main(sys.argv[1:])
