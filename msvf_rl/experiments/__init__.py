"""Experiments over many training runs: the thesis' reproduction grid and the prior ablation.

    grid.py      the grid's entries, stress conditions and run specs; ``--only`` selection
    sweep.py     train / resume / evaluate one run as subprocesses of the public commands
    state.py     where a run stands (done / partial / missing), its results; grid.json
    archive.py   mirror runs into a committed archive, restore them into a fresh working copy
    runner.py    a sitting of the grid (train, evaluate, record, archive, report) and --dry-run
    results.py   docs/results.md from the finished part of the grid
    curves.py    learning curves with 95 % bands (Wilson intervals for success rates)
    ablation.py  the prior ablation's arms, its sitting and its markdown section
    offpolicy.py SAC beside the grid's PPO runs: its runs, evaluations and section
    priors.py    residual RL from priors fitted to demonstrations: the priors, the arms, the section
    cli.py       the command lines (benchmarks/reproduce.py, benchmarks/prior_ablation.py)

``python -m msvf_rl.experiments grid ...`` is ``python benchmarks/reproduce.py ...`` and
``python -m msvf_rl.experiments ablation ...`` is ``python benchmarks/prior_ablation.py ...``.
"""

from msvf_rl.experiments.archive import archive_runs, restore_runs
from msvf_rl.experiments.cli import ablation_main, grid_main
from msvf_rl.experiments.grid import GRID, ROBUSTNESS, Condition, Entry, RunSpec, expand, select
from msvf_rl.experiments.results import write_results
from msvf_rl.experiments.state import eval_results, snapshots, state_of
from msvf_rl.experiments.sweep import ensure_evaluated, ensure_trained, finished_epochs

__all__ = ["GRID", "ROBUSTNESS", "Condition", "Entry", "RunSpec", "ablation_main", "archive_runs", "ensure_evaluated",
           "ensure_trained", "eval_results", "expand", "finished_epochs", "grid_main", "restore_runs", "select",
           "snapshots", "state_of", "write_results"]
