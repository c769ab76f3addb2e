"""How much exploration noise does a trained policy need? (beyond thesis 5.2.8)

    python benchmarks/noise_scale.py                                  # Franka box msvf_residual, every grid seed
    python benchmarks/noise_scale.py --runs <run_dir> ... --scales 0.1,0.3 --episodes 1000
    python benchmarks/noise_scale.py --scales 0,1 --dims translation=0,1,2 rotation=3,4,5 z=2

Thesis 5.2.8 evaluates only the two ends: the trained stochastic policy and its mean action.
This script fills in between: each run's snapshot is evaluated with its learned action std
multiplied by every factor of ``--scales`` (``python -m msvf_rl.evaluate ... noise_scale=S``,
result ``eval/epoch_N_noiseS.json``, computed once and then read back). Factor 0 is the mean
action (``deterministic=true``, ``epoch_N_det``) and 1 the trained policy (``epoch_N``); for
those two an existing result is used whatever its episode count (reproduce.py writes them with
1,000 episodes). ``--dims NAME=D,D`` also evaluates the trained noise kept only on those
action dimensions, the others taking the mean action (``noise_dims=[D,D] tag=noisedims_NAME``):
which dimensions' noise matters. The default runs are the reproduction grid's Franka box
msvf_residual seeds, whose mean action jams (docs/benchmarks.md, "Mean action vs sampled
actions"). Prints, per factor, each run's success / mean steps and the mean over runs with a
95% interval, then the command behind every result.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from msvf_rl.training.report import mean_ci95
from msvf_rl.training.run_files import result_path
from msvf_rl.experiments.sweep import ensure_evaluated

DEFAULT_RUNS = "outputs/reproduce/runs/franka_box_baseline/msvf_residual/seed_*"


def evaluate(run: Path, epoch: int, scale: float, episodes: int) -> dict:
    det = scale == 0.0
    noise = 1.0 if det else scale
    existing = result_path(run, epoch, det, noise_scale=noise)
    if scale in (0.0, 1.0) and existing.is_file():
        return json.loads(existing.read_text())
    return ensure_evaluated(run, epoch, episodes, deterministic=det, noise_scale=noise)


def print_table(first: str, runs: list[Path], rows: list[tuple[str, list[dict]]]) -> None:
    """One markdown row per condition: each run's success / mean steps (episodes), then the
    mean over runs with a 95% interval."""
    print(f"\n| {first} | " + " | ".join(r.name for r in runs) + " | success (mean ± 95% CI) | steps |")
    print("|---" * (len(runs) + 3) + "|")
    for label, cells in rows:
        succ, steps = mean_ci95([c["success_rate"] for c in cells]), mean_ci95([c["mean_steps"] for c in cells])
        per_run = " | ".join(f"{c['success_rate']:.3f} / {c['mean_steps']:.1f} ({c['episodes']})" for c in cells)
        print(f"| {label} | {per_run} | {succ[0]:.3f} ± {succ[1]:.3f} | {steps[0]:.1f} ± {steps[1]:.1f} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", nargs="+", type=Path, help=f"run dirs (default {DEFAULT_RUNS})")
    ap.add_argument("--scales", default="0,0.1,0.3,0.5,1", help="std factors, comma-separated (0 = mean action)")
    ap.add_argument("--episodes", type=int, default=200, help="episodes per new result (default 200)")
    ap.add_argument("--epoch", type=int, default=300)
    ap.add_argument("--dims", nargs="*", default=[], metavar="NAME=D,D",
                    help="groups of action dims that alone keep the trained noise")
    args = ap.parse_args(argv)
    if args.runs:
        absent = [str(r) for r in args.runs if not r.is_dir()]
        if absent:
            sys.exit(f"noise_scale.py: --runs {' '.join(absent)}: not a directory")
        runs = args.runs
    else:
        runs = sorted(r for r in Path(".").glob(DEFAULT_RUNS) if re.fullmatch(r"seed_\d+", r.name) and r.is_dir())
        if not runs:
            sys.exit(f"noise_scale.py: no run directories match {DEFAULT_RUNS} (run benchmarks/reproduce.py first)")
    try:
        scales = [float(s) for s in args.scales.split(",")]
    except ValueError:
        sys.exit(f"noise_scale.py: --scales {args.scales!r} is not a comma-separated list of numbers")
    if any(not s >= 0 for s in scales):
        sys.exit(f"noise_scale.py: --scales {args.scales!r}: every factor must be >= 0")
    groups = {}
    for g in args.dims:
        name, _, dims = g.partition("=")
        if not re.fullmatch(r"\w+", name) or not re.fullmatch(r"\d+(,\d+)*", dims):
            sys.exit(f"noise_scale.py: --dims {g!r} is not NAME=D,D (for example z=2 or translation=0,1,2)")
        groups[name] = dims
    missing = [r for r in runs if not (r / "policy" / f"epoch_{args.epoch}.pt").is_file()]
    if missing:
        sys.exit(f"noise_scale.py: no snapshot policy/epoch_{args.epoch}.pt in {', '.join(map(str, missing))}")

    results = {(r, s): evaluate(r, args.epoch, s, args.episodes) for s in scales for r in runs}
    print(f"Snapshot epoch {args.epoch}; success / mean steps (failures count {results[runs[0], scales[0]]['max_steps']})")
    print_table("std factor", runs, [(f"{s:g}" + (" (mean action)" if s == 0 else " (trained)" if s == 1 else ""),
                                      [results[r, s] for r in runs]) for s in scales])
    dim_results = {(r, name): ensure_evaluated(r, args.epoch, args.episodes, extra=[f"noise_dims=[{dims}]"],
                                               tag=f"noisedims_{name}")
                   for name, dims in groups.items() for r in runs}
    if groups:
        print_table("trained noise only on", runs,
                    [(f"{name} (dims {dims})", [dim_results[r, name] for r in runs]) for name, dims in groups.items()])
    print("\nCommands:")
    for res in [*results.values(), *dim_results.values()]:
        print("  " + res["command"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
