"""What makes the stable prior help: the residual-authority / MSVF-gain ablation (issue #23).

On ``box3d`` and ``franka_box``, 3 seeds, 150 epochs each (thesis PPO settings), snapshots
every 25 epochs, every snapshot evaluated with 1,000 stochastic episodes, the arms of ``ARMS``.
Its runs are grid runs (``msvf_rl.experiments.grid``: block "ablation", same layout, state,
archive and restore); this module declares them, runs a sitting and writes its markdown section.
"""

from __future__ import annotations

import csv
from pathlib import Path

from msvf_rl.experiments.grid import GRID_ARCHIVE, PRE23_MSVF, Entry, RunSpec, archived_grid_runs, expand
from msvf_rl.experiments.state import eval_results, snapshots, state_of
from msvf_rl.training.run_files import epoch_of
from msvf_rl.experiments.sweep import ensure_evaluated
from msvf_rl.training.report import CELL_CAPTION, mean_ci95, mean_ci_cell, step_limit

TASKS = ("box3d", "franka_box")
SEEDS = (0, 1, 2)
EPOCHS = 150
REPORT_EPOCHS = (25, 50, 100, 150)
EPISODES = 1000
THESIS_MSVF = ("policy.msvf.speed=softplus", "policy.msvf.center=penalty", "policy.msvf.lipschitz=false")
LIMITED = ("policy.nominal_limit=true",)
# The arms trained before the thesis-faithful MSVF became the default (#23) name the MSVF they
# were trained with (the grid's PRE23_MSVF; the uncapped arm only changed its speed).
UNCAPPED = ("policy.msvf.speed=min_softplus", *(o for o in PRE23_MSVF if not o.startswith("policy.msvf.speed=")))
# arm -> (method, overrides). Sitting order: the new arms first, the grid's own settings last
# (the grid already has them at @50 / @100 / @150 from 300-epoch runs of the same seeds).
ARMS: dict[str, tuple[str, tuple[str, ...]]] = {
    "linear_limited": ("linear_residual", LIMITED),
    "msvf_limited": ("msvf_residual", LIMITED + PRE23_MSVF),
    "msvf_limited_uncapped": ("msvf_residual", LIMITED + UNCAPPED),
    "msvf_thesis": ("msvf_residual", THESIS_MSVF),
    "msvf_thesis_limited": ("msvf_residual", THESIS_MSVF + LIMITED),
    "msvf_today": ("msvf_residual", PRE23_MSVF),
    "linear_today": ("linear_residual", ()),
}
LINEAR_ARMS = ("linear_today", "linear_limited")
# The arms with the grid's own settings: until the ablation trains them, the report reads the
# grid's archived runs of the same task, method and seeds (300 epochs, snapshots every 50, so
# no @25 and a first >= 0.95 at 50-epoch resolution; PPO anneals nothing over the run's length,
# so its first 150 epochs are a 150-epoch run's).
GRID_ARMS = {"msvf_today": "msvf_residual", "linear_today": "linear_residual"}
DIAGNOSTICS = ("msvf_speed", "msvf_gain", "msvf_angle_deg", "prior_over_limit")
# The latent speed over training (the issue asks of the thesis-faithful arm whether it collapses,
# explodes or stays): the first epoch, then the snapshots.
SPEED_EPOCHS = (1, *REPORT_EPOCHS)
COLLAPSED, EXPLODED = 0.01, 1e3  # latent speed s: the grid's collapse was to ~1e-11
RISING = 0.02
BOUNDS = {"msvf_speed": (0.0, None), "msvf_gain": (0.0, None), "msvf_angle_deg": (0.0, 180.0),
          "prior_over_limit": (0.0, 1.0)}


def ablation_entries() -> list[Entry]:
    return [Entry(f"{task}_{arm}", task, (method,), SEEDS, EPOCHS, "ablation", ("eval_every=25", *ov))
            for task in TASKS for arm, (method, ov) in ARMS.items()]


def ablation_runs(root: Path, epochs: int = EPOCHS) -> list[RunSpec]:
    """Seed by seed, then task, then arm: a partial ablation has every arm with seed 0 first."""
    specs = expand(ablation_entries(), root)
    return sorted(specs, key=lambda r: (r.seed, TASKS.index(r.entry.env), list(ARMS).index(arm_of(r))))


def arm_of(r: RunSpec) -> str:
    return r.entry.name[len(r.entry.env) + 1:]


# ----------------------------------------------------------------------------- evaluation
def evaluate_ablation(r: RunSpec, episodes: int) -> None:
    """Every snapshot of the run, with ``episodes`` stochastic episodes."""
    for e in snapshots(r.dir):
        x = ensure_evaluated(r.dir, e, episodes)
        print(f"[{r.id}] @{e}: success {x['success_rate']:.3f}, steps {x['mean_steps']:.1f}", flush=True)


# ----------------------------------------------------------------------------- report
def _result(r: RunSpec, epoch: int) -> dict | None:
    return eval_results(r).get(f"epoch_{epoch}")


def _diagnostics(r: RunSpec, epoch: int) -> dict[str, float]:
    path = r.dir / "metrics.csv"
    if not path.is_file():
        return {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            if int(row["epoch"]) == epoch:
                return {k: float(row[k]) for k in DIAGNOSTICS if row.get(k) not in (None, "")}
    return {}


def speed_course(arm: str, runs: list[RunSpec]) -> str | None:
    """One line: the arm's median latent speed at epoch 1 and @EPOCHS (mean over seeds, and per
    seed), and whether it collapsed (< COLLAPSED), exploded (> EXPLODED or non-finite) or stayed
    between, and if so whether it was still rising over the last snapshot interval. None before
    a seed has reached @EPOCHS."""
    import math

    course = [(r.seed, [_diagnostics(r, e).get("msvf_speed") for e in SPEED_EPOCHS]) for r in runs]
    course = [(seed, c) for seed, c in course if c[0] is not None and c[-1] is not None]
    if not course:
        return None
    first, last = (sum(c[i] for _, c in course) / len(course) for i in (0, -1))
    every = [x for _, c in course for x in c if x is not None]
    if any(not math.isfinite(x) or x > EXPLODED for x in every):
        verdict = f"it exploded (above {EXPLODED:g} or non-finite)"
    elif min(every) < COLLAPSED:
        verdict = f"it collapsed (below {COLLAPSED:g})"
    else:
        # rising: up by more than RISING over the last snapshot interval (a capped speed sits at its cap)
        rising = sum(c[-1] > c[-2] * (1 + RISING) for _, c in course if c[-2] is not None)
        verdict = (f"it neither collapsed nor exploded ({last / first:.1f}x its start; still rising, by more "
                   f"than {RISING:.0%} over the last {REPORT_EPOCHS[-1] - REPORT_EPOCHS[-2]} epochs, in {rising} "
                   f"of {len(course)} seed{'s' if len(course) > 1 else ''})")
    per_seed = ", ".join(f"s{seed}: " + " -> ".join("-" if x is None else f"{x:.2f}" for x in c) for seed, c in course)
    return (f"- `{arm}` latent speed s from epoch 1 to @{EPOCHS}: {first:.2f} -> {last:.2f} (mean of "
            f"{len(course)} seed{'s' if len(course) > 1 else ''}); {verdict}. Per seed at epochs "
            f"{', '.join(map(str, SPEED_EPOCHS))}: {per_seed}.")


def _first_over(r: RunSpec, threshold: float = 0.95) -> str:
    res = eval_results(r)
    # Keys are file stems; a grid run borrowed for a GRID_ARMS arm is read to EPOCHS only.
    evaluated = sorted(e for k in res if (e := epoch_of(f"{k}.json")) is not None and e <= EPOCHS)
    for e in evaluated:
        if res[f"epoch_{e}"]["success_rate"] >= threshold:
            return str(e)
    return f">{evaluated[-1]}" if evaluated else "-"


def _steps(task_runs: dict[str, list[RunSpec]], arm: str, epoch: int) -> list[float]:
    return [x["mean_steps"] for r in task_runs.get(arm, []) if (x := _result(r, epoch))]


def _best_linear(task_runs: dict[str, list[RunSpec]], epoch: int):
    """((mean, ci), arm) of the linear arm with the fewest mean steps (>= 2 seeds), or None."""
    linear = [(mean_ci95(v), a) for a in LINEAR_ARMS if len(v := _steps(task_runs, a, epoch)) >= 2]
    return min(linear) if linear else None


def separation(task_runs: dict[str, list[RunSpec]], epoch: int) -> list[tuple[str, bool, str]]:
    """(arm, fewer steps, text) of each MSVF arm whose steps interval lies wholly apart from the
    best linear arm's: below it (fewer steps) or above it (worse)."""
    if (found := _best_linear(task_runs, epoch)) is None:
        return []
    (lm, lci), best = found
    out = []
    for arm in ARMS:
        if arm in LINEAR_ARMS or len(v := _steps(task_runs, arm, epoch)) < 2:
            continue
        m, ci = mean_ci95(v)
        if m + ci < lm - lci:
            out.append((arm, True, f"{arm} {m:.1f} ± {ci:.1f} < {best} {lm:.1f} ± {lci:.1f}"))
        elif m - ci > lm + lci:
            out.append((arm, False, f"{arm} {m:.1f} ± {ci:.1f} > {best} {lm:.1f} ± {lci:.1f} (worse)"))
    return out


def seed_ranks(task_runs: dict[str, list[RunSpec]], epoch: int) -> list[tuple[str, str, int, int, float]]:
    """Beside the intervals, how the seeds of each MSVF arm rank against those of the best
    linear arm: with 3 seeds a t-interval of a step count near the limit spans most of
    [0, limit] although every seed of one arm may insert faster than every seed of the other.
    Rows (arm, best linear arm, seed pairs won (fewer steps), pairs, exact one-sided
    Mann-Whitney p; 3 seeds against 3: p >= 0.05)."""
    from scipy.stats import mannwhitneyu

    if (found := _best_linear(task_runs, epoch)) is None:
        return []
    best = found[1]
    lin = _steps(task_runs, best, epoch)
    rows = []
    for arm in ARMS:
        if arm in LINEAR_ARMS or len(v := _steps(task_runs, arm, epoch)) < 2:
            continue
        wins = sum(a < b for a in v for b in lin)
        p = mannwhitneyu(v, lin, alternative="less", method="exact").pvalue
        rows.append((arm, best, wins, len(v) * len(lin), p))
    return rows


def _rank_text(row: tuple[str, str, int, int, float]) -> str:
    arm, best, wins, pairs, p = row
    return f"{arm} fewer steps than {best} in {wins} of {pairs} seed pairs (p = {p:.2f})"


def _task_markdown(task: str, arms: dict[str, list[RunSpec]]) -> list[str]:
    out = [f"### {task}", "",
           "| arm | " + " | ".join(f"@{e} success" for e in REPORT_EPOCHS) + " | "
           + " | ".join(f"@{e} steps" for e in REPORT_EPOCHS) + " | first >= 0.95 (per seed) |",
           "|---|" + "---|" * (2 * len(REPORT_EPOCHS) + 1)]
    for arm in ARMS:
        rs = arms.get(arm, [])
        at = [[x for r in rs if (x := _result(r, e))] for e in REPORT_EPOCHS]
        succ = [mean_ci_cell([x["success_rate"] for x in xs], ".3f", 0.0, 1.0) for xs in at]
        steps = [mean_ci_cell([x["mean_steps"] for x in xs], ".1f", 0.0, step_limit(xs)) for xs in at]
        first = ", ".join(f"s{r.seed}: {_first_over(r)}" for r in rs if eval_results(r))
        out.append(f"| {arm} | " + " | ".join(succ + steps) + f" | {first or '-'} |")
    out += ["", f"MSVF diagnostics at @{EPOCHS} (metrics.csv, measured on the epoch's training batch): "
            "median latent speed s, median |field| / |x_hat|, median angle between the field and "
            "-x_hat, fraction of nominal commands above the velocity limit (before limiting).", "",
            "| arm | speed s | gain | angle (deg) | over limit |", "|---|---|---|---|---|"]
    for arm in ARMS:
        if arm in LINEAR_ARMS:
            continue
        d = [x for x in (_diagnostics(r, EPOCHS) for r in arms.get(arm, [])) if x]
        cells = [mean_ci_cell([x[k] for x in d if k in x], ".2f", *BOUNDS[k]) for k in DIAGNOSTICS]
        out.append(f"| {arm} | " + " | ".join(cells) + " |")
    out.append("")
    courses = [c for arm in ARMS if arm not in LINEAR_ARMS and (c := speed_course(arm, arms.get(arm, [])))]
    out += courses + ([""] if courses else [])
    for e in (25, 50, 100):  # the issue decides at @50 and @100; @25 shows how early a gap opens
        sep = separation(arms, e)
        note = " (before the decision epochs; the grid's runs have no @25 snapshot)" if e == 25 else ""
        out.append(f"- @{e}{note}: " + ("; ".join(text for _, _, text in sep) if sep else
                                  "no MSVF arm's steps interval is apart from the best linear arm's "
                                  "(or fewer than 2 seeds per arm so far)"))
    for e in (50, 100):
        if rows := seed_ranks(arms, e):
            out.append(f"- @{e} seed ranks beside the intervals (steps; exact one-sided Mann-Whitney p, "
                       f"not the decision rule): " + "; ".join(map(_rank_text, rows)))
    out.append("")
    return out


def markdown(specs: list[RunSpec], grid_archive: Path = GRID_ARCHIVE) -> str:
    """The ablation's section of docs/results.md ("What makes the prior help"); the arms of
    ``GRID_ARMS`` take from ``grid_archive`` each seed that no run of ``specs`` has evaluated yet."""
    out = ["## What makes the prior help (ablation, issue #23)", "",
           f"`python benchmarks/prior_ablation.py`: {', '.join(TASKS)}, seeds {', '.join(map(str, SEEDS))}, "
           f"{EPOCHS} epochs x 10,000 env steps, thesis PPO settings, {EPISODES:,} stochastic episodes per "
           f"snapshot (eval seed 12345). Cells: {CELL_CAPTION}; "
           "steps to insert count the 400-step limit for failures (both tasks). Arms:", ""]
    for arm, (method, ov) in ARMS.items():
        grid = " (the grid settings)" if arm in GRID_ARMS else ""
        out.append(f"- `{arm}`: `policy={method}` {' '.join(f'`{o}`' for o in ov)}".rstrip() + grid)
    out.append("")
    by_task: dict[str, dict[str, list[RunSpec]]] = {}
    for r in specs:
        by_task.setdefault(r.entry.env, {}).setdefault(arm_of(r), []).append(r)
    done = sum(state_of(r)[0] == "done" for r in specs)
    out += [f"State: {done} of {len(specs)} runs trained to {EPOCHS} epochs.", ""]
    borrowed = []
    for task, arms in by_task.items():
        for arm, method in GRID_ARMS.items():
            # per seed: the grid has seeds 0-1 of the Franka tasks, the ablation trains seed 2
            own = {r.seed: r for r in arms.get(arm, []) if eval_results(r)}
            grid = {r.seed: r for r in archived_grid_runs(f"{task}_baseline", method, grid_archive)
                    if r.seed not in own and eval_results(r)}
            if grid:
                merged = {**own, **grid}
                arms[arm] = [merged[s] for s in sorted(merged)]
                borrowed.append(f"{task} {arm} ({len(grid)} seed{'s' if len(grid) > 1 else ''}: "
                                f"{', '.join(map(str, grid))})")
    if borrowed:
        out += [f"Read from the reproduction grid's archived runs ({grid_archive}, the same settings and seeds, "
                f"300 epochs, snapshots every 50: no @25, first >= 0.95 at 50-epoch resolution): "
                f"{', '.join(borrowed)}.", ""]
    for task in TASKS:
        out += _task_markdown(task, by_task.get(task, {}))
    out += conclusion(by_task, done, len(specs))
    return "\n".join(out) + "\n"


def default_status(arms) -> str:
    """Whether conf/policy/ already sets these arms' options (the report states what the shipped
    config is, it does not assume the rule was carried out)."""
    from omegaconf import OmegaConf

    from msvf_rl.training.config import flat_options, shipped_defaults

    out = []
    for arm in dict.fromkeys(arms):
        method, ov = ARMS[arm]
        shipped = shipped_defaults("ppo", method)
        wanted = flat_options(OmegaConf.to_container(OmegaConf.from_dotlist([o.lstrip("+") for o in ov])))
        unset = [k for k, v in wanted.items() if k not in shipped or shipped[k] != v]
        out.append(f"conf/policy/{method}.yaml " + (f"sets `{arm}`'s options." if not unset else
                   f"does not set `{arm}`'s options yet ({', '.join(unset)})."))
    return " ".join(out)


def conclusion(by_task: dict[str, dict[str, list[RunSpec]]], done: int, total: int) -> list[str]:
    """The issue's question answered from the tables above: does an MSVF arm's steps interval lie
    apart from (below) the best linear arm's at @50 or @100 on a task? Beside it, the arms whose
    every seed inserts in fewer steps than every seed of that linear arm."""
    found, ordered, arms = [], [], []
    for task in TASKS:
        for e in (50, 100):
            better = [(arm, text) for arm, fewer, text in separation(by_task.get(task, {}), e) if fewer]
            found += [f"{task} @{e}: {text}" for _, text in better]
            arms += [arm for arm, _ in better]
            ordered += [f"{task} @{e}: {_rank_text(row)}" for row in seed_ranks(by_task.get(task, {}), e)
                        if row[2] == row[3]]  # every seed pair won
    head = "### Conclusion" if done == total else f"### Conclusion so far ({done} of {total} runs trained)"
    if found:
        verdict = ("An MSVF arm separates from the best linear arm (intervals apart): " + "; ".join(found)
                   + ". By the issue's rule a separating arm becomes the default"
                   + (" (one of these; where several separate, the issue does not say which)" if len(set(arms)) > 1
                      else "") + ". " + default_status(arms))
    else:
        verdict = ("No MSVF arm separates from the best linear arm at @50 or @100 on either task: no MSVF arm's "
                   "95 % interval of steps to insert lies apart from the best linear arm's, so by the issue's "
                   "rule the prior has not earned its place" + ("" if done == total else " so far") + ".")
    lines = [head, "", verdict]
    if ordered:
        lines += ["", "The seeds rank consistently where the intervals cannot separate: at these epochs every "
                  "seed of the MSVF arm inserted in fewer steps than every seed of the best linear arm (all pairs "
                  "won; with 3 seeds against 3 the smallest possible exact one-sided Mann-Whitney p is 0.05, so "
                  "a rank test cannot say more with these seeds): " + "; ".join(ordered) + "."]
    return lines + [""]
