"""SAC's and PPO's training seconds per 1,000 env steps, measured side by side in one run, and
the wall clock each needs to reach success 0.95 at those costs (issue #25).

    OMP_NUM_THREADS=1 python benchmarks/offpolicy_cost.py --tasks franka_box --methods msvf_residual linear_residual

docs/results/offpolicy.md compares SAC's training time (measured while four other training
processes shared the two cores) with the PPO grid runs' (trained earlier, on a quieter
machine): the two figures did not see the same load. Here, for each task and method, PPO (the
grid's settings: 100 envs x 100 steps an epoch, ``--ppo-epochs`` epochs, the first left out as
start-up) and SAC (the study's: conf/algo/sac.yaml with ``policy.nominal_limit=true``; its
warm-up epochs, which make no update, left out, then ``--sac-epochs`` epochs of 1,000 env steps
with their updates) alternate ``--repeats`` times, so a change of load falls on both. Training
time is metrics.csv's ``wall_s`` (no evaluation: ``eval_episodes=0``).

The projection multiplies the env steps to the first 1,000-episode success >= 0.95 of the
archived runs (docs/results/offpolicy for SAC, docs/results/runs for PPO; the mean over the seeds
that reached it) by the cost measured here: minutes each algorithm needs on this machine, under
this run's load, and their ratio (the issue's target: SAC <= PPO).
"""

from __future__ import annotations

import argparse
import csv
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PPO_FRAMES_PER_EPOCH = 10_000  # the grid's 100 envs x 100 steps
SAC_FRAMES_PER_EPOCH = 1_000   # conf/algo/sac.yaml: 50 envs x 20 steps


def _rows(run_dir: Path) -> list[dict]:
    with open(run_dir / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def seconds_per_1k(run_dir: Path, skip_epochs: int) -> tuple[float, float]:
    """(training seconds per 1,000 env steps over the epochs after ``skip_epochs``, the update's
    share of them) from metrics.csv: cumulative ``wall_s`` and ``frames``; SAC's rows carry
    ``collect_s`` and ``update_s`` per epoch, PPO's ``collect_s`` (its update is the rest)."""
    rows = _rows(run_dir)
    if len(rows) <= skip_epochs:
        raise SystemExit(f"{run_dir}: {len(rows)} epochs in metrics.csv, need more than {skip_epochs}")
    before, kept = (rows[skip_epochs - 1] if skip_epochs else None), rows[skip_epochs:]
    wall = float(kept[-1]["wall_s"]) - (float(before["wall_s"]) if before else 0.0)
    frames = float(kept[-1]["frames"]) - (float(before["frames"]) if before else 0.0)
    collect = sum(float(r["collect_s"]) for r in kept)
    update = sum(float(r["update_s"]) for r in kept) if "update_s" in kept[0] else wall - collect
    return wall / frames * 1000.0, update / max(wall, 1e-9)


def train(run_dir: Path, overrides: list[str]) -> None:
    cmd = [sys.executable, "-m", "msvf_rl.train", *overrides, "eval_episodes=0", "progress=false",
           "tensorboard=false", "threads=1", f"hydra.run.dir={run_dir}"]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"training failed ({' '.join(cmd)}):\n{proc.stderr[-3000:]}")


def archived_first95(task: str, method: str) -> dict[str, tuple[float, int, int]]:
    """algo -> (mean env steps to the first 1,000-episode success >= 0.95 over the seeds that
    reached it, seeds that reached it, seeds archived)."""
    from msvf_rl.experiments.grid import archived
    from msvf_rl.experiments.offpolicy import _ppo_dirs, offpolicy_runs, run_figures

    archive = REPO / "docs" / "results" / "offpolicy"
    sac = [r.dir for r in archived(offpolicy_runs(archive), archive) if r.entry.env == task and r.method == method
           and (r.dir / "metrics.csv").is_file()]
    out = {}
    for algo, dirs, per_epoch in (("ppo", _ppo_dirs(task, method), PPO_FRAMES_PER_EPOCH),
                                  ("sac", sac, SAC_FRAMES_PER_EPOCH)):
        reached = [f["first95_frames"] for f in (run_figures(d, per_epoch, ()) for d in dirs)
                   if f["first95_frames"] is not None]
        out[algo] = (statistics.fmean(reached) if reached else float("nan"), len(reached), len(dirs))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=["franka_box"], choices=["box2d", "box3d", "franka_box"])
    p.add_argument("--methods", nargs="+", default=["msvf_residual", "linear_residual"],
                   choices=["linear_residual", "msvf_residual"])
    p.add_argument("--ppo-epochs", type=int, default=3, help="PPO epochs per measurement (>= 2; the first is start-up)")
    p.add_argument("--sac-epochs", type=int, default=10, help="SAC epochs with updates per measurement (>= 1)")
    p.add_argument("--repeats", type=int, default=2, help="PPO/SAC pairs per task and method (alternating)")
    args = p.parse_args(argv)
    if args.ppo_epochs < 2 or args.sac_epochs < 1 or args.repeats < 1:
        p.error("need --ppo-epochs >= 2, --sac-epochs >= 1 and --repeats >= 1")
    from omegaconf import OmegaConf

    warmup = int(OmegaConf.load(REPO / "conf" / "algo" / "sac.yaml").sac.warmup_frames) // SAC_FRAMES_PER_EPOCH
    lines = ["| task | method | algo | s / 1k env steps (each repeat) | mean | update share | "
             "env steps to 0.95 (archived; seeds reached/archived) | minutes to 0.95 at this cost |",
             "|---|---|---|---|---|---|---|---|"]
    ratios = []
    with tempfile.TemporaryDirectory(prefix="offpolicy_cost_") as tmp:
        for task in args.tasks:
            for method in args.methods:
                cost: dict[str, list[tuple[float, float]]] = {"ppo": [], "sac": []}
                for k in range(args.repeats):
                    for algo in ("ppo", "sac"):  # alternating: a load change falls on both
                        run = Path(tmp) / f"{task}_{method}_{algo}_{k}"
                        if algo == "ppo":
                            train(run, [f"env={task}", f"policy={method}", f"epochs={args.ppo_epochs}"])
                            cost["ppo"].append(seconds_per_1k(run, 1))
                        else:
                            train(run, [f"env={task}", f"policy={method}", "algo=sac", "policy.nominal_limit=true",
                                        f"epochs={warmup + args.sac_epochs}"])
                            cost["sac"].append(seconds_per_1k(run, warmup))
                        print(f"{task} {method} {algo} #{k}: {cost[algo][-1][0]:.2f} s / 1k env steps", flush=True)
                first = archived_first95(task, method)
                minutes, means = {}, {}
                for algo in ("ppo", "sac"):
                    means[algo] = mean = statistics.fmean(c for c, _ in cost[algo])
                    share = statistics.fmean(s for _, s in cost[algo])
                    steps, hit, n = first[algo]
                    minutes[algo] = steps / 1000.0 * mean / 60.0
                    lines.append(f"| {task} | {method} | {algo} | {', '.join(f'{c:.2f}' for c, _ in cost[algo])} | "
                                 f"{mean:.2f} | {share:.0%} | {steps:,.0f} ({hit}/{n}) | {minutes[algo]:.1f} |")
                ratios.append(f"{task} {method}: SAC / PPO minutes to 0.95 = {minutes['sac'] / minutes['ppo']:.2f} "
                              f"(cost per env step {means['sac'] / means['ppo']:.1f}x, "
                              f"env steps {first['sac'][0] / first['ppo'][0]:.3f}x)")
    print("\n".join(lines))
    print("\n".join(ratios))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
