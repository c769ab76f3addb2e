"""Residual RL from priors fitted to demonstrations (issue #24), beside PPO from scratch.

Per task of ``TASKS`` and seed of ``SEEDS``, the prior is made first, with the public commands:
10 demonstrations (``python -m msvf_rl.demos env=<task> episodes=10 seed=<s>``) and the MSVF
fitted to them (``python -m msvf_rl.pretrain ... FIT``, which also runs the fitted nominal alone
for 1,000 episodes with its mean action), in ``<root>/fits/<task>/seed_<s>/``. Then PPO
(thesis settings, ``EPOCHS`` epochs, snapshots every 5) trains the arms of ``ARMS``:

- ``prior``: msvf_residual from the fitted nominal (``policy.nominal_init``, the nominal scaled
  into the velocity limits as it was fitted), exploration noise in proportion to the nominal's
  command (``policy.noise=nominal_relative``, floor 0.05) at starting log-std ``LOG_STD``;
- ``prior_dart``: the same from the prior fitted to noisy demonstrations (``DART_NOISE``, in
  ``<root>/fits/<task>/seed_<s>_dart/``; see there);
- ``prior_dart_matched`` (franka_box only, ``ARM_TASKS``; ``MATCHED_EPOCHS`` epochs, the
  target's horizon): ``prior_dart`` with its starting noise chosen per prior and a step size
  matched to it. Before the run trains, ``starting_noise_scan`` runs the epoch-0 policy
  (``MATCHED_EPISODES`` episodes each) and picks the largest log-std of ``MATCHED_LOG_STDS``
  whose sampled success keeps >= ``MATCHED_KEEP`` of the mean action's (written to
  ``<prior>/noise_matched.json``); ``ppo.lr_actor`` is ``MATCHED_LR``. Why: at ``LOG_STD`` the
  franka_box seed-1 and seed-2 priors' sampled success @10 stayed at 0.855 / 0.890 with the mean
  action at 0.999 / 1.000, because in 10 epochs PPO moves the log-std by only 0.002-0.04; and at
  log-std -3 the thesis' lr 3e-4 moves the mean by more than the small noise explores (seed-1
  checks, session 26: -3 / 3e-4 @10 0.847, -3 / 3e-5 0.907, -3.5 / 3e-5 0.970);
- ``scratch``: msvf_residual as in the reproduction grid (log-std -0.5);
- ``bc_mlp``: the MLP behaviour-cloned on the same 10 demonstrations (``policy.bc_init``),
  starting noise as the grid's (log-std -0.5).

Both starting noises follow one rule, measured with ``benchmarks/prior_noise.py``: the largest
starting log-std at which the sampled epoch-0 policy keeps >= 0.9 of its mean action's success,
on every task (seed-0 priors, ``loss=relative``, 100 episodes). These priors approach the
opening slowly and precisely; a constant std is several times their command there and walks the
object off its line (session 22: 0.860 of the Ubongo prior's 1.000 kept at log-std -4, and the
franka_box seed-1 prior 0.140 of its 0.840). With the noise scaled by the command: franka_ubongo
1.000 (mean action) and 1.000 / 0.970 / 0.860 sampled at -3 / -2 / -1.5; franka_box 0.900 and
0.990 / 0.990 / 1.000 / 0.910 at -3 / -2 / -1.5 / -1; box3d 1.000 and 1.000 / 1.000 / 0.580 at -2
/ -1.5 / -1. One value for every task, the smallest of the three: ``LOG_STD`` = -2 (sigma 0.135
where the prior's command is at its limit, 0.007 at the goal). Until session 23 the prior arm
ran with a constant std at -4; those runs were moved aside (git history and
docs/results/priors_from_demos.md keep their figures).
The behaviour-cloned MLP inserts 0.000 with its mean action,
so nothing is lost at any noise: the grid's -0.5 (with -2.5, PPO diverged at epoch 5). Each
snapshot of ``REPORT_EPOCHS`` is evaluated with 1,000 stochastic episodes, those of
``DET_EPOCHS`` also with 1,000 of the mean action (eval seed 12345). The runs are grid runs
(block "priors", same layout, resume and archive); the priors are archived beside them
(``<archive>/fits``: demonstrations, nominal checkpoint and its fit report, a few hundred kB).
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

from msvf_rl import registry
from msvf_rl.experiments.grid import PRE23_MSVF, Entry, RunSpec, expand
from msvf_rl.experiments.state import eval_results
from msvf_rl.experiments.sweep import ensure_evaluated, run_logged
from msvf_rl.training.report import CELL_CAPTION, mean_ci_cell, step_limit
from msvf_rl.training.run_files import atomic_write_text

TASKS = ("box3d", "franka_box", "franka_ubongo")
SEEDS = (0, 1, 2)
EPOCHS = 50
REPORT_EPOCHS = (5, 10, 25, 50)
DET_EPOCHS = (10, 50)  # the mean action too (the target: >= 0.95 by epoch 10)
NOMINAL_TAG = "nominal"  # result tag of the mean action with the residual's command off
EPISODES = 1000
DEMOS = 10
# Measured (seed 0, the nominal alone): lr 1e-2 box3d 0.806, the default lr 3e-3 0.030 (both
# loss=scaled); loss=relative then box3d 0.995, franka_box 0.910, franka_ubongo 1.000 (200
# episodes; scaled: 0.800, 0.000, 0.561 of 1,000).
FIT = ("lr=1e-2", "iterations=3000", "loss=relative")
FIT_EVAL_EPISODES = EPISODES  # the fitted nominal alone
LOG_STD = -2.0  # benchmarks/prior_noise.py with NOISE: the largest log-std keeping >= 0.9 on every task (see above)
NOISE = ("policy.noise=nominal_relative",)
# arm -> (method, overrides); "{prior}" / "{demos}" are the seed's nominal checkpoint / demonstrations.
# The prior from noisy demonstrations (``python -m msvf_rl.demos noise=<std>``: the executed
# command gets Gaussian noise, the recorded label stays the demonstrator's, DART): the clean
# demonstrations never leave the demonstrator's path, so a fitted prior that arrives at the
# opening a few mm or a few degrees off has only the fit's extrapolation there, and on franka_box
# it pushes on and jams at the entry (session 25: every failure of the seed-0 prior alone ends
# 4.9 cm above the goal, pitched 0.05 rad; fitted to demonstrations with noise 0.01 the nominal
# alone inserts seed 0 1,000 of 1,000 (clean: 0.897 of 1,000), seed 1 0.998 of 1,000 (clean 0.833)).
# Per task the largest std of (0.005, 0.01, 0.02) at which the demonstrator still inserts 10 of
# its 10 seed-0 episodes (box3d 1.0 / 0.0 / 0.0; franka_box 1.0 / 1.0 / 0.4; franka_ubongo 1.0 /
# 1.0 / 0.2): box3d's 2 mm tolerance is tighter. Measured then (seed 0, nominal alone): franka_ubongo
# 1.000 (clean 1.000), but box3d 0.002 (clean 0.993): its noisy demonstrations fit badly.
DART_NOISE = {"box3d": 0.005, "franka_box": 0.01, "franka_ubongo": 0.01}
PRIOR_KINDS = ("", "dart")  # prior_dir's suffix: the demonstrations' kind
# prior_dart_matched (see the docstring): the scan's candidates, the fraction of the mean action's
# success a candidate must keep, the episodes per candidate, the actor's step size, the epochs.
MATCHED_LOG_STDS = (-2.0, -2.5, -3.0, -3.5, -4.0)
MATCHED_KEEP = 0.95
MATCHED_EPISODES = 200
MATCHED_LR = 3e-5
MATCHED_EPOCHS = 10
MATCHED_FILE = "noise_matched.json"
LOG_STD_SLOT = "{log_std}"  # in an arm's overrides: the starting log-std its prior's scan chose
ARMS: dict[str, tuple[str, tuple[str, ...]]] = {
    "prior": ("msvf_residual", ("policy.nominal_limit=true", "policy.nominal_init={prior}",
                                f"policy.log_std_init={LOG_STD}", *NOISE)),
    "prior_dart": ("msvf_residual", ("policy.nominal_limit=true", "policy.nominal_init={prior_dart}",
                                     f"policy.log_std_init={LOG_STD}", *NOISE)),
    "prior_dart_matched": ("msvf_residual", ("policy.nominal_limit=true", "policy.nominal_init={prior_dart}",
                                             f"policy.log_std_init={LOG_STD_SLOT}", f"ppo.lr_actor={MATCHED_LR}",
                                             *NOISE)),
    "scratch": ("msvf_residual", PRE23_MSVF),  # the grid's MSVF (trained before #23's default)
    "bc_mlp": ("mlp", ("policy.bc_init={demos}",)),
}
ARM_TASKS = {"prior_dart_matched": ("franka_box",)}  # the other arms run on every task of TASKS
ARM_EPOCHS = {"prior_dart_matched": MATCHED_EPOCHS}


def prior_dir(root: Path, task: str, seed: int, kind: str = "") -> Path:
    """The seed's demonstrations and fitted prior; ``kind`` "dart": from noisy demonstrations."""
    if kind not in PRIOR_KINDS:
        raise ValueError(f"prior kind {kind!r}; valid: {PRIOR_KINDS}")
    return root / "fits" / task / (f"seed_{seed}_{kind}" if kind else f"seed_{seed}")


def prior_kind(arm: str) -> str:
    """The kind of prior an arm starts from: "dart" where its overrides name ``{prior_dart}``."""
    return "dart" if any("{prior_dart}" in o for o in ARMS[arm][1]) else ""


def matched_log_std(root: Path, task: str, seed: int, kind: str = "dart") -> float | None:
    """The starting log-std the prior's noise scan chose (None: not scanned yet)."""
    f = prior_dir(root, task, seed, kind) / MATCHED_FILE
    return json.loads(f.read_text())["chosen"] if f.is_file() else None


def ensure_matched_noise(root: Path, task: str, seed: int, kind: str = "dart") -> float:
    """Scan the starting noises of the prior's epoch-0 policy unless done (``MATCHED_FILE``);
    returns the chosen log-std. Raises if none of ``MATCHED_LOG_STDS`` keeps enough."""
    from msvf_rl.training.pretrain import noise_row_text, starting_noise_scan

    d = prior_dir(root, task, seed, kind)
    if (chosen := matched_log_std(root, task, seed, kind)) is not None:
        return chosen
    overrides = [f"env={task}", "policy=msvf_residual", f"seed={seed}", "policy.nominal_limit=true",
                 f"policy.nominal_init={d / 'nominal.pt'}", *NOISE]

    def report(row):
        print(f"[{task}/{d.name} noise scan] {noise_row_text(row)}", flush=True)

    t0 = time.time()
    rows, chosen = starting_noise_scan(overrides, MATCHED_LOG_STDS, episodes=MATCHED_EPISODES, keep=MATCHED_KEEP,
                                       stop_at_kept=True, report=report)
    if chosen is None:
        raise RuntimeError(f"{d}: no starting log-std of {MATCHED_LOG_STDS} keeps >= {MATCHED_KEEP} of the mean "
                           f"action's success {rows[0][1].success_rate:.3f} ({MATCHED_EPISODES} episodes each)")
    atomic_write_text(d / MATCHED_FILE, json.dumps({
        "keep": MATCHED_KEEP, "episodes": MATCHED_EPISODES, "seconds": round(time.time() - t0, 1),
        "overrides": overrides, "chosen": chosen,
        "rows": [{"log_std": ls, "success_rate": st.success_rate, "mean_steps": st.mean_steps} for ls, st in rows]},
        indent=1))
    return chosen


def priors_runs(root: Path, epochs: int = EPOCHS) -> list[RunSpec]:
    """Seed by seed, then task, then arm (a partial study has every arm of seed 0 first); each
    run's overrides name its seed's prior."""
    entries = [Entry(f"{task}_{arm}", task, (method,), SEEDS, min(epochs, ARM_EPOCHS.get(arm, epochs)), "priors",
                     ("eval_every=5", *ov), evaluated_epochs=REPORT_EPOCHS)
               for task in TASKS for arm, (method, ov) in ARMS.items() if task in ARM_TASKS.get(arm, TASKS)]
    specs = expand(entries, root)
    for r in specs:
        d, dart = prior_dir(root, r.entry.env, r.seed), prior_dir(root, r.entry.env, r.seed, "dart")
        ls = matched_log_std(root, r.entry.env, r.seed)  # until scanned, the slot stays (prepare fills it)
        r.overrides = [o.format(prior=d / "nominal.pt", prior_dart=dart / "nominal.pt", demos=d / "demos",
                                log_std=LOG_STD_SLOT if ls is None else ls) for o in r.overrides]
    return sorted(specs, key=lambda r: (r.seed, TASKS.index(r.entry.env), list(ARMS).index(arm_of(r))))


def arm_of(r: RunSpec) -> str:
    return r.entry.name[len(r.entry.env) + 1:]


# ----------------------------------------------------------------------------- the priors
def prior_commands(root: Path, task: str, seed: int, kind: str = "") -> list[list[str]]:
    d = prior_dir(root, task, seed, kind)
    noise = [f"noise={DART_NOISE[task]}"] if kind == "dart" else []
    return [[sys.executable, "-m", "msvf_rl.demos", f"env={task}", f"episodes={DEMOS}", f"seed={seed}", *noise,
             f"out={d / 'demos'}"],
            [sys.executable, "-m", "msvf_rl.pretrain", f"demos={d / 'demos'}", f"seed={seed}", *FIT,
             f"eval_episodes={FIT_EVAL_EPISODES}", f"out={d / 'nominal.pt'}", "progress=false"]]


def ensure_prior(root: Path, task: str, seed: int, kind: str = "") -> dict:
    """Record the demonstrations and fit the prior unless done; returns the fit report
    (``nominal.json``) with the recording's figures under ``demos``."""
    d = prior_dir(root, task, seed, kind)
    demos_cmd, fit_cmd = prior_commands(root, task, seed, kind)
    log = d.parent / f"{d.name}.log"
    d.mkdir(parents=True, exist_ok=True)
    if not (d / "demos" / "meta.json").is_file():
        shutil.rmtree(d / "demos", ignore_errors=True)  # a half-written recording
        run_logged(demos_cmd, log)
    if not (d / "nominal.json").is_file():
        # a nominal.pt without its report is a fit cut off while writing: replace it
        run_logged(fit_cmd + (["overwrite=true"] if (d / "nominal.pt").exists() else []), log)
    return prior_report(d)


def prior_report(d: Path) -> dict:
    fit = json.loads((d / "nominal.json").read_text())
    fit["demos"] = json.loads((d / "demos" / "meta.json").read_text())
    return fit


def archive_priors(root: Path, dest: Path) -> None:
    """Mirror ``<root>/fits`` (finished priors only) into ``<dest>/fits``."""
    for d in sorted((root / "fits").glob("*/seed_*")):
        if (d / "nominal.json").is_file():
            out = dest / "fits" / d.relative_to(root / "fits")
            shutil.rmtree(out, ignore_errors=True)
            shutil.copytree(d, out)


def restore_priors(root: Path, src: Path) -> None:
    for d in sorted((src / "fits").glob("*/seed_*")):
        mine = root / "fits" / d.relative_to(src / "fits")
        if not (mine / "nominal.json").is_file() and mine.resolve() != d.resolve():
            shutil.rmtree(mine, ignore_errors=True)
            shutil.copytree(d, mine)


# ----------------------------------------------------------------------------- a sitting
def prepare(root: Path, archive: Path):
    """The sitting's hook before a run trains: its seed's prior exists and is archived."""
    def _prepare(r: RunSpec) -> None:
        ensure_prior(root, r.entry.env, r.seed)  # the bc_mlp arm's demonstrations too
        if prior_kind(arm_of(r)):
            ensure_prior(root, r.entry.env, r.seed, prior_kind(arm_of(r)))
        if any(LOG_STD_SLOT in o for o in r.overrides):
            ls = ensure_matched_noise(root, r.entry.env, r.seed, prior_kind(arm_of(r)))
            r.overrides = [o.replace(LOG_STD_SLOT, str(ls)) for o in r.overrides]
        archive_priors(root, archive)
    return _prepare


def _nominal_and_residual(method: str) -> bool:
    """Whether ``method``'s policy has both parts, so its residual command can be switched off."""
    m = registry.method(method)
    return m.nominal is not None and m.residual


def evaluate_priors(r: RunSpec, episodes: int) -> None:
    """The report snapshots, sampled, and at ``DET_EPOCHS`` with the mean action too; for the
    nominal + residual arms also the mean action with the residual's command off (the trained
    nominal alone): whether a mean action's shortfall comes from the prior or the residual."""
    for e in REPORT_EPOCHS:
        if (r.dir / "policy" / f"epoch_{e}.pt").is_file():
            for det in (False, True) if e in DET_EPOCHS else (False,):
                x = ensure_evaluated(r.dir, e, episodes, deterministic=det)
                print(f"[{r.id}] @{e}{' mean action' if det else ''}: success {x['success_rate']:.3f}, "
                      f"steps {x['mean_steps']:.1f}", flush=True)
            if e in DET_EPOCHS and _nominal_and_residual(r.method):
                x = ensure_evaluated(r.dir, e, episodes, deterministic=True, extra=["residual_command=false"],
                                     tag=NOMINAL_TAG)
                print(f"[{r.id}] @{e} mean action, residual command off: success {x['success_rate']:.3f}, "
                      f"steps {x['mean_steps']:.1f}", flush=True)


# ----------------------------------------------------------------------------- report
def _first_over(r: RunSpec, det: bool, threshold: float = 0.95) -> str:
    res = eval_results(r)
    epochs = DET_EPOCHS if det else REPORT_EPOCHS
    keys = {e: f"epoch_{e}_det" if det else f"epoch_{e}" for e in epochs}
    done = [e for e in epochs if keys[e] in res]
    for e in done:
        if res[keys[e]]["success_rate"] >= threshold:
            return str(e)
    return f">{done[-1]}" if done else "-"


def markdown(specs: list[RunSpec], root: Path) -> str:
    """The section "Residual RL from the fitted priors" of docs/results/priors_from_demos.md."""
    out = ["### Residual RL from the fitted priors", "",
           f"`python benchmarks/priors_from_demos.py` (msvf_rl/experiments/priors.py): per task and seed, "
           f"{DEMOS} demonstrations, the MSVF fitted to them (`python -m msvf_rl.pretrain {' '.join(FIT)}`), then "
           f"PPO (thesis settings, {EPOCHS} epochs x 10,000 env steps) from that prior (`prior`: "
           f"`policy.nominal_init`, `policy.nominal_limit=true`, `policy.noise=nominal_relative`, starting log-std {LOG_STD}; "
           f"`prior_dart`: the same from the prior fitted to {DEMOS} noisy demonstrations, `python -m msvf_rl.demos "
           f"noise=<std>` with std {', '.join(f'{t} {v}' for t, v in DART_NOISE.items())}; `prior_dart_matched`, "
           f"{', '.join(ARM_TASKS['prior_dart_matched'])} only, {MATCHED_EPOCHS} epochs: `prior_dart` starting at the "
           f"largest log-std of {', '.join(f'{v:g}' for v in MATCHED_LOG_STDS)} whose sampled epoch-0 success keeps "
           f">= {MATCHED_KEEP} of the mean action's ({MATCHED_EPISODES} episodes each, scanned per prior), "
           f"`ppo.lr_actor={MATCHED_LR}`), from scratch "
           f"(`scratch`: msvf_residual as in the grid, log-std -0.5) and from the MLP behaviour-cloned on the same "
           f"demonstrations (`bc_mlp`: `policy=mlp policy.bc_init`, log-std -0.5: it inserts 0.000 alone, so the rule "
           f"that chose {LOG_STD} for the prior keeps the grid's noise). 1,000 episodes per "
           f"snapshot, sampled and with the mean action (`det`), eval seed 12345. Cells: {CELL_CAPTION}.", ""]
    for task in TASKS:
        out += [f"#### {task}", ""]
        out += ["| the prior | demonstrations | seeds | demonstrations recorded in | fit time | fit error "
                "| nominal alone: success | steps |", "|---|---|---|---|---|---|---|---|"]
        for kind in PRIOR_KINDS:
            fits = [prior_report(d) for s in SEEDS
                    if (d := prior_dir(root, task, s, kind)).joinpath("nominal.json").is_file()]
            if kind and not fits:
                continue
            alone = [f["nominal_alone"] for f in fits if "nominal_alone" in f]
            out.append(
                f"| {task} | {f'noise {DART_NOISE[task]} (DART)' if kind else 'clean'} | {len(fits)} "
                f"| {mean_ci_cell([f['demos']['record_seconds'] for f in fits], '.1f', 0.0)} s "
                f"| {mean_ci_cell([f['fit_seconds'] for f in fits], '.0f', 0.0)} s "
                f"| {mean_ci_cell([f['final_error'] for f in fits], '.4f', 0.0)} "
                f"| {mean_ci_cell([a['success_rate'] for a in alone], '.3f', 0.0, 1.0)} "
                f"| {mean_ci_cell([a['mean_steps'] for a in alone], '.1f', 0.0, step_limit(alone))} |")
        out.append("")
        head = " | ".join(f"@{e}" for e in REPORT_EPOCHS)
        dets = ", ".join(f"@{e}" for e in DET_EPOCHS)
        out += [f"| arm | success {head} | steps {head} | det success {dets} | det, residual off: success {dets} "
                "| first >= 0.95 (per seed) | det first >= 0.95 |", "|---|" + "---|" * (2 * len(REPORT_EPOCHS) + 4)]
        for arm in ARMS:
            rs = [r for r in specs if r.entry.env == task and arm_of(r) == arm]
            if not rs:
                continue
            res = [eval_results(r) for r in rs]
            at = [[x[f"epoch_{e}"] for x in res if f"epoch_{e}" in x] for e in REPORT_EPOCHS]
            det = [[x[f"epoch_{e}_det"] for x in res if f"epoch_{e}_det" in x] for e in DET_EPOCHS]
            cells = [mean_ci_cell([x["success_rate"] for x in xs], ".3f", 0.0, 1.0) for xs in at]
            cells += [mean_ci_cell([x["mean_steps"] for x in xs], ".1f", 0.0, step_limit(xs)) for xs in at]
            cells.append(", ".join(mean_ci_cell([x["success_rate"] for x in xs], ".3f", 0.0, 1.0) for xs in det))
            off = [[x[k] for x in res if (k := f"epoch_{e}_det_{NOMINAL_TAG}") in x] for e in DET_EPOCHS]
            cells.append(", ".join(mean_ci_cell([x["success_rate"] for x in xs], ".3f", 0.0, 1.0) for xs in off)
                         if _nominal_and_residual(ARMS[arm][0]) else "(no nominal)")
            for d in (False, True):
                cells.append(", ".join(f"s{r.seed}: {_first_over(r, d)}" for r, x in zip(rs, res) if x) or "-")
            out.append(f"| {arm} | " + " | ".join(cells) + " |")
        out.append("")
        scans = [(s, json.loads(f.read_text())) for s in SEEDS
                 if (f := prior_dir(root, task, s, "dart") / MATCHED_FILE).is_file()]
        if scans:
            out += [f"`prior_dart_matched`'s starting noise, per prior (epoch-0 policy, {MATCHED_EPISODES} episodes "
                    "per row, largest log-std first, stopping at the first kept): "
                    + "; ".join(f"s{s}: mean action {x['rows'][0]['success_rate']:.3f}, "
                                + ", ".join(f"{row['log_std']:g} {row['success_rate']:.3f}" for row in x["rows"][1:])
                                + f" -> **{x['chosen']:g}**" for s, x in scans), ""]
    return "\n".join(out) + "\n"

