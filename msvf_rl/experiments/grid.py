"""What the reproduction grid is: its entries, the stress conditions of its finished runs, and
the runs it expands to (``RunSpec``), with the ``--only`` selection of them."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from msvf_rl.experiments.sweep import ensure_evaluated, evaluate_args
from msvf_rl.training.run_files import result_path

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
    # The snapshots its study evaluates (() = every one): the archive keeps a run's checkpoint
    # and those snapshots while one of them is not evaluated, and only the last once all are.
    evaluated_epochs: tuple[int, ...] = ()
    # Overrides of one method on top of ``overrides``, ((method, overrides, label), ...): a run's
    # block then carries the label (``baseline [MSVF before #23]``), so its runs are never one
    # cell with those of the default.
    method_overrides: tuple[tuple[str, tuple[str, ...], str], ...] = ()

    def overrides_of(self, method: str) -> tuple[str, ...]:
        return next((ov for m, ov, _ in self.method_overrides if m == method), ())

    def block_of(self, method: str) -> str:
        """The table block of ``method``'s runs: ``block``, labelled with the method's own overrides."""
        label = next((lb for m, _, lb in self.method_overrides if m == method), None)
        return f"{self.block} [{label}]" if label else self.block


# The MSVF of every msvf_residual run trained before the thesis-faithful one became the default
# (issue #23: conf/policy/msvf_residual.yaml), MSVFNominal's own defaults: the entries that hold
# such runs pin it, so their declared commands still train what their archived runs are.
PRE23_MSVF = ("policy.msvf.speed=exp_tanh", "policy.msvf.center=construction", "policy.msvf.lipschitz=true")
PRE23 = (("msvf_residual", PRE23_MSVF, "MSVF before #23"),)


ALL4 = ("mlp", "msvf", "linear_residual", "msvf_residual")
ALL3 = ("mlp", "linear_residual", "msvf_residual")
GRID: list[Entry] = [
    # Thesis tables 5.1 / 5.2, block "baseline" (5.2.1-5.2.2, 5.2.6).
    Entry("box2d_baseline", "box2d", ALL4, (0, 1, 2), 300, method_overrides=PRE23),
    Entry("box3d_baseline", "box3d", ALL4, (0, 1, 2), 300, method_overrides=PRE23),
    Entry("franka_box_baseline", "franka_box", ALL3, (0, 1), 300, method_overrides=PRE23),
    Entry("franka_ubongo_baseline", "franka_ubongo", ALL3, (0, 1), 300, method_overrides=PRE23),
    # The default msvf_residual since #23 (the thesis-faithful MSVF): the tasks of the ablation that
    # decided it, and box2d, the default run's task (README).
    Entry("box2d_msvf_default", "box2d", ("msvf_residual",), (0, 1, 2), 300),
    Entry("box3d_msvf_default", "box3d", ("msvf_residual",), (0, 1, 2), 300),
    Entry("franka_box_msvf_default", "franka_box", ("msvf_residual",), (0, 1), 300),
    # Block "vic" (5.2.4): the residual also outputs the stiffness.
    Entry("box2d_vic", "box2d", ("msvf_residual",), (0, 1, 2), 300, "vic", ("vic=true",), method_overrides=PRE23),
    Entry("box3d_vic", "box3d", ("msvf_residual",), (0, 1, 2), 300, "vic", ("vic=true",), method_overrides=PRE23),
    Entry("franka_box_vic", "franka_box", ("msvf_residual",), (0, 1), 300, "vic", ("vic=true",),
          method_overrides=PRE23),
    Entry("franka_ubongo_vic", "franka_ubongo", ("msvf_residual",), (0, 1), 300, "vic", ("vic=true",),
          method_overrides=PRE23),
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
    def block(self) -> str:
        return self.entry.block_of(self.method)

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
                ov = [f"env={e.env}", f"policy={m}", f"seed={seed}", *COMMON, *e.overrides, *e.overrides_of(m), *extra]
                runs.append(RunSpec(e, m, seed, epochs or e.epochs, ov, root / "runs" / e.name / m / f"seed_{seed}"))
    return runs


# The committed copy of the grid's runs (``<archive>/<entry>/<method>/seed_<s>``): other studies
# compare against it instead of training the grid's settings again.
GRID_ARCHIVE = Path("docs/results/runs")


def archived_grid_runs(entry: str, method: str, archive: Path = GRID_ARCHIVE) -> list[RunSpec]:
    """The archived runs of one grid cell (``entry``, e.g. "box3d_baseline", x ``method``), seed
    order, those the archive holds; their ``dir`` is the archive's copy (read-only use)."""
    (e,) = [e for e in GRID if e.name == entry]
    return [r for r in archived(expand([e], archive), archive) if r.method == method]


def archived(specs: list[RunSpec], archive: Path) -> list[RunSpec]:
    """``specs`` (expanded with ``archive`` as their root) pointed at the archive's copies, those
    it holds: the archive mirrors <root>/runs (msvf_rl.experiments.archive), the same relative path."""
    return [replace(r, dir=d) for r in specs if (d := archive / r.dir.relative_to(archive / "runs")).is_dir()]


def selection_words(runs: list[RunSpec]) -> set[str]:
    """Every word ``select`` can match in ``runs``."""
    return {w for r in runs for w in r.words}


def _terms(only: list[str]) -> list[str]:
    """``only``'s words, one per term: a quoted ``"box3d seed_0"`` is the two words it reads as."""
    return [w for arg in only for w in arg.split()]


def unknown_words(runs: list[RunSpec], only: list[str]) -> list[str]:
    """The words of ``only`` (commas split a word into alternatives) that match no run."""
    words = selection_words(runs)
    return [w for term in _terms(only) for w in term.split(",") if w not in words]


def select(runs: list[RunSpec], only: list[str]) -> list[RunSpec]:
    """The runs matching every word of ``only``; a word with commas matches any of its parts."""
    return [r for r in runs if all(set(w.split(",")) & r.words for w in _terms(only))]
