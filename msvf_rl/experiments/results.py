"""docs/results.md from whatever part of the grid is finished: the grid state and budget, our
tables beside the thesis' tables 5.1 / 5.2, the method ordering, the learning curves, the
robustness table, the cost per run, the sections other benchmarks keep, and the exact training
and evaluation commands behind every number."""

from __future__ import annotations

import datetime
from collections import defaultdict
from pathlib import Path

from msvf_rl.experiments.archive import REPLACED, read_replaced
from msvf_rl.experiments.curves import BAND_CAPTION, plot_learning_curves
from msvf_rl.experiments.grid import GRID, ROBUSTNESS, RunSpec
from msvf_rl.experiments.state import eval_results, evaluated_snapshots, load_manifest, state_of, stranded_at, \
    train_commands
from msvf_rl.training.config import ENVS
from msvf_rl.training.report import (CELL_CAPTION, Run, cost_markdown, find_runs, mean_ci_cell,
                                     ordering_markdown, tables_markdown)
from msvf_rl.training.run_files import atomic_write_text

# Written by benchmarks/prior_ablation.py and docs of the demonstrations work; appended to DOCS.
EXTRA_SECTIONS = (Path("docs/results/prior_ablation.md"), Path("docs/results/priors_from_demos.md"),
                  Path("docs/results/priors_study.md"))

DIFFERENCES = """## Differences from the thesis' setup

What differs by construction (the numbers above are ours, measured; the thesis ran IsaacGym):

- **Simulator and contact.** MuJoCo 4 (soft contacts, elliptic friction cones, `impratio` 10,
  friction 0.4 as in the thesis) instead of IsaacGym/PhysX. Fixtures are flat-rimmed boxes with
  a 5 mm clearance and no chamfer: a straight-line approach lands on the rim from almost every
  start (the linear nominal alone inserts in 1.2 % of Box2D and 0.2 % of Box3D episodes and
  in none of 100 franka_box ones, `benchmarks/nominal_baseline.py`), so every method has to line up with the opening before it
  can slide in. The thesis does not give its fixture geometry.
- **Control rate.** One action per 20 ms. Physics 1 ms x 20 substeps (Box2D), 0.5 ms x 40
  (Box3D), 2 ms x 10 (Franka: Lambda, J and the null-space projector once per control step,
  velocity feedback every substep), chosen so peak penetration stays at or below 1-2 mm at full
  command speed (tests/test_box_physics.py, tests/test_franka.py). The thesis does not state
  its control rate, so steps to insert compare in shape, not in absolute value: with the
  thesis' velocity limits (0.2 linear on Box2D, 0.7 on Box3D) and the `Kp a / Kd` steady speed,
  a Box2D box needs at least about 40 steps from the start region to the slot at our rate.
- **Budget.** The thesis' 300 epochs x 10,000 frames (100 envs x 100 steps) and appendix A PPO
  settings for every cell that is finished; rows with fewer epochs or seeds say so in the
  budget table above and in the `@N` / `n=` of each cell. The thesis uses 3 or more seeds per
  cell; cells here with n = 1 are single runs with no interval.
- **Evaluation.** As the thesis (5.1.3): stochastic policy, 1,000 episodes per snapshot, the
  step limit counted for a failed episode. Each of the 100 evaluation envs runs its 10
  episodes back to back from starts fixed by eval seed 12345, so every snapshot and method
  sees the same 1,000 starts (result files with `"protocol": "back_to_back"`). Results written
  before that protocol (no `protocol` field) ran 10 rounds of one episode per env: the same
  estimator and the same first 100 starts, later starts depending on episode lengths.
- **Robot.** The Franka tasks use the Panda of example-robot-data with torque-controlled
  operational-space control (Kp 150, critically damped, null space Kp 10) and gravity
  compensation, as in appendix A, in the robosuite/IsaacGym form: torques clipped per joint to
  the Panda's limits, joint damping of 1 N m s/rad and `Jdot qdot` left uncompensated. At the
  speeds a large command reaches this bends the commanded line by ~4 cm, which the policies
  have to learn around (`env.full_osc=true` removes that but learned far slower here:
  docs/benchmarks.md).

"""


def robustness_markdown(grid_runs: list[RunSpec]) -> str:
    """Per env: success of every cell's last evaluated snapshot under each stress condition."""
    lines = []
    for env in ENVS:
        conds = ROBUSTNESS.get(env, [])
        rows = [r for r in grid_runs if r.entry.env == env]
        if not conds or not rows:
            continue
        lines.append(f"### {env}\n")
        lines.append("| block | method | training starts | " + " | ".join(c.tag for c in conds) + " |")
        lines.append("|---" * (len(conds) + 3) + "|")
        cells: dict[tuple[str, str], list[RunSpec]] = defaultdict(list)
        for r in rows:
            cells[(r.block, r.method)].append(r)
        for (block, method), rs in cells.items():
            vals, epochs = defaultdict(list), defaultdict(set)
            for r in rs:
                res = eval_results(r)
                snaps = evaluated_snapshots(r, res)
                if not snaps:
                    continue
                for key, name in [(f"epoch_{snaps[-1]}", "training starts"),
                                  *((c.result_key(snaps[-1]), c.tag) for c in conds)]:
                    x = res.get(key)
                    if x is not None:
                        vals[name].append(x["success_rate"])
                        epochs[name].add(snaps[-1])
            lines.append(f"| {block} | {method} | " + " | ".join(
                mean_ci_cell(vals[n], ".2f", 0.0, 1.0) + (f" @{'/'.join(map(str, sorted(epochs[n])))}" if vals[n] else "")
                for n in ["training starts", *(c.tag for c in conds)]) + " |")
        lines.append("")
        for c in conds:
            lines.append(f"- `{c.tag}`: {c.description}; `{c.flags}`")
        lines.append("")
    return "\n".join(lines)


def _placeholders(grid_runs: list[RunSpec], runs: list[Run]) -> list[Run]:
    """Empty runs for the grid cells without any evaluated run, so tables show them as "-"."""
    have = {(r.block, r.env, r.method) for r in runs if r.evals}
    out, seen = [], set()
    for g in grid_runs:
        key = (g.block, g.entry.env, g.method)
        if key not in have and key not in seen:
            seen.add(key)
            out.append(Run(g.dir, g.entry.env, g.method, g.block, g.seed))
    return out


def _target_lines(evaluated: list[Run]) -> str:
    """The issue's acceptance target: msvf_residual success >= 0.95 on Box2D and Box3D (baseline)."""
    lines = []
    for env in ("box2d", "box3d"):
        rs = [r for r in evaluated if r.block == "baseline" and r.env == env and r.method == "msvf_residual"]
        finals = [r.evals[max(r.evals)]["success_rate"] for r in rs if r.evals]
        if not finals:
            lines.append(f"- msvf_residual on {env}: no evaluated run yet (target success >= 0.95).")
            continue
        verdict = "meets" if min(finals) >= 0.95 else "misses"
        lines.append(f"- msvf_residual on {env}: success {mean_ci_cell(finals, '.3f', 0.0, 1.0)}"
                     + f" over {len(finals)} seed(s) at epoch {max(max(r.evals) for r in rs)}, lowest seed "
                     f"{min(finals):.3f}: {verdict} the target >= 0.95 (thesis 1.00).")
    return "\n".join(lines) + "\n"


def _header(root: Path, docs: Path, n_runs: int, counts: dict[str, int], args) -> list[str]:
    archive = getattr(args, "archive", None)
    return ["# Results: reproducing the thesis' comparison\n",
            f"Written by `python benchmarks/reproduce.py` on {datetime.datetime.now():%Y-%m-%d %H:%M} from the runs "
            f"under `{root}/runs` (grid state: `{root}/grid.json`). Rewrite this file from what is there with "
            f"`python benchmarks/reproduce.py --report-only --root {root} --docs {docs}"
            + (f" --archive {archive}" if archive else "") + "`; continue the grid "
            f"with `python benchmarks/reproduce.py --root {root} --robustness` (finished runs are skipped, "
            "interrupted ones resumed)."
            + (f" The evidence of every run (resolved config, versions, git commit, metrics, training commands, "
               f"every evaluation result, last policy snapshot; the checkpoint of a run short of its epochs) is "
               f"mirrored into `{archive}`, so each number below can be checked and re-evaluated with "
               f"`python -m msvf_rl.evaluate run=<that dir>`, and a fresh clone continues the grid from there."
               if archive else "") + "\n",
            f"**Grid state: {counts['done']} of {n_runs} runs finished, {counts['partial']} partial, "
            f"{counts['missing']} missing.** Cells: {CELL_CAPTION}; "
            f"`@N` the epoch, the thesis' value in brackets; `-` marks a cell without an "
            f"evaluated run. Evaluation: {args.episodes} stochastic episodes per snapshot "
            "(`python -m msvf_rl.evaluate`, eval seed 12345: every snapshot sees the same starts), the step "
            "limit counted for failures, as in the thesis (5.1.3).\n"]


def _budget(grid_runs: list[RunSpec], states: dict, stranded: dict, found: list[Run]) -> list[str]:
    out = ["## Budget\n",
           "| entry | env | block | methods | seeds | epochs | env steps per run | training overrides | "
           "finished | partial | missing |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for e in GRID:
        rs = [g for g in grid_runs if g.entry == e]
        if not rs:
            continue
        c = defaultdict(list)
        for g in rs:
            s, have = states[g.id]
            if stranded[g.id] is not None:
                c["partial"].append(f"{g.method}/s{g.seed} ({stranded[g.id]} ep, no checkpoint)")
            else:
                c[s].append(f"{g.method}/s{g.seed}" + (f" ({have} ep)" if s == "partial" else ""))
        out.append(f"| {e.name} | {e.env} | {e.block} | {', '.join(e.methods)} | {', '.join(map(str, e.seeds))} | "
                   f"{rs[0].epochs} | {rs[0].frames_planned():,} | "
                   f"`{' '.join(o for o in rs[0].overrides[3:] if o not in e.overrides_of(rs[0].method))}`"
                   + "".join(f"; {m}: `{' '.join(ov)}`" for m, ov, _ in e.method_overrides) + " | "
                   f"{len(c['done'])} | {', '.join(c['partial']) or 0} | {len(c['missing'])} |")
    planned = sum(g.frames_planned() for g in grid_runs)
    used = sum(r.frames or 0 for r in found)
    wall = sum(r.wall_s or 0.0 for r in found)
    out.append(f"\nPlanned: {planned:,} env steps over {len(grid_runs)} runs. Used so far: {used:,} env steps, "
               f"{wall / 3600:.2f} h of training wall time (one process per run, `threads=1`, "
               f"`OMP_NUM_THREADS=1`; evaluation time not counted).\n")
    missing = [g.id for g in grid_runs if states[g.id][0] != "done"]
    if missing:
        out.append("Runs not finished (their cells are missing or have fewer seeds): "
                   + ", ".join(f"`{m}`" for m in missing) + "\n")
    return out


def _learning_curves(evaluated: list[Run], docs: Path, episodes: int) -> list[str]:
    out = ["## Learning curves\n"]
    pngs = plot_learning_curves(evaluated, docs.parent / "results", variant_rows=True) if evaluated else []
    if not pngs:
        return out + ["No evaluated run yet.\n"]
    out.append(f"Success rate and steps to insert at every snapshot (the {episodes}-episode evaluations); "
               f"{BAND_CAPTION}.\n")
    for p in pngs:
        out.append(f"![{p.stem}]({p.relative_to(docs.parent).as_posix()})\n")
    return out


def _commands(grid_runs: list[RunSpec], states: dict, manifest: dict, by_dir: dict) -> list[str]:
    out = ["## Commands\n",
           "Training: `python -m msvf_rl.train` with the overrides below (the resolved configuration is the "
           "run's `config.yaml`); an interrupted run was continued with the `resume=` command listed after it. "
           "Evaluation: the `command` field of each result file `eval/epoch_N[_tag].json`.\n"]
    for g in grid_runs:
        s, have = states[g.id]
        if s == "missing":
            continue
        info = manifest["runs"].get(g.id, {})
        cmds = train_commands(g) or info.get("train_commands", [])
        out.append(f"### {g.id} ({'done' if s == 'done' else f'partial, {have} epochs'})\n")
        out.append(f"- config: `{g.dir / 'config.yaml'}`; overrides: `{' '.join(info.get('overrides', g.overrides))}`")
        for c in cmds:
            out.append(f"- train: `{c}`")
        if g.dir.resolve() in by_dir:
            for name, res in eval_results(g).items():
                out.append(f"- {name}: success {res['success_rate']:.3f}, mean steps {res['mean_steps']:.2f} "
                           f"({res['episodes']} episodes): `{res.get('command', '?')}`")
        out.append("")
    return out


def write_results(root: Path, docs: Path, grid_runs: list[RunSpec], args) -> None:
    """Write ``docs`` (and its learning curves into ``docs.parent/results``) from the runs under ``root``."""
    docs = Path(docs)
    # variants=False: the grid's entries say which runs are a cell (--set applies to every run)
    blocks = {g.dir.resolve(): g.block for g in grid_runs}
    found = find_runs([root / "runs"], variants=False, blocks=blocks) if (root / "runs").is_dir() else []
    # Replaced runs whose directories are gone (a fresh clone restores the archive, not them)
    # still count in the budget and the cost table, from the ledger.
    present = {str(r.path) for r in found}
    found += [Run(Path(e["path"]), e["env"], e["method"], e["block"], e["seed"], wall_s=e["wall_s"],
                  frames=e["frames"]) for e in read_replaced(root / REPLACED) if e["path"] not in present]
    by_dir = {Path(r.path).resolve(): r for r in found}
    grid_dirs = {g.dir.resolve() for g in grid_runs}
    # Tables and curves from every evaluated snapshot of the grid's runs: a finished run's, and
    # a shorter sitting's (--epochs), whose cells then say the epoch they are at (@N).
    evaluated = [r for r in found if Path(r.path).resolve() in grid_dirs and r.evals]
    manifest = load_manifest(root)
    states = {g.id: state_of(g) for g in grid_runs}
    stranded = {g.id: stranded_at(g) for g in grid_runs}  # these count as partial
    counts = defaultdict(int)
    for g in grid_runs:
        counts["partial" if stranded[g.id] is not None else states[g.id][0]] += 1

    out = _header(root, docs, len(grid_runs), counts, args)
    out += _budget(grid_runs, states, stranded, found)
    out.append("## Tables 5.1 and 5.2: ours beside the thesis\n")
    out.append(tables_markdown(evaluated + _placeholders(grid_runs, evaluated), variant_rows=True))
    out.append("## Method ordering\n")
    out.append("Methods ranked by mean steps to insert (failures count as the step limit, so a rank also reflects "
               "the success rate) at epoch 50 (learning speed) and at the last epoch every run of every method "
               "on the task has evaluated (one budget per row), beside the thesis' rank of the same methods at "
               "epoch 300 (table 5.1). `≈`: the neighbours' 95 % intervals overlap (n >= 2 both); `<` otherwise, "
               "which with n = 1 is one seed, not a significant difference.\n")
    out.append(ordering_markdown(evaluated, variant_rows=True) or "Fewer than two methods evaluated on any task yet.\n")
    out.append(_target_lines(evaluated))
    out.append(DIFFERENCES)
    out += _learning_curves(evaluated, docs, args.episodes)
    out.append("## Robustness (beyond the thesis)\n")
    out.append("Success rate of the last evaluated snapshot of every run (`@N`) from starts outside the training region "
               "and under a mid-episode push, and with the mean action instead of a sampled one (`det`: the policy "
               "one deploys, thesis 5.2.8; every other number here samples, as the thesis' tables do) "
               "(`python benchmarks/reproduce.py --robustness`); "
               f"{args.robustness_episodes} episodes per condition, mean ± 95 % CI over seeds. The push is the "
               "task option `push={step, impulse}` (msvf_rl/envs/task_base.py): a change of the object's "
               "world-frame velocity (m/s, rad/s) once per episode before that control step; episodes that end "
               "before it are not pushed.\n")
    out.append(robustness_markdown(grid_runs))
    out.append("## Cost per run\n")
    out.append(cost_markdown(found) if found else "No run started yet.")
    out.append("")
    # Sections other benchmarks keep (the prior ablation, priors from demonstrations), verbatim.
    for extra in EXTRA_SECTIONS:
        if extra.is_file():
            out += [extra.read_text().rstrip(), ""]
    out += _commands(grid_runs, states, manifest, by_dir)
    docs.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(docs, "\n".join(out) + "\n")
