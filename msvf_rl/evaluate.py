"""Evaluate the snapshots of a run with the thesis protocol (section 5.1.3).

``python -m msvf_rl.evaluate run=<run_dir> episodes=1000 deterministic=false [epoch=N]``
writes ``<run_dir>/eval/epoch_<N>[_det][_noise<S>][_<tag>].json`` (``epoch=last``: the latest snapshot). Env overrides for stress tests:
``clearance=0.002``, ``+env.start_region.x=[-0.99,-0.8]`` (with ``tag=behind``),
``+env.max_steps=N`` and a mid-episode push ``+env.push.step=25 +env.push.impulse=[0.0,0.5,0.0]``
(velocity change of the object in m/s and rad/s before control step 25 of every episode;
task option ``push``, msvf_rl/envs/task_base.py; with ``tag=push``). ``noise_scale=0.3``
multiplies the policy's learned action std (result ``epoch_<N>_noise0.3.json``): how much
exploration noise a policy needs, between ``deterministic=true`` (0) and the trained policy (1).
``noise_dims=[2] tag=z`` keeps the noise only on those action dimensions (the others take the
mean action): which dimensions' noise matters. ``residual_command=false tag=nominal`` switches
the residual's command off (its gains stay): what the trained nominal does on its own.
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
import torch

from msvf_rl.training.cli import (CONF_DIR, check_composition, check_overrides, check_run_target,
                                 default_sigpipe, fail)
from msvf_rl.training.config import EVAL_ENV_OVERRIDES, ConfigError, EvaluateConfig, register_configs
from msvf_rl.training.run_files import CheckpointError, DiskFullError

PROG = "msvf_rl.evaluate"
register_configs()


@hydra.main(config_path=CONF_DIR, config_name="evaluate", version_base="1.3")
def main(ecfg) -> None:
    check_run_target(PROG, ecfg)
    if ecfg.threads > 0:  # 0: torch's default (TrainConfig.threads)
        torch.set_num_threads(ecfg.threads)
    try:
        from msvf_rl.training.evaluation import evaluate_run  # heavy imports after the checks

        evaluate_run(Path(ecfg.run), ecfg)
    except (ConfigError, CheckpointError) as exc:
        fail(PROG, str(exc))
    except DiskFullError as exc:
        fail(PROG, exc.strerror, code=1)


if __name__ == "__main__":
    default_sigpipe()
    check_overrides(PROG, sys.argv[1:], EvaluateConfig, open_keys={"env": EVAL_ENV_OVERRIDES})
    check_run_target(PROG, check_composition(PROG, sys.argv[1:], "evaluate"))
    main()
