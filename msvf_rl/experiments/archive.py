"""The durable copy of a grid: each run mirrored into ``<archive>/<entry>/<method>/seed_<s>``
(committed, e.g. docs/results/runs) and restored from there into a fresh working copy."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from msvf_rl.experiments.grid import RunSpec
from msvf_rl.experiments.state import (TRAIN_COMMANDS, archived_commands, eval_results, evaluated_snapshots,
                                       merged_commands, snapshots, state_of, train_commands)
from msvf_rl.training.run_files import atomic_write_text, epoch_of

ARCHIVED = ("config.yaml", "git.json", "versions.json", "metrics.csv")
# The runs a sitting moved aside to train anew (``<run>.replaced-<time>``): their env steps and
# wall time still count in the budget, but their directories are not archived, so the figures are
# kept in this ledger (``<root>/replaced.json``, mirrored as ``<archive>/replaced.json``).
REPLACED = "replaced.json"


def read_replaced(path: Path) -> list[dict]:
    """The ledger at ``path`` (a root's or an archive's ``replaced.json``); [] if there is none."""
    return json.loads(path.read_text()) if path.is_file() else []


def record_replaced(root: Path, aside: Path) -> None:
    """Add the run moved aside to ``aside`` to ``root``'s ledger: its key, env steps, wall time."""
    from msvf_rl.training.report import find_runs

    ledger = [e for e in read_replaced(root / REPLACED) if e["path"] != str(aside)]
    for r in find_runs([aside], variants=False):  # the ledger keys runs as the studies do
        ledger.append(dict(path=str(aside), env=r.env, method=r.method, block=r.block, seed=r.seed,
                           frames=r.frames, wall_s=r.wall_s))
    atomic_write_text(root / REPLACED, json.dumps(ledger, indent=2))


def _merge_replaced(src: Path, dest: Path) -> None:
    """Union of two ledgers (by path) into ``dest``."""
    theirs = read_replaced(src)
    if not theirs:
        return
    mine = read_replaced(dest)
    known = {e["path"] for e in mine}
    merged = mine + [e for e in theirs if e["path"] not in known]
    if len(merged) != len(mine):
        dest.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(dest, json.dumps(merged, indent=2))


def archive_runs(root: Path, grid_runs: list[RunSpec], dest: Path) -> int:
    """Mirror every started run into ``dest/<entry>/<method>/seed_<s>``: resolved config,
    versions, git commit, per-epoch metrics, training commands, every evaluation result and the
    last policy snapshot (enough for ``python -m msvf_rl.evaluate|record|plot_fields run=<that
    dir>``), a few hundred kB per run; a run short of its declared epochs (``Entry.epochs``) or
    with a snapshot its study evaluates (``Entry.evaluated_epochs``, default every one) not yet
    evaluated also keeps its training checkpoint and those snapshots, so a later sitting
    elsewhere can resume, extend or finish evaluating it. Returns the number of
    runs archived."""
    n = 0
    for g in grid_runs:
        out = dest / g.dir.relative_to(root / "runs")
        state, have = state_of(g)
        if state == "missing" or out.resolve() == g.dir.resolve():
            continue
        snaps = snapshots(g.dir)
        due = [e for e in snaps if not g.entry.evaluated_epochs or e in g.entry.evaluated_epochs]
        # Short of its epochs, or trained but killed before every snapshot its study evaluates was
        # evaluated: keep what resuming needs (the checkpoint and those snapshots), or they are lost.
        unevaluated = set(due) - set(evaluated_snapshots(g, eval_results(g)))
        short = (have < g.entry.epochs or bool(unevaluated)) and (g.dir / "checkpoint.pt").is_file()
        archived = [e for e in map(epoch_of, (out / "eval").glob("epoch_*.json")) if e is not None]
        if archived and max(archived) > max(snaps, default=0):
            print(f"[{g.id}] not archived: the archive holds a run evaluated at epoch {max(archived)}, "
                  f"this one is at {have} epochs", flush=True)
            continue
        tmp = out.with_name(out.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        (tmp / "eval").mkdir(parents=True)
        (tmp / "policy").mkdir()
        for name in ARCHIVED + (("checkpoint.pt",) if short else ()):
            if (g.dir / name).is_file():
                shutil.copy2(g.dir / name, tmp / name)
        cmds = train_commands(g)
        if _same_run(out, tmp):
            # the same run archived before keeps its commands, whatever the working copy's log still holds
            cmds = merged_commands(archived_commands(out), cmds)
        atomic_write_text(tmp / TRAIN_COMMANDS, json.dumps({"overrides": g.overrides, "commands": cmds}, indent=2))
        for res in (g.dir / "eval").glob("epoch_*.json"):
            shutil.copy2(res, tmp / "eval" / res.name)
        for e in sorted(set(due) | set(snaps[-1:])) if short else snaps[-1:]:
            shutil.copy2(g.dir / "policy" / f"epoch_{e}.pt", tmp / "policy" / f"epoch_{e}.pt")
        _carry_extras(out, tmp, g.id)
        shutil.rmtree(out, ignore_errors=True)  # a mirror: nothing stale (a replaced run's results) survives
        tmp.rename(out)
        n += 1
    _merge_replaced(root / REPLACED, dest / REPLACED)
    return n


def _same_run(a: Path, b: Path) -> bool:
    return all((a / f).is_file() and (b / f).is_file() and (a / f).read_bytes() == (b / f).read_bytes()
               for f in ("config.yaml", "git.json"))


def _carry_extras(old: Path, new: Path, run_id: str) -> None:
    """Keep what was added to an archived run beside the mirror (e.g. ``recordings/``) while it
    is the same run (same resolved config and commit); a replaced run drops them, and says so."""
    if not old.is_dir():
        return
    extras = [p for p in old.iterdir() if not (new / p.name).exists() and p.name != "checkpoint.pt"]
    if not extras:
        return
    if not _same_run(old, new):
        print(f"[{run_id}] archive: the run was replaced; dropped {sorted(p.name for p in extras)} "
              "that belonged to the old one", flush=True)
        return
    for p in extras:
        (shutil.copytree if p.is_dir() else shutil.copy2)(p, new / p.name)


def restore_runs(root: Path, grid_runs: list[RunSpec], src: Path) -> int:
    """Bring ``root`` up to the archive at ``src``, so the grid continues where the archive left
    it: a run ``root`` lacks (no checkpoint, no evaluation) is copied in; the same run (same
    resolved config and commit) trained less far here, a stale copy, is replaced by the archived
    one (what was added beside it, e.g. ``recordings/``, is kept); the same run as far or further
    here gains the archive's evaluation results it lacks. A different run here (another config or
    commit) is the working copy's own and is left as it is (and said). Returns the number of runs changed."""
    n = 0
    for g in grid_runs:
        arch = src / g.dir.relative_to(root / "runs")
        if not (arch / "config.yaml").is_file() or arch.resolve() == g.dir.resolve():
            continue
        if not (g.dir / "checkpoint.pt").is_file() and not any((g.dir / "eval").glob("epoch_*.json")):
            shutil.copytree(arch, g.dir, dirs_exist_ok=True)
            n += 1
        elif not _same_run(arch, g.dir):
            # kept, but said: a report of this root reads it, not the committed run
            print(f"[{g.id}] kept the working copy, another run than the archive's (config or commit differ; "
                  f"epoch {max(snapshots(g.dir), default=0)} here, {max(snapshots(arch), default=0)} in {arch}); "
                  f"remove {g.dir} to use the archive's", flush=True)
            continue
        elif max(snapshots(arch), default=0) > max(snapshots(g.dir), default=0):
            tmp = g.dir.with_name(g.dir.name + ".tmp")
            shutil.rmtree(tmp, ignore_errors=True)
            shutil.copytree(arch, tmp)
            _carry_extras(g.dir, tmp, g.id)
            shutil.rmtree(g.dir)  # a prefix of the archived run: its checkpoint would resume it backwards
            tmp.rename(g.dir)
            print(f"[{g.id}] restored: the archive holds this run trained to epoch {max(snapshots(g.dir))}, "
                  "the working copy was behind", flush=True)
            n += 1
        elif lacking := [r for r in (arch / "eval").glob("epoch_*.json") if not (g.dir / "eval" / r.name).exists()]:
            (g.dir / "eval").mkdir(exist_ok=True)
            for res in lacking:
                shutil.copy2(res, g.dir / "eval" / res.name)
            n += 1
    _merge_replaced(src / REPLACED, root / REPLACED)
    return n
