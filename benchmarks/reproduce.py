"""Reproduce the thesis' comparison (tables 5.1 and 5.2) and test robustness beyond it.

    python benchmarks/reproduce.py --dry-run                     # the grid, each run's state, the commands
    python benchmarks/reproduce.py --only box2d --max-runs 4     # one sitting: train <= 4 runs, evaluate
    python benchmarks/reproduce.py --robustness                  # + stress tests of every finished run
    python benchmarks/reproduce.py --report-only                 # only rewrite docs/results.md

The grid (``GRID`` below, a list of entries: env x methods x seeds x epochs + training
overrides) is trained with ``msvf_rl.training.sweep``: every run lives in a fixed directory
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
training options (for tiny test grids; use them with their own ``--root``).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import fcntl
import json
import math
import shlex
import shutil
import sys
import time
import traceback
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

from msvf_rl.training.config import ENVS
from msvf_rl.training.report import (Run, cost_markdown, find_runs, mean_ci95, ordering_markdown, plot_learning_curves,
                                     tables_markdown)
from msvf_rl.training.run_files import atomic_write_text
from msvf_rl.training.run_files import result_path
from msvf_rl.training.sweep import ensure_evaluated, ensure_trained, evaluate_args, finished_epochs, train_command

ROOT = Path("outputs/reproduce")
DOCS = Path("docs/results.md")
ARCHIVE = Path("docs/results/runs")  # the archive of ROOT (committed: the grid's durable state)
EPISODES = 1000
# Written by benchmarks/prior_ablation.py and docs of the demonstrations work; appended to DOCS.
EXTRA_SECTIONS = (Path("docs/results/prior_ablation.md"), Path("docs/results/priors_from_demos.md"))
# Training options of every run (the thesis settings are the defaults of python -m msvf_rl.train:
# 100 envs x 100 steps per epoch, conf/ppo/thesis.yaml); snapshots every 50 epochs.
COMMON = ("threads=1", "eval_every=50")


@dataclass(frozen=True)
class Entry:
    """One block of the grid: ``env`` x ``methods`` x ``seeds``, ``epochs`` each."""

    name: str
    env: str
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    epochs: int
    block: str = "baseline"  # the thesis table block (msvf_rl.training.report.block_of)
    overrides: tuple[str, ...] = ()  # extra python -m msvf_rl.train overrides


ALL4 = ("mlp", "msvf", "linear_residual", "msvf_residual")
ALL3 = ("mlp", "linear_residual", "msvf_residual")
GRID: list[Entry] = [
    # Thesis tables 5.1 / 5.2, block "baseline" (5.2.1-5.2.2, 5.2.6).
    Entry("box2d_baseline", "box2d", ALL4, (0, 1, 2), 300),
    Entry("box3d_baseline", "box3d", ALL4, (0, 1, 2), 300),
    Entry("franka_box_baseline", "franka_box", ALL3, (0, 1), 300),
    Entry("franka_ubongo_baseline", "franka_ubongo", ALL3, (0, 1), 300),
    # Block "vic" (5.2.4): the residual also outputs the stiffness.
    Entry("box2d_vic", "box2d", ("msvf_residual",), (0, 1, 2), 300, "vic", ("vic=true",)),
    Entry("box3d_vic", "box3d", ("msvf_residual",), (0, 1, 2), 300, "vic", ("vic=true",)),
    Entry("franka_box_vic", "franka_box", ("msvf_residual",), (0, 1), 300, "vic", ("vic=true",)),
    Entry("franka_ubongo_vic", "franka_ubongo", ("msvf_residual",), (0, 1), 300, "vic", ("vic=true",)),
]


@dataclass(frozen=True)
class Condition:
    """A stress test: ``python -m msvf_rl.evaluate`` overrides of the last snapshot, ``tag``."""

    tag: str
    overrides: tuple[str, ...]
    description: str
    deterministic: bool = False  # evaluate the mean action instead of sampling

    @property
    def _file_tag(self) -> str:
        # a deterministic result is already named epoch_N_det by result_path
        return "" if self.deterministic else self.tag

    def evaluate(self, run_dir: Path, epoch: int, episodes: int) -> None:
        ensure_evaluated(run_dir, epoch, episodes, self.deterministic, list(self.overrides), self._file_tag)

    def result_key(self, epoch: int) -> str:
        """This condition's key in ``eval_results``."""
        return result_path(Path("."), epoch, self.deterministic, self._file_tag).stem

    @property
    def flags(self) -> str:
        """The arguments this condition puts into a plain ``msvf_rl.evaluate`` command."""
        return "deterministic=true" if self.deterministic else " ".join([*self.overrides, f"tag={self.tag}"])

    def command(self, run_dir: Path, epoch: str, episodes: int) -> str:
        return " ".join(["python", *evaluate_args(run_dir, epoch, episodes, self.deterministic,
                                                  list(self.overrides), self._file_tag)])


_PI = "3.14159265"
ROBUSTNESS: dict[str, list[Condition]] = {
    "box2d": [
        Condition("behind", ("+env.start_region.x=[-0.99,-0.8]",),
                  "start x in [-0.99, -0.8], behind the slot (training: [0.8, 0.99])"),
        Condition("wide_angle", (f"+env.start_region.theta=[-{_PI},{_PI}]",),
                  "start theta in [-pi, pi] (training: [-pi/2, pi/2])"),
        Condition("push", ("+env.push.step=25", "+env.push.impulse=[0.0,0.5,0.0]"),
                  "push: velocity change +0.5 m/s along y before control step 25 (free-space speed 1 m/s)"),
    ],
    "box3d": [
        Condition("low", ("+env.start_region.z=[0.3,0.5]",),
                  "start z in [0.3, 0.5], closer above the hole (training: [0.8, 0.99])"),
        Condition("wide_angle", tuple(f"+env.start_region.{k}=[-{_PI},{_PI}]" for k in ("rx", "ry", "rz")),
                  "start Euler angles rx, ry, rz in [-pi, pi] (training: [-pi/2, pi/2])"),
        Condition("push", ("+env.push.step=15", "+env.push.impulse=[0.0,0.5,0.0,0.0,0.0,0.0]"),
                  "push: velocity change +0.5 m/s along y before control step 15"),
    ],
    **{env: [
        Condition("wide_start", ("+env.start_region.joint_noise=[-0.15,0.15]",),
                  "start joint noise +-0.15 rad per joint (training: +-0.05 rad)"),
        Condition("push", ("+env.push.step=15", "+env.push.impulse=[0.0,0.3,0.0,0.0,0.0,0.0]"),
                  "push: object velocity change +0.3 m/s along y before control step 15 "
                  "(applied as the minimum-norm joint velocity change)"),
    ] for env in ("franka_box", "franka_ubongo")},
}
# Not a stress test but the policy a user deploys: the thesis' tables sample their evaluation
# actions, as ours do, and 5.2.8 checks the mean separately; it can stall where sampling gets past the rim.
MEAN_ACTION = Condition("det", (), "the mean action (`deterministic=true`) from the training starts",
                        deterministic=True)
for _conds in ROBUSTNESS.values():
    _conds.append(MEAN_ACTION)


@dataclass
class RunSpec:
    entry: Entry
    method: str
    seed: int
    epochs: int
    overrides: list[str]  # python -m msvf_rl.train overrides (epochs and hydra.run.dir added by sweep)
    dir: Path

    @property
    def id(self) -> str:
        return f"{self.entry.name}/{self.method}/seed_{self.seed}"

    @property
    def words(self) -> set[str]:
        return {self.entry.name, self.entry.env, self.method, self.entry.block, f"seed_{self.seed}"}

    def frames_planned(self) -> int:
        opts = dict(o.split("=", 1) for o in self.overrides if "=" in o)
        return self.epochs * int(opts.get("num_envs", 100)) * int(opts.get("ppo.horizon", 100))


def expand(grid: list[Entry], root: Path, epochs: int | None = None, extra: list[str] = ()) -> list[RunSpec]:
    """The runs of ``grid`` in sitting order: per entry, seed by seed, all methods of a seed
    first (a partial grid then has every cell with one seed before any cell has two)."""
    runs = []
    for e in grid:
        for seed in e.seeds:
            for m in e.methods:
                ov = [f"env={e.env}", f"policy={m}", f"seed={seed}", *COMMON, *e.overrides, *extra]
                runs.append(RunSpec(e, m, seed, epochs or e.epochs, ov, root / "runs" / e.name / m / f"seed_{seed}"))
    return runs


def select(runs: list[RunSpec], only: list[str]) -> list[RunSpec]:
    return [r for r in runs if all(set(w.split(",")) & r.words for w in only)]


def _display(cmd: list[str]) -> str:
    return shlex.join(["python" if c == sys.executable else c for c in cmd])


def epoch_of(path: Path) -> int | None:
    """N of an untagged ``epoch_N.<ext>`` file; None for a tagged result (``epoch_N_<tag>``)."""
    parts = path.stem.split("_", 2)
    return int(parts[1]) if len(parts) == 2 else None


def snapshots(run_dir: Path) -> list[int]:
    return sorted(epoch_of(p) for p in (run_dir / "policy").glob("epoch_*.pt"))


def state_of(r: RunSpec) -> tuple[str, int]:
    have = finished_epochs(r.dir) if (r.dir / "checkpoint.pt").is_file() else 0
    if have == 0 and (r.dir / "policy" / f"epoch_{r.epochs}.pt").is_file() \
            and (r.dir / "eval" / f"epoch_{r.epochs}.json").is_file():
        return "done", r.epochs  # restored from the archive, which keeps no checkpoint of a finished run
    if have >= r.epochs:
        return "done", have
    return ("partial", have) if have > 0 else ("missing", 0)


TRAIN_COMMANDS = "train_commands.json"  # a run's training commands, kept with it in the archive


def logged_commands(log: Path) -> list[str]:
    """The commands sweep ran for a run (its log holds a ``$ <command>`` line per call)."""
    if not log.is_file():
        return []
    py = shlex.quote(sys.executable)
    return [ln[2:].replace(py, "python", 1) for ln in log.read_text(errors="replace").splitlines()
            if ln.startswith("$ ")]


def train_commands(r: RunSpec) -> list[str]:
    """The run's training commands: those of its log here, else those archived with it."""
    cmds = logged_commands(r.dir.parent / f"{r.dir.name}.log")
    if not cmds and (r.dir / TRAIN_COMMANDS).is_file():
        cmds = json.loads((r.dir / TRAIN_COMMANDS).read_text())["commands"]
    return cmds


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
    state, have = state_of(r)
    entry = manifest["runs"].setdefault(r.id, {})
    entry.update(dir=str(r.dir), env=r.entry.env, method=r.method, block=r.entry.block, seed=r.seed,
                 epochs_planned=r.epochs, epochs_done=have, state=state,
                 train_commands=train_commands(r), **kw)
    entry.setdefault("overrides", r.overrides)  # the overrides the run was started with


# ----------------------------------------------------------------------------- phases
def train_and_evaluate(runs: list[RunSpec], args, root: Path) -> list[str]:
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
            write_results(root, args.docs, expand(GRID, root, args.epochs, _extra(args)), args)
    return failures


def dry_run(runs: list[RunSpec], args) -> None:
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
        line = f"{r.id:<46} {label:<22}"
        if state == "done":
            line += f" evaluated {n_eval}/{len(snaps)} snapshots"
            conds = ROBUSTNESS.get(r.entry.env, [])
            if conds and snaps:
                line += f", robustness {sum(c.result_key(snaps[-1]) in res for c in conds)}/{len(conds)}"
        print(line)
        if state == "missing":
            print("    train: " + _display(train_command(r.dir, [*r.overrides, f"epochs={r.epochs}"])))
        elif state == "partial":
            print(f"    train: python -m msvf_rl.train resume={r.dir} epochs={r.epochs} "
                  f"hydra.run.dir={r.dir}/.resume/<time> progress=false")
        print("    eval:  " + " ".join(["python", *evaluate_args(r.dir, "<each snapshot>", args.episodes)]))
        if args.robustness:
            for c in ROBUSTNESS.get(r.entry.env, []):
                print("    robustness: " + c.command(r.dir, "<last>", args.robustness_episodes))
    print(f"\n{len(runs)} runs selected: {counts['done']} done, {counts['partial']} partial, "
          f"{counts['missing']} missing" + (f"; this invocation would train at most {args.max_runs}"
                                            if args.max_runs is not None else ""))


# ----------------------------------------------------------------------------- docs/results.md
def _fmt(values: list[float]) -> str:
    if not values:
        return "-"
    m, ci = mean_ci95(values)
    return f"{m:.2f} ± {'n/a' if math.isnan(ci) else f'{ci:.2f}'} (n={len(values)})"


def robustness_markdown(grid_runs: list[RunSpec]) -> str:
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
            cells[(r.entry.block, r.method)].append(r)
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
                _fmt(vals[n]) + (f" @{'/'.join(map(str, sorted(epochs[n])))}" if vals[n] else "")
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
        key = (g.entry.block, g.entry.env, g.method)
        if key not in have and key not in seen:
            seen.add(key)
            out.append(Run(g.dir, g.entry.env, g.method, g.entry.block, g.seed))
    return out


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


def _target_lines(evaluated: list[Run]) -> str:
    """The issue's acceptance target: msvf_residual success >= 0.95 on Box2D and Box3D (baseline)."""
    lines = []
    for env in ("box2d", "box3d"):
        rs = [r for r in evaluated if r.block == "baseline" and r.env == env and r.method == "msvf_residual"]
        finals = [r.evals[max(r.evals)]["success_rate"] for r in rs if r.evals]
        if not finals:
            lines.append(f"- msvf_residual on {env}: no evaluated run yet (target success >= 0.95).")
            continue
        m, ci = mean_ci95(finals)
        verdict = "meets" if min(finals) >= 0.95 else "misses"
        lines.append(f"- msvf_residual on {env}: success {m:.3f}" + ("" if math.isnan(ci) else f" ± {ci:.3f}")
                     + f" over {len(finals)} seed(s) at epoch {max(max(r.evals) for r in rs)}, lowest seed "
                     f"{min(finals):.3f}: {verdict} the target >= 0.95 (thesis 1.00).")
    return "\n".join(lines) + "\n"


def write_results(root: Path, docs: Path, grid_runs: list[RunSpec], args) -> None:
    docs = Path(docs)
    found = find_runs([root / "runs"]) if (root / "runs").is_dir() else []
    by_dir = {Path(r.path).resolve(): r for r in found}
    grid_dirs = {g.dir.resolve() for g in grid_runs}
    # Tables and curves from every evaluated snapshot of the grid's runs: a finished run's, and
    # a shorter sitting's (--epochs), whose cells then say the epoch they are at (@N).
    evaluated = [r for r in found if Path(r.path).resolve() in grid_dirs and r.evals]
    manifest = load_manifest(root)
    states = {g.id: state_of(g) for g in grid_runs}
    stranded = {g.id: stranded_at(g) for g in grid_runs}  # these count as partial
    n = defaultdict(int)
    for g in grid_runs:
        n["partial" if stranded[g.id] is not None else states[g.id][0]] += 1

    out = ["# Results: reproducing the thesis' comparison\n",
           f"Written by `python benchmarks/reproduce.py` on {datetime.datetime.now():%Y-%m-%d %H:%M} from the runs "
           f"under `{root}/runs` (grid state: `{root}/grid.json`). Rewrite this file from what is there with "
           f"`python benchmarks/reproduce.py --report-only --root {root} --docs {docs}"
           + (f" --archive {args.archive}" if getattr(args, "archive", None) else "") + "`; continue the grid "
           f"with `python benchmarks/reproduce.py --root {root} --robustness` (finished runs are skipped, "
           "interrupted ones resumed)."
           + (f" The evidence of every run (resolved config, versions, git commit, metrics, training commands, "
              f"every evaluation result, last policy snapshot; the checkpoint of a run short of its epochs) is "
              f"mirrored into `{args.archive}`, so each number below can be checked and re-evaluated with "
              f"`python -m msvf_rl.evaluate run=<that dir>`, and a fresh clone continues the grid from there."
              if getattr(args, "archive", None) else "") + "\n",
           f"**Grid state: {n['done']} of {len(grid_runs)} runs finished, {n['partial']} partial, "
           f"{n['missing']} missing.** Tables show mean ± 95 % confidence interval over the evaluated seeds "
           f"(n = seeds), `@N` the epoch, the thesis' value in brackets; `-` marks a cell without an "
           f"evaluated run. Evaluation: {args.episodes} stochastic episodes per snapshot "
           "(`python -m msvf_rl.evaluate`, eval seed 12345: every snapshot sees the same starts), the step "
           "limit counted for failures, as in the thesis (5.1.3).\n"]

    out.append("## Budget\n")
    out.append("| entry | env | block | methods | seeds | epochs | env steps per run | training overrides | "
               "finished | partial | missing |")
    out.append("|---|---|---|---|---|---|---|---|---|---|---|")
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
                   f"{rs[0].epochs} | {rs[0].frames_planned():,} | `{' '.join(rs[0].overrides[3:])}` | "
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

    out.append("## Tables 5.1 and 5.2: ours beside the thesis\n")
    out.append(tables_markdown(evaluated + _placeholders(grid_runs, evaluated)))

    out.append("## Method ordering\n")
    out.append("Methods ranked by mean steps to insert (failures count as the step limit, so a rank also reflects "
               "the success rate) at epoch 50 (learning speed) and at the last epoch every run of every method "
               "on the task has evaluated (one budget per row), beside the thesis' rank of the same methods at "
               "epoch 300 (table 5.1). `≈`: the neighbours' 95 % intervals overlap (n >= 2 both); `<` otherwise, "
               "which with n = 1 is one seed, not a significant difference.\n")
    out.append(ordering_markdown(evaluated) or "Fewer than two methods evaluated on any task yet.\n")
    out.append(_target_lines(evaluated))
    out.append(DIFFERENCES)

    out.append("## Learning curves\n")
    pngs = plot_learning_curves(evaluated, docs.parent / "results") if evaluated else []
    if pngs:
        out.append("Success rate and steps to insert at every snapshot (mean and 95 % band over seeds; the "
                   f"{args.episodes}-episode evaluations).\n")
        for p in pngs:
            rel = p.relative_to(docs.parent)
            out.append(f"![{p.stem}]({rel.as_posix()})\n")
    else:
        out.append("No evaluated run yet.\n")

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
    out.append("## Commands\n")
    out.append("Training: `python -m msvf_rl.train` with the overrides below (the resolved configuration is the "
               "run's `config.yaml`); an interrupted run was continued with the `resume=` command listed after it. "
               "Evaluation: the `command` field of each result file `eval/epoch_N[_tag].json`.\n")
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
    docs.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(docs, "\n".join(out) + "\n")


# ----------------------------------------------------------------------------- archive
ARCHIVED = ("config.yaml", "git.json", "versions.json", "metrics.csv")


def archive_runs(root: Path, grid_runs: list[RunSpec], dest: Path) -> int:
    """Mirror every started run into ``dest/<entry>/<method>/seed_<s>``: resolved config,
    versions, git commit, per-epoch metrics, training commands, every evaluation result and the
    last policy snapshot (enough for ``python -m msvf_rl.evaluate|record|plot_fields run=<that
    dir>``), a few hundred kB per run; a run short of its declared epochs (``Entry.epochs``) or
    with a snapshot not yet evaluated also keeps its training checkpoint and every snapshot, so
    a later sitting elsewhere can resume, extend or finish evaluating it. Returns the number of
    runs archived."""
    n = 0
    for g in grid_runs:
        out = dest / g.dir.relative_to(root / "runs")
        state, have = state_of(g)
        if state == "missing" or out.resolve() == g.dir.resolve():
            continue
        snaps = snapshots(g.dir)
        # Short of its epochs, or trained but killed before every snapshot was evaluated: keep
        # what resuming needs (the checkpoint and every snapshot), or those evaluations are lost.
        unevaluated = set(snaps) - set(evaluated_snapshots(g, eval_results(g)))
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
        atomic_write_text(tmp / TRAIN_COMMANDS, json.dumps({"overrides": g.overrides, "commands": train_commands(g)},
                                                           indent=2))
        for res in (g.dir / "eval").glob("epoch_*.json"):
            shutil.copy2(res, tmp / "eval" / res.name)
        for e in snaps if short else snaps[-1:]:
            shutil.copy2(g.dir / "policy" / f"epoch_{e}.pt", tmp / "policy" / f"epoch_{e}.pt")
        shutil.rmtree(out, ignore_errors=True)  # a mirror: nothing stale (a replaced run's results) survives
        tmp.rename(out)
        n += 1
    return n


def restore_runs(root: Path, grid_runs: list[RunSpec], src: Path) -> int:
    """Copy the archived runs that ``root`` lacks (no checkpoint, no evaluation) back into it, so
    the grid continues where the archive left it. Returns the number of runs restored."""
    n = 0
    for g in grid_runs:
        arch = src / g.dir.relative_to(root / "runs")
        if not (arch / "config.yaml").is_file() or arch.resolve() == g.dir.resolve():
            continue
        if (g.dir / "checkpoint.pt").is_file() or any((g.dir / "eval").glob("epoch_*.json")):
            continue  # the working copy is ahead of (or equal to) the archive
        shutil.copytree(arch, g.dir, dirs_exist_ok=True)
        n += 1
    return n


# ----------------------------------------------------------------------------- main
def _extra(args) -> list[str]:
    return ([f"num_envs={args.num_envs}"] if args.num_envs else []) + list(args.set or [])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 2)[2],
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
    args = p.parse_args(argv)
    if args.no_archive:
        args.archive = None
    elif args.archive is None and args.root == ROOT:
        args.archive = ARCHIVE
    args.robustness_episodes = args.robustness_episodes or args.episodes
    words = {w for r in expand(GRID, args.root) for w in r.words}
    bad = [w for arg in args.only for w in arg.split(",") if w not in words]
    if bad:
        p.error(f"--only: unknown word(s) {bad}; valid: {sorted(words)}")
    grid_runs = expand(GRID, args.root, args.epochs, _extra(args))
    runs = select(grid_runs, args.only)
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


if __name__ == "__main__":
    raise SystemExit(main())
