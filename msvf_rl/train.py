"""Train a policy: ``python -m msvf_rl.train env=box2d policy=msvf_residual vic=false``.

Sweeps: ``python -m msvf_rl.train -m seed='range(3)' policy=mlp,msvf_residual``
(``hydra/launcher=joblib`` for parallel local runs, ``hydra/launcher=slurm`` on a cluster).
Resume: ``python -m msvf_rl.train resume=<run_dir>``.
"""

from __future__ import annotations

import multiprocessing
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf

from msvf_rl.training.cli import CONF_DIR, check_composition, check_overrides, fail
from msvf_rl.training.config import ConfigError, TrainConfig, register_configs, validate_config
from msvf_rl.training.run_files import CheckpointError, load_run_config

PROG = "msvf_rl.train"
register_configs()


@hydra.main(config_path=CONF_DIR, config_name="config", version_base="1.3")
def main(cfg) -> float | None:
    # ParallelEnv workers and joblib (loky) workers must not fork a process holding torch threads.
    multiprocessing.set_start_method("spawn", force=True)
    from msvf_rl.training.ppo import load_resume_state, train  # heavy imports after arg checks

    try:
        resume_state = None
        if cfg.resume:
            run_dir = Path(cfg.resume)
            saved = load_run_config(run_dir)
            resume_state = load_resume_state(run_dir)
            # The run continues with its own configuration; only its epoch budget may grow.
            overridden = {o.split("=", 1)[0] for o in HydraConfig.get().overrides.task}
            epochs = cfg.epochs if "epochs" in overridden else saved.epochs
            cfg = OmegaConf.merge(OmegaConf.structured(TrainConfig), saved)
            cfg.epochs = epochs
            cfg.resume = str(run_dir)
            if resume_state["epoch"] >= cfg.epochs:
                print(f"{PROG}: {run_dir} already finished {resume_state['epoch']} epochs", file=sys.stderr)
                return None
        else:
            run_dir = Path(HydraConfig.get().runtime.output_dir)
        validate_config(cfg)
        if resume_state is None:
            from msvf_rl.training.pretrain import prior_config

            prior_config(cfg)  # the MSVF options of policy.nominal_init's checkpoint
    except (ConfigError, CheckpointError) as exc:
        fail(PROG, str(exc))
    try:
        row = train(cfg, run_dir, resume_state=resume_state)
    except ConfigError as exc:
        fail(PROG, str(exc))
    print(f"{PROG}: run directory {run_dir}")
    return row.get("eval_success") if row else None


if __name__ == "__main__":
    check_overrides(PROG, sys.argv[1:], TrainConfig, groups=("env", "policy", "ppo", "experiment"))
    check_composition(PROG, sys.argv[1:], "config")
    main()
