"""The command line shared by ``python -m msvf_rl.record``, ``plot_fields`` and ``plot_gains``:
override checks, Hydra on conf/record.yaml, one error line on failure."""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
import torch  # before mujoco and dm_control: STACK_NOTES

from msvf_rl.recording.video import configure_headless_gl
from msvf_rl.training.cli import CONF_DIR, check_composition, check_overrides, check_run_target, default_sigpipe, fail
from msvf_rl.training.config import ConfigError, RecordConfig, register_configs
from msvf_rl.training.run_files import CheckpointError

register_configs()


def run_command(prog: str, action, rcfg) -> None:
    """Shared body of the record / plot entry points: checks, then one error line on failure."""
    check_run_target(prog, rcfg)
    if rcfg.threads > 0:  # 0: torch's default (TrainConfig.threads)
        torch.set_num_threads(rcfg.threads)
    try:
        action(Path(rcfg.run), rcfg, prog)
    except (ConfigError, CheckpointError) as exc:
        fail(prog, str(exc))


def entry_point(prog: str, action):
    """``python -m`` entry of one command: override checks, then Hydra on conf/record.yaml."""
    @hydra.main(config_path=CONF_DIR, config_name="record", version_base="1.3")
    def main(rcfg) -> None:
        run_command(prog, action, rcfg)

    default_sigpipe()
    # First: the GL backend is fixed when mujoco is imported (torchrl.envs imports it too).
    configure_headless_gl()
    check_overrides(prog, sys.argv[1:], RecordConfig)
    check_run_target(prog, check_composition(prog, sys.argv[1:], "record"))
    main()
