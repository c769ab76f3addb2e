"""Seed sweeps -> thesis-style tables (5.1 steps to insert, 5.2 success rate); the learning
curves drawn from the same runs are msvf_rl.experiments.curves.

A run is grouped by (block, env, method); ``block`` is the thesis table block the run belongs
to: baseline, fixed_rotation (learn_rotation=false), vic, force_obs, gains_only (a run that
combines them is its own block: ``vic_force_obs``), with the clearance appended when it is not
the default (e.g. ``vic_c0.002``). A cell's n counts seeds:
of several runs of one (env, method, block, seed) only the latest with a finished epoch counts (``find_runs``), and
evaluations of different episode counts are never averaged into one cell.
"""

from __future__ import annotations

import json
import math
import re
from collections import defaultdict
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from omegaconf import OmegaConf

from msvf_rl import registry
from msvf_rl.training.config import ENVS, METHODS, flat_options, shipped_defaults
from msvf_rl.training.run_files import epoch_of, read_metrics

# Two-sided 95 % Student-t quantiles t_{0.975, dof}; the CI of a mean over n seeds is
# t_{n-1} * std / sqrt(n) (beyond 30 dof the normal quantile is within 2 %).
_T975 = [float("nan"), 12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
         2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
         2.052, 2.048, 2.045, 2.042]


def mean_ci95(values: list[float]) -> tuple[float, float]:
    n = len(values)
    if n == 0:
        return float("nan"), float("nan")
    m = sum(values) / n
    if n == 1:
        return m, float("nan")
    sd = math.sqrt(sum((v - m) ** 2 for v in values) / (n - 1))
    t = _T975[n - 1] if n - 1 < len(_T975) else 1.96
    return m, t * sd / math.sqrt(n)


@dataclass
class Run:
    path: Path
    env: str
    method: str
    block: str
    seed: int
    evals: dict[int, dict] = field(default_factory=dict)  # epoch -> result (stochastic, untagged)
    curve: dict[int, dict] = field(default_factory=dict)  # epoch -> result used for curves
    wall_s: float | None = None
    frames: int | None = None
    duplicates: list[Path] = field(default_factory=list)  # other runs of the same key, not counted
    empty_duplicates: list[Path] = field(default_factory=list)  # those of them with no finished epoch

    @property
    def key(self) -> tuple[str, str, str, int]:
        """What makes runs the same experiment: two runs of one key are one seed, not n = 2."""
        return (self.env, self.method, self.block, self.seed)


# Options that do not change what a run learns (or that block_of already names): two runs that
# differ only in these are the same experiment.
_NOT_A_VARIANT = {"seed", "epochs", "eval_every", "eval_episodes", "threads", "progress", "tensorboard", "wandb",
                  "device", "resume", "env.name", "env.workers", "policy.method", "policy.residual_output", "vic",
                  "force_obs", "learn_rotation", "clearance", "algo.name"}


def variant_of(cfg) -> str:
    """The options a run was trained with beyond its block that differ from the shipped defaults
    (``policy.nominal_limit=true``, ``policy.msvf.speed=exp_tanh``, ...), as ``k=v, ...``; "" for
    a default run. Two runs of one method and seed with different options are two experiments,
    not one seed trained twice (the report once kept one of them and hid the other). A path's
    ``seed_N`` reads ``seed_*``: each seed's prior is its own file. A key absent from either side
    (an option added or removed since the run) is not compared, except the MSVF's: both sides
    are the options the network was built with (:func:`effective_msvf`), so a run that recorded
    ``policy.msvf: {}`` under an older default reads as that default's options."""
    algo = (cfg.get("algo") or {}).get("name", "ppo")
    defaults = shipped_defaults(algo, cfg.policy.method)
    other = {"ppo": "sac.", "sac": "ppo."}.get(algo)
    method = registry.method(cfg.policy.method)
    unused = set() if method.nominal else {"policy.residual_zero_init"}  # the MLP ignores it
    options = flat_options(OmegaConf.to_container(cfg, resolve=True))
    if method.has_msvf:
        options, defaults = effective_msvf(options), effective_msvf(defaults)
    parts = []
    for key, value in sorted(options.items()):
        if key in _NOT_A_VARIANT or key in unused or key.startswith("hydra") or (other and key.startswith(other)):
            continue
        if key.startswith("policy.msvf") and not method.has_msvf:
            continue
        if key in defaults and value == defaults[key]:
            continue
        if key not in defaults and not (key.startswith("policy.msvf.") or key.startswith("env.")):
            continue  # an option this code no longer has
        if value in (None, {}) and key not in defaults:
            continue
        text = re.sub(r"seed_\d+", "seed_*", str(value)) if isinstance(value, str) else (
            str(value).lower() if isinstance(value, bool) else str(value))
        parts.append(f"{key}={text}")
    return ", ".join(parts)


def effective_msvf(options: dict) -> dict:
    """``options`` (:func:`flat_options` of a config) with every ``policy.msvf.<option>`` it does
    not set filled in with MSVFNominal's default (what the network was built with), lists for
    tuples, and without the empty ``policy.msvf`` leaf."""
    from msvf_rl.modules.nominal import msvf_defaults  # torch: only for a method with an MSVF

    out = {k: v for k, v in options.items() if k != "policy.msvf"}
    for name, value in msvf_defaults().items():
        out.setdefault(f"policy.msvf.{name}", list(value) if isinstance(value, tuple) else value)
    return out


def block_of(cfg) -> str:
    # Each thesis block changes one thing; a run that combines them (vic with force_obs, say) is
    # its own block, never counted as a seed of one of them.
    parts = []
    if cfg.policy.get("residual_output", "both") == "gains":
        parts.append("gains_only")  # the residual outputs the stiffness only: vic implied
    elif cfg.vic:
        parts.append("vic")
    if cfg.force_obs:
        parts.append("force_obs")
    if not cfg.learn_rotation:
        parts.append("fixed_rotation")
    name = "_".join(parts) or "baseline"
    if cfg.get("clearance") not in (None, 0.005):
        name += f"_c{cfg.clearance}"
    algo = (cfg.get("algo") or {}).get("name", "ppo")  # runs written before algo= are PPO runs
    if algo != "ppo":
        name += f"_{algo}"  # a SAC run is never averaged with the PPO runs of its method
    return name


def _load_json_dir(run_dir: Path, prefix: str) -> dict[int, dict]:
    """``{N: result}`` of the untagged ``eval/<prefix>N.json`` files."""
    found = {epoch_of(p, prefix): p for p in (run_dir / "eval").glob(f"{prefix}*.json")}
    return {e: json.loads(p.read_text()) for e, p in found.items() if e is not None}


def find_runs(dirs: list[Path], variants: bool = True, blocks: dict[Path, str] | None = None) -> list[Run]:
    """The run directories under ``dirs``, one per experiment and seed (``unique_runs``).
    ``variants``: a run's block names the options it was trained with beyond the block's
    (``baseline [policy.nominal_limit=true]``, :func:`variant_of`), so runs of different
    settings are never one experiment; a study that decides itself what its runs are (the
    grid, whose ``--set`` applies to all of them) passes False, and ``blocks`` (resolved run
    directory -> block) for the runs whose block it declares."""
    runs = []
    for d in dirs:
        for cfg_path in sorted(Path(d).rglob("config.yaml")):
            run_dir = cfg_path.parent
            if run_dir.name == ".hydra":
                continue
            cfg = OmegaConf.load(cfg_path)
            if "policy" not in cfg or "env" not in cfg:
                continue
            block = block_of(cfg)
            if blocks and run_dir.resolve() in blocks:
                block = blocks[run_dir.resolve()]
            elif variants and (variant := variant_of(cfg)):
                block += f" [{variant}]"
            run = Run(run_dir, cfg.env.name, cfg.policy.method, block, int(cfg.seed))
            run.evals = _load_json_dir(run_dir, "epoch_")
            train_evals = _load_json_dir(run_dir, "train_epoch_")
            run.curve = run.evals or train_evals
            metrics = read_metrics(run_dir)
            if metrics:
                run.wall_s, run.frames = metrics[-1].get("wall_s"), int(metrics[-1].get("frames", 0))
                if not run.curve:
                    run.curve = {int(r["epoch"]): {"success_rate": r["success"], "mean_steps": r["steps"]}
                                 for r in metrics if not math.isnan(r.get("success", float("nan")))}
            runs.append(run)
    return unique_runs(runs)


def _written_at(run: Run) -> float:
    """When a run last wrote its metrics (a resumed run counts from its resumption)."""
    for name in ("metrics.csv", "config.yaml"):
        if (Path(run.path) / name).is_file():
            return (Path(run.path) / name).stat().st_mtime
    return 0.0


def _has_epochs(run: Run) -> bool:
    """Whether the run finished an epoch (a row in metrics.csv, or an evaluation)."""
    return bool(run.frames) or bool(run.curve)


def unique_runs(runs: list[Run]) -> list[Run]:
    """One run per (env, method, block, seed): the latest written that finished an epoch; the
    others are listed in its ``duplicates`` (a seed trained twice, e.g. the quick start then a
    sweep, is one sample). A run killed before its first epoch is newer but holds nothing: it
    once shadowed the finished run of its seed and left the cell empty."""
    by_key: dict[tuple, list[Run]] = defaultdict(list)
    for r in runs:
        by_key[r.key].append(r)
    out = []
    for rs in by_key.values():
        rs = sorted(rs, key=lambda r: (_has_epochs(r), _written_at(r)))
        latest = rs[-1]
        latest.duplicates = [r.path for r in rs[:-1]]
        latest.empty_duplicates = [r.path for r in rs[:-1] if not _has_epochs(r)]
        out.append(latest)
    return sorted(out, key=lambda r: (r.key, str(r.path)))


def duplicates_markdown(runs: list[Run]) -> str:
    """The runs that ``unique_runs`` left out, one line per kept run; empty if none."""
    def why(r: Run, path: Path) -> str:
        return "no epoch finished" if path in r.empty_duplicates else "older"

    lines = [f"- {r.env}/{r.method}/{r.block} seed {r.seed}: counted {r.path}; not counted: "
             + ", ".join(f"{p} ({why(r, p)})" for p in r.duplicates) for r in runs if r.duplicates]
    return "\n".join(lines) + "\n" if lines else ""


def thesis_tables() -> dict:
    return json.loads(resources.files("msvf_rl.training").joinpath("thesis_tables.json").read_text())


CELL_CAPTION = ("mean ± 95 % t-interval over seeds, or `mean [low, high]` where that interval leaves the "
                "feasible range (rates [0, 1], steps [0, step limit], times and counts >= 0) and is shown cut "
                "to it; n = seeds")


def mean_ci_cell(values: list[float], fmt: str, low: float | None = None, high: float | None = None) -> str:
    """A table cell over seeds: ``mean ± half-width (n=k)`` with the 95 % t-interval, or
    ``mean (n=1)``. Where the interval leaves the feasible range ``[low, high]`` (a rate's
    [0, 1], a count's >= 0) the cell shows the interval intersected with it, ``mean [a, b] (n=k)``:
    the true mean lies in that range anyway, so the intersection keeps the 95 % coverage, while
    ``0.58 ± 5.30`` over two seeds would print a rate interval of [-4.7, 5.9]."""
    values = [v for v in values if v is not None and not math.isnan(v)]
    if not values:
        return "-"
    m, ci = mean_ci95(values)
    n = f"(n={len(values)})"
    if math.isnan(ci):
        return f"{format(m, fmt)} {n}"
    lo = m - ci if low is None else max(m - ci, low)
    hi = m + ci if high is None else min(m + ci, high)
    if (lo, hi) == (m - ci, m + ci):
        return f"{format(m, fmt)} ± {format(ci, fmt)} {n}"
    return f"{format(m, fmt)} [{format(lo, fmt)}, {format(hi, fmt)}] {n}"


def _last_common_epoch(rs: list[Run]) -> int | None:
    """The last epoch every run of ``rs`` has evaluated."""
    common = set.intersection(*[set(r.evals or r.curve) for r in rs]) if rs else set()
    return max(common) if common else None


def _results(rs: list[Run], epoch: int | None) -> tuple[list[dict], list]:
    """The runs' results at ``epoch`` and the distinct episode counts behind them (None where a
    result does not say, e.g. training-batch success from metrics.csv)."""
    res = [(r.evals or r.curve)[epoch] for r in rs if epoch is not None and epoch in (r.evals or r.curve)]
    counts = sorted({x.get("episodes") for x in res}, key=lambda c: (c is None, c or 0))
    return res, counts


def step_limit(results: list[dict]) -> int | None:
    """The largest ``max_steps`` of evaluation results (None if none says): failures count it,
    so it bounds a mean steps-to-insert from above (the ``high`` of :func:`mean_ci_cell`)."""
    return max((x["max_steps"] for x in results if x.get("max_steps") is not None), default=None)


def _mixed(counts: list) -> str:
    return "mixed episode counts " + "/".join("?" if c is None else str(c) for c in counts)


def task_order(names) -> list[str]:
    """The built-in tasks in the thesis' table order, then any other (a task a package installs
    or a script registers) by name: a report lists every task it has runs of."""
    names = set(names)
    return [e for e in ENVS if e in names] + sorted(names - set(ENVS))


def base_block(block: str) -> str:
    """The thesis block a variant block stands beside ("baseline [num_envs=4]" -> "baseline")."""
    return block.split(" [")[0]


def thesis_figure(ref, env: str):
    """The thesis' (mean, ci) of one task from a row of thesis_tables(), or None (no row, no
    figure for the task, or a task the thesis did not have)."""
    return ref[ENVS.index(env)] if ref is not None and env in ENVS else None


def table_rows(runs: list[Run], variant_rows: bool) -> tuple[dict[tuple[str, str, str], list[Run]], dict[str, str]]:
    """``{(block, env, row): runs}`` and ``{row: method}``: a row is a method, and with
    ``variant_rows`` a variant block's runs are a row of its base block's table instead of a table
    of their own (``msvf_residual [MSVF before #23]`` beside the default's ``msvf_residual``)."""
    groups: dict[tuple[str, str, str], list[Run]] = defaultdict(list)
    method_of: dict[str, str] = {}
    for r in runs:
        block, row = r.block, r.method
        if variant_rows and (base := base_block(r.block)) != r.block:
            block, row = base, r.method + r.block[len(base):]
        groups[(block, r.env, row)].append(r)
        method_of[row] = r.method
    return groups, method_of


def rows_of(groups: dict[tuple[str, str, str], list[Run]], method_of: dict[str, str], block: str) -> list[str]:
    """The rows of ``block`` in :func:`table_rows`' ``groups``: the known methods, in METHODS
    order, each method's variants after it."""
    return sorted((row for row in {k[2] for k in groups if k[0] == block} if method_of[row] in METHODS),
                  key=lambda row: (METHODS.index(method_of[row]), row))


def tables_markdown(runs: list[Run], epoch: int | None = None, with_thesis: bool = True,
                    variant_rows: bool = False) -> str:
    """Markdown tables in the form of thesis tables 5.1 and 5.2, one pair per block (with
    ``variant_rows``, per base block: see :func:`table_rows`)."""
    groups, method_of = table_rows(runs, variant_rows)
    thesis = thesis_tables() if with_thesis else None
    lines = []
    if thesis is not None:  # a 2-epoch test run's cell sat beside them as if it were comparable
        lines.append("Brackets: the thesis' mean ± confidence interval over 15 seeds at epoch 300 (100 envs x 100 "
                     "steps per epoch: 3M env steps); a cell's @N is the epoch its runs were evaluated at, and the "
                     "Cost table gives their env steps.\n")
    for block in sorted({k[0] for k in groups}):
        envs = task_order(k[1] for k in groups if k[0] == block)
        rows = rows_of(groups, method_of, block)
        for metric, key, fmt, title in (
            ("steps", "mean_steps", ".2f", "Steps to insert (thesis table 5.1 form)"),
            ("success", "success_rate", ".2f", "Success rate (thesis table 5.2 form)"),
        ):
            lines.append(f"### {block}: {title}\n")
            lines.append("| method | " + " | ".join(envs) + " |")
            lines.append("|---" * (len(envs) + 1) + "|")
            for row in rows:
                cells = []
                for e in envs:
                    rs = groups.get((block, e, row), [])
                    ep = _last_common_epoch(rs) if epoch is None else epoch
                    res, counts = _results(rs, ep)
                    vals = [x[key] for x in res]
                    high = 1.0 if metric == "success" else step_limit(res)
                    if len(counts) > 1:  # a 5-episode evaluation is no sample of a 100-episode one
                        cell = f"not averaged: {_mixed(counts)} (n={len(vals)}) @{ep}"
                    else:
                        cell = mean_ci_cell(vals, fmt, 0.0, high) + (f" @{ep}" if ep is not None and vals else "")
                    if thesis is not None:
                        ref = thesis_figure(thesis[metric].get(base_block(block), {}).get(method_of[row]), e)
                        if ref is not None:
                            tm, tci = ref
                            cell += f" [thesis {tm:{fmt}} ± {tci:{fmt}}]"
                    cells.append(cell)
                lines.append(f"| {row} | " + " | ".join(cells) + " |")
            lines.append("")
    return "\n".join(lines)


def ordering_markdown(runs: list[Run], epochs: tuple[int | None, ...] = (50, None), variant_rows: bool = False) -> str:
    """Methods ranked by mean steps to insert (failures count as the step limit, so the rank
    also reflects success), ours beside the thesis' rank of the same methods (epoch 300).

    One row per (block, env) with at least two methods and per epoch of ``epochs`` (None: the
    last epoch every run of every method on that task has evaluated, so a rank never compares
    budgets that differ). Neighbours whose 95 % intervals overlap (both with n >= 2) are joined
    by "≈", otherwise by "<"; n = 1 cells count as separated, and say so with their n.
    ``variant_rows``: a variant block's runs rank in their base block (:func:`table_rows`); the
    thesis' figure of a method stands for its variant only where the method has no plain row."""
    thesis = thesis_tables()["steps"]
    rows, method_of = table_rows([r for r in runs if r.evals or r.curve], variant_rows)
    groups: dict[tuple[str, str], dict[str, list[Run]]] = defaultdict(lambda: defaultdict(list))
    for (block, env, row), rs in rows.items():
        groups[(block, env)][row] = rs
    lines = ["| block | env | epoch | ours (mean steps, n seeds) | thesis @300 (same methods) | same order |",
             "|---|---|---|---|---|---|"]
    order = task_order(k[1] for k in groups)
    for (block, env), by_method in sorted(groups.items(), key=lambda kv: (kv[0][0], order.index(kv[0][1]))):
        if len(by_method) < 2:
            continue
        last_common = _last_common_epoch([r for rs in by_method.values() for r in rs])
        # dict.fromkeys: when the last common epoch is also a listed one, rank it once.
        for ep in dict.fromkeys(last_common if e is None else e for e in epochs):
            stats, mixed = {}, []
            for m, rs in by_method.items():
                res, counts = _results(rs, ep)
                vals = [x["mean_steps"] for x in res]
                if len(counts) > 1:
                    mixed.append(f"{m}: {_mixed(counts)}, not ranked")
                elif vals:
                    stats[m] = (*mean_ci95(vals), len(vals))
            if len(stats) < 2:
                continue
            ours = sorted(stats, key=lambda m: stats[m][0])
            parts = [f"{ours[0]} {stats[ours[0]][0]:.1f} (n={stats[ours[0]][2]})"]
            for a, b in zip(ours, ours[1:]):
                (ma, ca, na), (mb, cb, nb) = stats[a], stats[b]
                overlap = na >= 2 and nb >= 2 and mb - cb <= ma + ca
                parts.append(f"{'≈' if overlap else '<'} {b} {mb:.1f} (n={nb})")
            # one row per method takes the thesis' figure: the plain one, else its first variant
            stand_in = {method_of[m]: m for m in reversed(ours) if method_of[m] not in ours or m == method_of[m]}
            ref = {m: thesis.get(base_block(block), {}).get(method) for method, m in stand_in.items()}
            ref = {m: fig[0] for m, v in ref.items() if (fig := thesis_figure(v, env)) is not None}
            theirs = sorted(ref, key=ref.get)
            th = " < ".join(f"{method_of[m]} {ref[m]:.1f}" for m in theirs) if len(theirs) >= 2 else "-"
            same = ("-" if len(theirs) < 2 else
                    "yes" if [m for m in ours if m in ref] == theirs else "no")
            note = f" ({'; '.join(mixed)})" if mixed else ""
            lines.append(f"| {block} | {env} | {ep} | {' '.join(parts)}{note} | {th} | {same} |")
    return "\n".join(lines) + "\n" if len(lines) > 2 else ""


def cost_markdown(runs: list[Run]) -> str:
    lines = ["| run | env | method | block | seed | env steps | wall time (min) |", "|---|---|---|---|---|---|---|"]
    for r in sorted(runs, key=lambda r: (r.block, r.env, r.method, r.seed)):
        wall = "-" if r.wall_s is None else f"{r.wall_s / 60:.1f}"
        lines.append(f"| {r.path} | {r.env} | {r.method} | {r.block} | {r.seed} | {r.frames or '-'} | {wall} |")
    return "\n".join(lines)
