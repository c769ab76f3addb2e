"""One sitting of the grid: train the selected runs that are not done (at most ``--max-runs``),
evaluate every snapshot (and the stress conditions), record, archive and report after each run;
the ``--dry-run`` listing of what a sitting would do; and ``study_sitting``, the same for the
studies beside the grid (the prior ablation, off-policy vs PPO)."""

from __future__ import annotations

import shlex
import sys
import time
import traceback
from collections import defaultdict
from pathlib import Path

from msvf_rl.experiments.archive import archive_runs, record_replaced
from msvf_rl.experiments.grid import GRID, ROBUSTNESS, RunSpec, expand
from msvf_rl.experiments.results import write_results
from msvf_rl.experiments.state import (eval_results, load_manifest, record, snapshots, state_of, stranded_at,
                                       updating_manifest)
from msvf_rl.experiments.sweep import ensure_evaluated, ensure_trained, evaluate_args, next_training


def study_sitting(chosen: list[RunSpec], specs: list[RunSpec], root: Path, archive: Path, out: Path,
                  episodes: int, max_runs: int | None, evaluate, markdown, prepare=None) -> list[str]:
    """Train (at most ``max_runs``) and ``evaluate(run, episodes)`` the ``chosen`` runs of a
    study, archiving each run and rewriting ``out`` (``markdown(specs)``, the study's section
    over all its runs) after it; returns one line per failure, training or evaluation (the
    other runs go on). A run whose training failed still has its existing snapshots evaluated.
    ``prepare(run)``, if given, runs before a run trains (e.g. fitting the prior it starts from)."""
    from msvf_rl.training.run_files import atomic_write_text

    failures, trained = [], 0
    for r in chosen:
        state, have = state_of(r)
        try:
            if state != "done":
                if max_runs is not None and trained >= max_runs:
                    continue
                if prepare is not None:
                    prepare(r)
                t0 = time.time()
                print(f"[{r.id}] {state} ({have}/{r.epochs}): training ...", flush=True)
                ensure_trained(r.dir, r.overrides, r.epochs)
                trained += 1
                print(f"[{r.id}] trained, {(time.time() - t0) / 60:.1f} min", flush=True)
        except Exception as exc:  # one failing run must not stop the sitting
            failures.append(f"{r.id}: {exc}")
            traceback.print_exc()
        # A run whose training failed (e.g. diverged at epoch 48) still has its earlier snapshots:
        # they are evaluated as any run's are, and the report shows how far it got.
        try:
            evaluate(r, episodes)
        except Exception as exc:
            failures.append(f"{r.id}: {exc}")
            traceback.print_exc()
        archive_runs(root, [r], archive)
        atomic_write_text(out, markdown(specs))
    return failures


def extra_overrides(args) -> list[str]:
    """The training overrides a sitting adds to every run (``--num-envs``, ``--set``)."""
    return ([f"num_envs={args.num_envs}"] if args.num_envs else []) + list(args.set or [])


def train_and_evaluate(runs: list[RunSpec], args, root: Path) -> list[str]:
    """Train and evaluate ``runs``; returns one line per failed run (the others go on)."""
    trained, failures = 0, []
    for r in runs:
        state, have = state_of(r)
        old = load_manifest(root)["runs"].get(r.id, {}).get("overrides")
        if state != "missing" and old is not None and old != r.overrides:
            print(f"[{r.id}] note: started with overrides {old}; a resumed run keeps them "
                  f"(this invocation declares {r.overrides})", flush=True)
        try:
            if state != "done":
                if args.max_runs is not None and trained >= args.max_runs:
                    continue
                if state == "missing" and r.dir.is_dir() and any(r.dir.iterdir()):
                    # A restored shorter run without a checkpoint cannot be extended: start over,
                    # keeping the old files aside (its results stay archived until this one is).
                    aside = r.dir.with_name(f"{r.dir.name}.replaced-{int(time.time())}")
                    r.dir.rename(aside)
                    record_replaced(root, aside)
                    print(f"[{r.id}] has no checkpoint to resume from: moved to {aside}, training anew", flush=True)
                t0 = time.time()
                print(f"[{r.id}] {state} ({have}/{r.epochs} epochs): training ...", flush=True)
                status = ensure_trained(r.dir, r.overrides, r.epochs)
                trained += 1
                print(f"[{r.id}] {status}, {(time.time() - t0) / 60:.1f} min", flush=True)
            last = [e for e in snapshots(r.dir) if e <= r.epochs]
            for e in last:
                ensure_evaluated(r.dir, e, args.episodes)
            if args.robustness and last:
                for c in ROBUSTNESS.get(r.entry.env, []):
                    c.evaluate(r.dir, last[-1], args.robustness_episodes)
            res = eval_results(r)
            if last and f"epoch_{last[-1]}" in res:
                x = res[f"epoch_{last[-1]}"]
                print(f"[{r.id}] epoch {last[-1]}: success {x['success_rate']:.3f}, "
                      f"mean steps {x['mean_steps']:.1f}", flush=True)
            error = None
        except Exception as exc:  # one failing run must not stop the sitting
            failures.append(f"{r.id}: {exc}")
            print(f"[{r.id}] FAILED: {exc}", flush=True)
            traceback.print_exc()
            error = str(exc)
        with updating_manifest(root) as manifest:
            record(manifest, r, error=error)
        if args.archive is not None:
            archive_runs(root, [r], args.archive)
        if not args.no_docs:
            write_results(root, args.docs, expand(GRID, root, args.epochs, extra_overrides(args)), args)
    return failures


def _display(cmd: list[str]) -> str:
    return shlex.join(["python" if c == sys.executable else c for c in cmd])


def dry_run(runs: list[RunSpec], args) -> None:
    """Print each run's state and the commands a sitting would run for it."""
    counts = defaultdict(int)
    for r in runs:
        state, have = state_of(r)
        counts[state] += 1
        snaps = [e for e in snapshots(r.dir) if e <= r.epochs] if state == "done" else []
        res = eval_results(r)
        n_eval = sum(f"epoch_{e}" in res for e in snaps)
        label = {"done": "done", "missing": "missing", "partial": f"partial {have} epochs"}[state]
        if (at := stranded_at(r)) is not None:
            label += f" (evaluated @{at}, no checkpoint: trains anew)"
        step = next_training(r.dir, r.overrides, r.epochs, "<time>") if state != "done" else None
        if step and step.action == "anew":
            label += " (restored without its replay buffer: trains anew)"
        line = f"{r.id:<46} {label:<22}"
        if state == "done":
            line += f" evaluated {n_eval}/{len(snaps)} snapshots"
            conds = ROBUSTNESS.get(r.entry.env, [])
            if conds and snaps:
                line += f", robustness {sum(c.result_key(snaps[-1]) in res for c in conds)}/{len(conds)}"
        print(line)
        if step:
            print("    train: " + _display(step.command))
        print("    eval:  " + " ".join(["python", *evaluate_args(r.dir, "<each snapshot>", args.episodes)]))
        if args.robustness:
            for c in ROBUSTNESS.get(r.entry.env, []):
                print("    robustness: " + c.command(r.dir, "<last>", args.robustness_episodes))
    print(f"\n{len(runs)} runs selected: {counts['done']} done, {counts['partial']} partial, "
          f"{counts['missing']} missing" + (f"; this invocation would train at most {args.max_runs}"
                                            if args.max_runs is not None else ""))
