"""Where a grid run stands, read from its directory, and the grid's state file ``grid.json``.

A run directory is ``<root>/runs/<entry>/<method>/seed_<s>``; it is "done" with a checkpoint
at its epochs (or, restored from the archive, which keeps no checkpoint of a finished run, with
its last snapshot evaluated), "partial" with a checkpoint short of them, else "missing".
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import shlex
import sys
from pathlib import Path

from msvf_rl.experiments.grid import RunSpec
from msvf_rl.experiments.sweep import TRAIN_COMMANDS, finished_epochs
from msvf_rl.training import run_files
from msvf_rl.training.run_files import atomic_write_text


def snapshots(run_dir: Path) -> list[int]:
    """The epochs of a run's policy snapshots, ascending."""
    return sorted(run_files.snapshots(run_dir))


def state_of(r: RunSpec) -> tuple[str, int]:
    """("done" | "partial" | "missing", epochs trained)."""
    have = finished_epochs(r.dir) if (r.dir / "checkpoint.pt").is_file() else 0
    if have == 0 and (r.dir / "policy" / f"epoch_{r.epochs}.pt").is_file() \
            and (r.dir / "eval" / f"epoch_{r.epochs}.json").is_file():
        return "done", r.epochs  # restored from the archive, which keeps no checkpoint of a finished run
    if have >= r.epochs:
        return "done", have
    return ("partial", have) if have > 0 else ("missing", 0)


def logged_commands(log: Path) -> list[str]:
    """The commands sweep ran for a run (its log holds a ``$ <command>`` line per call)."""
    if not log.is_file():
        return []
    py = shlex.quote(sys.executable)
    return [ln[2:].replace(py, "python", 1) for ln in log.read_text(errors="replace").splitlines()
            if ln.startswith("$ ")]


def archived_commands(run_dir: Path) -> list[str]:
    """The commands of ``run_dir``'s ``train_commands.json`` (an archived run, or one restored
    from the archive); [] without one."""
    path = run_dir / TRAIN_COMMANDS
    return json.loads(path.read_text())["commands"] if path.is_file() else []


def merged_commands(kept: list[str], new: list[str]) -> list[str]:
    """``kept``, then the commands of ``new`` it lacks, in order."""
    return kept + [c for c in new if c not in kept]


def train_commands(r: RunSpec) -> list[str]:
    """The run's training commands: those archived with it (a run restored from the archive
    holds them), then those of its log here that they lack. A restored run resumed in a fresh
    working copy logs only its resume commands; taking the log alone lost the command that
    started the run."""
    return merged_commands(archived_commands(r.dir), logged_commands(r.dir.parent / f"{r.dir.name}.log"))


def eval_results(r: RunSpec) -> dict[str, dict]:
    """Result file name (epoch_N[_tag]) -> evaluation result."""
    return {p.stem: json.loads(p.read_text()) for p in sorted((r.dir / "eval").glob("epoch_*.json"))}


def evaluated_snapshots(r: RunSpec, res: dict[str, dict]) -> list[int]:
    """The run's snapshots with an (untagged) result in ``res``: the last is the run's end, or
    where a shorter sitting (--epochs) stopped."""
    return [e for e in snapshots(r.dir) if e <= r.epochs and f"epoch_{e}" in res]


def stranded_at(r: RunSpec) -> int | None:
    """The last evaluated epoch of a run restored from the archive short of its epochs without a
    checkpoint ("missing": it cannot resume, but its results count), else None."""
    if state_of(r)[0] != "missing":
        return None
    evaluated = evaluated_snapshots(r, eval_results(r))
    return evaluated[-1] if evaluated else None


# ----------------------------------------------------------------------------- grid state file
def load_manifest(root: Path) -> dict:
    path = root / "grid.json"
    return json.loads(path.read_text()) if path.is_file() else {"runs": {}, "sittings": []}


@contextlib.contextmanager
def updating_manifest(root: Path):
    """grid.json read, changed and written under an exclusive lock: two sittings with disjoint
    ``--only`` selections may run side by side (each keeps the other's run entries)."""
    root.mkdir(parents=True, exist_ok=True)
    with open(root / "grid.json.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        manifest = load_manifest(root)
        yield manifest
        atomic_write_text(root / "grid.json", json.dumps(manifest, indent=2))


def record(manifest: dict, r: RunSpec, **kw) -> None:
    """Write run ``r``'s state, commands and ``kw`` into its ``manifest`` entry."""
    state, have = state_of(r)
    entry = manifest["runs"].setdefault(r.id, {})
    entry.update(dir=str(r.dir), env=r.entry.env, method=r.method, block=r.block, seed=r.seed,
                 epochs_planned=r.epochs, epochs_done=have, state=state,
                 train_commands=train_commands(r), **kw)
    entry.setdefault("overrides", r.overrides)  # the overrides the run was started with
