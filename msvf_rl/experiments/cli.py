"""The command lines of the reproduction grid (``grid_main``: ``python benchmarks/reproduce.py``
or ``python -m msvf_rl.experiments grid``) and of the prior ablation (``ablation_main``:
``python benchmarks/prior_ablation.py`` or ``python -m msvf_rl.experiments ablation``)."""

from __future__ import annotations

import argparse
import datetime
import sys
from pathlib import Path

from msvf_rl.experiments import ablation, offpolicy, priors
from msvf_rl.experiments.archive import archive_runs, restore_runs
from msvf_rl.experiments.grid import GRID, expand, select, selection_words, unknown_words
from msvf_rl.experiments.results import write_results
from msvf_rl.experiments.runner import dry_run, extra_overrides, study_sitting, train_and_evaluate
from msvf_rl.experiments.state import state_of, updating_manifest
from msvf_rl.experiments.sweep import next_training
from msvf_rl.training.run_files import atomic_write_text

ROOT = Path("outputs/reproduce")
DOCS = Path("docs/results.md")
ARCHIVE = Path("docs/results/runs")  # the archive of ROOT (committed: the grid's durable state)
EPISODES = 1000
ABLATION_ROOT = Path("outputs/ablation")
ABLATION_ARCHIVE = Path("docs/results/ablation")
ABLATION_OUT = Path("docs/results/prior_ablation.md")
OFFPOLICY_ROOT = Path("outputs/offpolicy")
OFFPOLICY_ARCHIVE = Path("docs/results/offpolicy")
OFFPOLICY_OUT = Path("docs/results/offpolicy.md")
PRIORS_ROOT = Path("outputs/priors")
PRIORS_ARCHIVE = Path("docs/results/priors")
PRIORS_OUT = Path("docs/results/priors_study.md")

GRID_USAGE = """Reproduce the thesis' comparison (tables 5.1 and 5.2) and test robustness beyond it.

    python benchmarks/reproduce.py --dry-run                     # the grid, each run's state, the commands
    python benchmarks/reproduce.py --only box2d --max-runs 4     # one sitting: train <= 4 runs, evaluate
    python benchmarks/reproduce.py --robustness                  # + stress tests of every finished run
    python benchmarks/reproduce.py --report-only                 # only rewrite docs/results.md

The grid (``GRID`` in msvf_rl/experiments/grid.py, a list of entries: env x methods x seeds x epochs +
training overrides) is trained with ``msvf_rl.experiments.sweep``: every run lives in a fixed directory
``<root>/runs/<entry>/<method>/seed_<s>``, so a second invocation skips finished runs, resumes
interrupted ones from their last epoch checkpoint and starts missing ones; ``<root>/grid.json``
records the declared overrides, the state and the commands of every run (``--root``,
default outputs/reproduce). A finished run's snapshots (every 50 epochs) are each evaluated
with ``python -m msvf_rl.evaluate`` (``--episodes``, default 1,000 stochastic episodes, as in
the thesis); ``--robustness`` also evaluates its last snapshot under the stress conditions of
``ROBUSTNESS`` (tagged result files), including the mean action (``MEAN_ACTION``,
``epoch_N_det``). Every invocation except ``--dry-run`` ends by writing
``--docs`` (default docs/results.md, learning curves into docs/results/) from whatever part
of the grid is finished: our tables beside the thesis' tables 5.1 / 5.2, the robustness
table, the grid state (missing cells), the budget, env steps and wall time per run, and the
exact training and evaluation commands behind every number.

Durable state: ``--root`` (under outputs/, ignored by git) is a working copy. Each run is
mirrored, after every evaluation and at the end of every invocation, into the archive
(``--archive``, default docs/results/runs when ``--root`` is the default, else none): resolved
config, versions, git commit, metrics, the training commands, every evaluation result and the
last policy snapshot, plus the training checkpoint and every snapshot while a run is short of
its declared epochs, so it can resume. Committing the archive keeps the grid across machines:
every invocation first restores runs missing under ``--root`` from it.

Selection: ``--only`` takes words matched against a run's entry name, env, method, block
(baseline, vic) and ``seed_<s>``; commas inside a word mean "or", several words "and"
(``--only box2d,box3d msvf_residual``). ``--max-runs N`` trains at most N runs in this
invocation (finished runs do not count; their missing evaluations are still done).
``--epochs``, ``--num-envs`` and ``--set KEY=VALUE ...`` override the declared budget and
training options (for tiny test grids; use them with their own ``--root``); every ``--set`` is
checked against each selected run's configuration before anything runs.
"""

ABLATION_USAGE = """What makes the stable prior help: the residual-authority / MSVF-gain ablation (issue #23).

    python benchmarks/prior_ablation.py --dry-run              # the arms, each run's state
    python benchmarks/prior_ablation.py --max-runs 2           # one sitting: train <= 2 runs, evaluate
    python benchmarks/prior_ablation.py --only box3d seed_0    # a selection (words as reproduce.py --only)
    python benchmarks/prior_ablation.py --report-only          # only rewrite the markdown section

On ``box3d`` and ``franka_box``, 3 seeds, 150 epochs each (thesis PPO settings), snapshots
every 25 epochs, every snapshot evaluated with 1,000 stochastic episodes (``python -m
msvf_rl.evaluate``, eval seed 12345), the arms of ``ARMS`` (msvf_rl/experiments/ablation.py):

- linear_residual as in the grid, and with the nominal scaled into the velocity limits
  (``policy.nominal_limit=true``);
- msvf_residual as in the grid, limited, limited + uncapped gain (``speed=min_softplus``),
  the thesis-faithful MSVF (``speed=softplus center=penalty lipschitz=false``) and that one
  limited.

Runs are trained and resumed with the same machinery as the reproduction grid (``reproduce.py``:
``msvf_rl.experiments``), in ``--root`` (default outputs/ablation) and mirrored into the
archive ``docs/results/ablation`` after every evaluation, so a fresh clone continues the
ablation. Every invocation except ``--dry-run`` writes ``--out`` (default
docs/results/prior_ablation.md; ``reproduce.py`` includes it in docs/results.md as "What makes
the prior help"): success and steps with 95 % intervals over seeds at @25, @50, @100, @150,
per seed the first snapshot with success >= 0.95, the MSVF diagnostics (metrics.csv, the
epoch-150 batch) and whether any MSVF arm separates from the best linear arm.
"""


def grid_parser(prog: str | None = None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=GRID_USAGE.split("\n\n")[0],
                                epilog=GRID_USAGE.split("\n\n", 2)[2],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=ROOT, help=f"grid directory (default {ROOT})")
    p.add_argument("--docs", type=Path, default=DOCS, help=f"results file (default {DOCS}; PNGs into its results/)")
    p.add_argument("--only", nargs="+", default=[], metavar="WORD", help="select runs (see below)")
    p.add_argument("--max-runs", type=int, default=None, help="train at most N runs in this invocation")
    p.add_argument("--epochs", type=int, default=None, help="epochs of every run instead of the declared ones")
    p.add_argument("--num-envs", type=int, default=None, help="num_envs of every run (default: the thesis' 100)")
    p.add_argument("--set", nargs="+", metavar="KEY=VALUE", help="extra python -m msvf_rl.train overrides of every run")
    p.add_argument("--episodes", type=int, default=EPISODES, help="evaluation episodes per snapshot")
    p.add_argument("--robustness", action="store_true", help="also evaluate the stress conditions (ROBUSTNESS)")
    p.add_argument("--robustness-episodes", type=int, default=None, help="episodes per condition (default --episodes)")
    p.add_argument("--dry-run", action="store_true", help="print each run's state and commands; run nothing")
    p.add_argument("--report-only", action="store_true", help="only write --docs from the runs there are")
    p.add_argument("--no-docs", action="store_true", help="do not write --docs")
    p.add_argument("--archive", type=Path, default=None, metavar="DIR",
                   help=f"mirror every run into DIR and restore from it (default {ARCHIVE} with the default --root)")
    p.add_argument("--no-archive", action="store_true", help="neither mirror into nor restore from an archive")
    return p


def check_counts(p: argparse.ArgumentParser, args) -> None:
    """``--epochs 0`` (or a negative count) once reached the dry run and the train commands.
    ``--max-runs 0`` is valid: it trains nothing and does the missing evaluations."""
    for name in ("epochs", "num_envs", "episodes", "robustness_episodes"):
        value = getattr(args, name, None)
        if value is not None and value <= 0:
            p.error(f"--{name.replace('_', '-')} {value} is not valid; it must be > 0")
    if getattr(args, "max_runs", None) is not None and args.max_runs < 0:
        p.error(f"--max-runs {args.max_runs} is not valid; it must be >= 0 (0: evaluate, train nothing)")


# What a sitting sets in every run's train command itself, and the option that says it instead
SITTING_KEYS = {"epochs": "--epochs", "num_envs": "--num-envs", "env": "--only", "policy": "--only",
                "seed": "--only", "resume": None, "hydra.run.dir": "--root", "progress": None}


def check_set(p: argparse.ArgumentParser, args, runs) -> None:
    """``--set`` overrides, checked against every selected run's configuration before any runs:
    ``--set epochs=50`` lost to the declared budget later on the command line, and a misspelt
    key failed each run in turn (after the runs before it had trained)."""
    from msvf_rl.api import compose_config
    from msvf_rl.training.config import ConfigError

    for o in args.set or []:
        if "=" not in o:
            p.error(f"--set {o!r} is not KEY=VALUE (a python -m msvf_rl.train override)")
        key = o.split("=", 1)[0].lstrip("+~")
        if key in SITTING_KEYS:
            instead = f"; use {SITTING_KEYS[key]}" if SITTING_KEYS[key] else ""
            p.error(f"--set {o}: the sitting sets {key} of every run itself{instead}")
    if not args.set:
        return
    checked = set()
    for r in runs:
        key = tuple(o for o in r.overrides if not o.startswith("seed="))  # a cell's seeds share it
        if key in checked:
            continue
        checked.add(key)
        try:
            compose_config([*r.overrides, f"epochs={r.epochs}"])
        except ConfigError as exc:
            p.error(f"--set {' '.join(args.set)}: {r.id}: {exc}")


def grid_main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """``python benchmarks/reproduce.py [options]``; returns the exit status (1 if a run failed)."""
    p = grid_parser(prog)
    args = p.parse_args(argv)
    if args.no_archive:
        args.archive = None
    elif args.archive is None and args.root == ROOT:
        args.archive = ARCHIVE
    check_counts(p, args)
    args.robustness_episodes = args.robustness_episodes or args.episodes
    declared = expand(GRID, args.root)
    bad = unknown_words(declared, args.only)
    if bad:
        p.error(f"--only: unknown word(s) {bad}; valid: {sorted(selection_words(declared))}")
    grid_runs = expand(GRID, args.root, args.epochs, extra_overrides(args))
    runs = select(grid_runs, args.only)
    if not args.report_only:
        check_set(p, args, runs)
    if args.archive is not None and args.archive.is_dir():
        restored = restore_runs(args.root, grid_runs, args.archive)
        if restored:
            print(f"restored {restored} runs from {args.archive}", flush=True)
    if args.dry_run:
        dry_run(runs, args)
        return 0
    failures = []
    if not args.report_only:
        with updating_manifest(args.root) as manifest:
            manifest["sittings"].append({"started": datetime.datetime.now().isoformat(timespec="seconds"),
                                         "argv": sys.argv[1:] if argv is None else argv})
        failures = train_and_evaluate(runs, args, args.root)
    if not args.no_docs:
        write_results(args.root, args.docs, grid_runs, args)
        print(f"wrote {args.docs}", flush=True)
    if args.archive is not None:
        # A training sitting mirrors only its own runs: another sitting may be writing the rest.
        mirrored = grid_runs if args.report_only else runs
        print(f"archived {archive_runs(args.root, mirrored, args.archive)} runs into {args.archive}", flush=True)
    for f in failures:
        print(f"FAILED {f}", file=sys.stderr)
    return 1 if failures else 0


def study_parser(prog: str | None, description: str, root: Path, archive: Path, out: Path, epochs: int,
                 episodes: int) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--root", type=Path, default=root)
    p.add_argument("--archive", type=Path, default=archive)
    p.add_argument("--out", type=Path, default=out)
    p.add_argument("--only", nargs="*", default=[])
    p.add_argument("--epochs", type=int, default=epochs, help=f"epochs per run (default {epochs})")
    p.add_argument("--max-runs", type=int, default=None)
    p.add_argument("--episodes", type=int, default=episodes)
    p.add_argument("--dry-run", action="store_true")
    p.add_argument("--report-only", action="store_true")
    return p


def study_main(p: argparse.ArgumentParser, argv: list[str] | None, runs, evaluate, markdown,
               prepare=None) -> int:
    """A study beside the grid: its runs (``runs(root, epochs)``), restored from the archive,
    selected, listed (``--dry-run``) or trained and evaluated (``evaluate``, after
    ``prepare(args)(run)`` where given), then its section (``markdown``) written; returns the
    exit status (1 if a run failed)."""
    args = p.parse_args(argv)
    check_counts(p, args)
    specs = runs(args.root, args.epochs)
    bad = unknown_words(specs, args.only)
    if bad:
        p.error(f"--only: unknown word(s) {bad}; valid: {sorted(selection_words(specs))}")
    restore_runs(args.root, specs, args.archive)
    chosen = select(specs, args.only)
    if args.dry_run:
        for r in chosen:
            state, have = state_of(r)
            anew = state != "done" and next_training(r.dir, r.overrides, r.epochs, "<time>").action == "anew"
            note = "; restored without its replay buffer: trains anew" if anew else ""
            print(f"{r.id}: {state} ({have}/{r.epochs}{note})  python -m msvf_rl.train {' '.join(r.overrides)}")
        return 0
    failures = [] if args.report_only else study_sitting(chosen, specs, args.root, args.archive, args.out,
                                                         args.episodes, args.max_runs, evaluate, markdown,
                                                         prepare(args) if prepare else None)
    atomic_write_text(args.out, markdown(specs))
    print(f"wrote {args.out}")
    for f in failures:
        print("FAILED:", f)
    return 1 if failures else 0


def ablation_parser(prog: str | None = None) -> argparse.ArgumentParser:
    return study_parser(prog, ABLATION_USAGE.split("\n\n")[0], ABLATION_ROOT, ABLATION_ARCHIVE, ABLATION_OUT,
                        ablation.EPOCHS, ablation.EPISODES)


def ablation_main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """``python benchmarks/prior_ablation.py [options]``; returns the exit status (1 if a run failed)."""
    return study_main(ablation_parser(prog), argv, ablation.ablation_runs, ablation.evaluate_ablation,
                      ablation.markdown)


def offpolicy_main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """``python benchmarks/offpolicy.py [options]`` (msvf_rl.experiments.offpolicy); returns the
    exit status (1 if a run failed). ``--epochs 1000`` extends the runs to the 1M-step budget."""
    p = study_parser(prog, offpolicy.__doc__.split("\n\n")[0], OFFPOLICY_ROOT, OFFPOLICY_ARCHIVE, OFFPOLICY_OUT,
                     offpolicy.EPOCHS, offpolicy.EPISODES)
    return study_main(p, argv, offpolicy.offpolicy_runs, offpolicy.evaluate_offpolicy, offpolicy.markdown)


def priors_main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """``python benchmarks/priors_from_demos.py [options]`` (msvf_rl.experiments.priors):
    residual PPO from priors fitted to demonstrations, beside PPO from scratch and the
    behaviour-cloned MLP; returns the exit status (1 if a run failed)."""
    p = study_parser(prog, priors.__doc__.split("\n\n")[0], PRIORS_ROOT, PRIORS_ARCHIVE, PRIORS_OUT,
                     priors.EPOCHS, priors.EPISODES)
    args, _ = p.parse_known_args(argv)
    priors.restore_priors(args.root, args.archive)
    return study_main(p, argv, priors.priors_runs, priors.evaluate_priors,
                      lambda specs: priors.markdown(specs, args.root), lambda a: priors.prepare(a.root, a.archive))
