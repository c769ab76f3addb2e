"""Off-policy vs PPO (issue #25): SAC with the same actor, beside the archived PPO grid runs.

On ``box2d``, ``box3d`` and ``franka_box``, ``linear_residual`` and ``msvf_residual``, seeds
``SEEDS``, ``algo=sac`` (conf/algo/sac.yaml: 1,000 env steps an epoch) with the nominal scaled
into the velocity limits, snapshots every 25 epochs (25k env steps) with the training-time
quick evaluation (100 episodes). 1,000-episode evaluations (eval seed 12345, as the grid's) of
the snapshots at the budgets ``BUDGETS`` and, in order, of every snapshot whose quick evaluation
reached ``SCREEN`` until one reaches 0.95 (the first >= 0.95 is searched among those; a
snapshot screened out is not evaluated with 1,000 episodes).

PPO's figures come from the grid's archived runs (docs/results/runs, trained on this kind of
machine): the first 1,000-episode evaluation >= 0.95 among its snapshots every 50 epochs
(500k env steps) and the wall time of that epoch from its metrics.csv. The grid kept no
snapshot at 100k / 300k env steps, so PPO has no figure at those budgets.

Runs are grid runs (``msvf_rl.experiments.grid``: block "offpolicy", same layout, resume and
archive). The archive keeps results and snapshots, not the replay chunks (tens of MB): a SAC run
resumes from its run directory under ``--root``; one restored from the archive (a fresh clone)
trains again from epoch 0 (``msvf_rl.experiments.sweep.ensure_trained``).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from msvf_rl.experiments.grid import PRE23, Entry, RunSpec, archived_grid_runs, expand
from msvf_rl.experiments.state import snapshots, state_of
from msvf_rl.experiments.sweep import ensure_evaluated
from msvf_rl.training.report import CELL_CAPTION, mean_ci_cell, step_limit

TASKS = ("box2d", "box3d", "franka_box")
METHODS = ("linear_residual", "msvf_residual")
SEEDS = (0, 1, 2)
EPOCHS = 300
FRAMES_PER_EPOCH = 1000  # conf/algo/sac.yaml: num_envs x sac.horizon (50 x 20)
BUDGETS = (100, 300)  # epochs: 100k and 300k env steps (1M: --epochs 1000)
SCREEN = 0.85
EPISODES = 1000
SAC = ("algo=sac", "policy.nominal_limit=true", "eval_every=25")


def offpolicy_entries(epochs: int = EPOCHS) -> list[Entry]:
    # PRE23: the MSVF of the grid's PPO runs it compares against (and its own, trained before #23)
    return [Entry(f"{task}_sac", task, METHODS, SEEDS, epochs, "offpolicy", SAC, method_overrides=PRE23)
            for task in TASKS]


def offpolicy_runs(root: Path, epochs: int = EPOCHS) -> list[RunSpec]:
    """Seed by seed, then task, then method: a partial set has every cell with seed 0 first."""
    specs = expand(offpolicy_entries(epochs), root)
    return sorted(specs, key=lambda r: (r.seed, TASKS.index(r.entry.env), METHODS.index(r.method)))


def _quick(run_dir: Path, epoch: int, rows: list[dict] | None = None) -> float:
    """The quick evaluation of a snapshot: eval/train_epoch_N.json, or metrics.csv's
    ``eval_success`` of that epoch (a run restored from the archive keeps only the latter);
    ``rows``: metrics.csv when the caller has read it already."""
    path = run_dir / "eval" / f"train_epoch_{epoch}.json"
    if path.is_file():
        return json.loads(path.read_text())["success_rate"]
    rows = _metrics(run_dir) if rows is None else rows
    row = next((r for r in rows if _float(r.get("epoch")) == epoch), None)
    return _float(row.get("eval_success")) if row else math.nan


def evaluate_offpolicy(r: RunSpec, episodes: int) -> None:
    """The 1,000-episode evaluations of the module docstring."""
    snaps = snapshots(r.dir)
    for e in BUDGETS:
        if e in snaps:
            ensure_evaluated(r.dir, e, episodes)
    rows = _metrics(r.dir)
    for e in snaps:
        if _quick(r.dir, e, rows) >= SCREEN and ensure_evaluated(r.dir, e, episodes)["success_rate"] >= 0.95:
            break


# ----------------------------------------------------------------------------- figures
def _metrics(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.csv"
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _float(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _evaluated(run_dir: Path) -> dict[int, dict]:
    out = {}
    for p in (run_dir / "eval").glob("epoch_*.json"):
        stem = p.stem[len("epoch_"):]
        if stem.isdigit():
            out[int(stem)] = json.loads(p.read_text())
    return out


def run_figures(run_dir: Path, frames_per_epoch: int, budgets_frames: tuple[int, ...]) -> dict:
    """first95_frames, first95_wall_min, the evaluation result at each budget (env steps), collect
    and update seconds per 1k env steps (from metrics.csv)."""
    rows = _metrics(run_dir)
    by_epoch = {int(r["epoch"]): r for r in rows}
    ev = _evaluated(run_dir)
    out: dict = {"first95_frames": None, "first95_wall_min": None, "evaluated": sorted(ev), "first95_pending": False}
    for e in sorted(ev):
        if ev[e]["success_rate"] >= 0.95:
            out["first95_frames"] = e * frames_per_epoch
            out["first95_wall_min"] = _float(by_epoch.get(e, {}).get("wall_s")) / 60
            break
    else:
        # "not reached" only once every snapshot the screen passes has its 1,000-episode result
        # (a run stopped during its evaluations is pending, not a failure)
        out["first95_pending"] = any(e not in ev and _quick(run_dir, e, rows) >= SCREEN for e in snapshots(run_dir))
    for f in budgets_frames:
        e = f // frames_per_epoch
        if f % frames_per_epoch == 0 and e in ev:
            out[f] = ev[e]
    if rows:
        frames = _float(rows[-1]["frames"])
        collect = sum(_float(r["collect_s"]) for r in rows)
        wall = _float(rows[-1]["wall_s"])
        # PPO's rows have no update_s: its epoch is collection, then the update
        update = sum(_float(r["update_s"]) for r in rows) if "update_s" in rows[0] else wall - collect
        out.update(collect_s_per_1k=collect / frames * 1000, update_s_per_1k=update / frames * 1000,
                   wall_s_per_1k=wall / frames * 1000)
        out["frames"] = int(frames)
    return out


def _ppo_dirs(task: str, method: str) -> list[Path]:
    return [r.dir for r in archived_grid_runs(f"{task}_baseline", method)]


def markdown(specs: list[RunSpec]) -> str:
    """The "Off-policy vs PPO" section of docs/benchmarks.md."""
    budgets = tuple(e * FRAMES_PER_EPOCH for e in BUDGETS)
    out = ["## Off-policy vs PPO (issue #25)", "",
           f"`python benchmarks/offpolicy.py`: SAC (`{' '.join(SAC)}`, conf/algo/sac.yaml) on "
           f"{', '.join(TASKS)} x {', '.join(METHODS)}, seeds {', '.join(map(str, SEEDS))}, beside the PPO runs of "
           "the reproduction grid (docs/results/runs, thesis settings, trained on this kind of machine: one process, "
           "`threads=1`). Success / steps: 1,000 stochastic episodes (eval seed 12345) for SAC and for PPO's "
           "snapshots (every 50 epochs = 500k env steps; none at 100k / 300k, hence `-`). "
           "First >= 0.95: env steps and training wall time (metrics.csv `wall_s`, evaluation not counted) "
           f"at the first snapshot whose 1,000-episode success reached 0.95 (SAC: snapshots every 25k env steps, "
           f"those with a quick 100-episode evaluation >= {SCREEN} evaluated in order). Cost: training seconds per "
           "1,000 env steps, split into collection (env + policy) and updates. The wall times were measured under "
           "different loads (SAC's beside up to four other training processes, PPO's on a quieter machine); "
           "`benchmarks/offpolicy_cost.py` measures both side by side (docs/benchmarks.md, \"Side by side under one "
           "load\"). "
           f"Cells: {CELL_CAPTION}.", ""]
    done = sum(state_of(r)[0] == "done" for r in specs)
    out += [f"State: {done} of {len(specs)} SAC runs trained to {specs[0].epochs if specs else EPOCHS} epochs.", ""]
    head = ("| task | method | algo | runs | success @100k | steps @100k | success @300k | steps @300k | "
            "first >= 0.95: env steps | first >= 0.95: wall min | s / 1k steps: collect | update | total |")
    out += [head, "|" + "---|" * 13]
    for task in TASKS:
        for method in METHODS:
            for algo in ("ppo", "sac"):
                if algo == "ppo":
                    figs = [run_figures(d, 10_000, budgets) for d in _ppo_dirs(task, method)]
                else:
                    figs = [run_figures(r.dir, FRAMES_PER_EPOCH, budgets) for r in specs
                            if r.entry.env == task and r.method == method and state_of(r)[0] != "missing"]
                cells = []
                for f in budgets:
                    at = [x[f] for x in figs if f in x]
                    cells.append(mean_ci_cell([a["success_rate"] for a in at], ".3f", 0.0, 1.0))
                    cells.append(mean_ci_cell([a["mean_steps"] for a in at], ".1f", 0.0, step_limit(at)))
                reached = [x for x in figs if x["first95_frames"] is not None]
                never = [x for x in figs if x["first95_frames"] is None and not x["first95_pending"]]
                pending = [x for x in figs if x["first95_frames"] is None and x["first95_pending"]]
                first = mean_ci_cell([x["first95_frames"] for x in reached], ".0f", 0.0)
                if never:
                    first += f"; not reached by {len(never)} run(s) (to {max(x.get('frames', 0) for x in never):,} steps)"
                if pending:
                    first += f"; {len(pending)} run(s) not yet evaluated (snapshots passing the quick screen)"
                wall = mean_ci_cell([x["first95_wall_min"] for x in reached], ".1f", 0.0)
                cost = [mean_ci_cell([x.get(k) for x in figs], ".2f", 0.0) for k in ("collect_s_per_1k", "update_s_per_1k", "wall_s_per_1k")]
                out.append(f"| {task} | {method} | {algo} | {len(figs)} | " + " | ".join(cells)
                           + f" | {first} | {wall} | " + " | ".join(cost) + " |")
    out.append("")
    return "\n".join(out) + "\n"
