"""Seconds per epoch of the default ``python -m msvf_rl.train``, quiet and beside CPU burners.

    python benchmarks/default_epoch_time.py --epochs 5 --burners 2

Runs the default configuration (Box2D, MSVF + residual, 100 envs x 100 steps per epoch, the
default ``threads``) for ``--epochs`` epochs in a temporary directory, first on a quiet machine,
then with ``--burners`` CPU-bound processes (``while True: pass``) running alongside, and prints
both figures and their ratio. Per-epoch time is the training time of metrics.csv's ``wall_s``
(collection + update; the snapshot evaluation is switched off, ``eval_episodes=0``, as it is
not part of an epoch). The first epoch (start-up of the collector) is reported apart from the
mean of the others. The environment is passed on as it is: leave ``OMP_NUM_THREADS`` unset to
measure what a new user gets. ``--extra`` adds training overrides (e.g. ``--extra threads=0``
to compare with torch's default thread count).
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def epoch_times(run_dir: Path) -> list[float]:
    """Training seconds of each epoch, from the cumulative wall_s column."""
    with open(run_dir / "metrics.csv", newline="") as f:
        wall = [float(r["wall_s"]) for r in csv.DictReader(f)]
    return [b - a for a, b in zip([0.0, *wall], wall)]


def run_default(run_dir: Path, epochs: int, extra: list[str]) -> list[float]:
    cmd = [sys.executable, "-m", "msvf_rl.train", f"epochs={epochs}", "eval_episodes=0", "progress=false",
           "tensorboard=false", f"hydra.run.dir={run_dir}", *extra]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"training failed ({' '.join(cmd)}):\n{proc.stderr[-3000:]}")
    return epoch_times(run_dir)


def summary(times: list[float]) -> tuple[float, float]:
    """(first epoch, mean of the others; the first alone if there is only one)."""
    rest = times[1:] or times
    return times[0], sum(rest) / len(rest)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--epochs", type=int, default=5, help="epochs per measurement (>= 2; default 5)")
    p.add_argument("--burners", type=int, default=0, help="CPU-bound processes beside the second measurement")
    p.add_argument("--extra", nargs="*", default=[], help="extra training overrides, e.g. threads=0")
    args = p.parse_args(argv)
    if args.epochs < 2:
        p.error(f"--epochs {args.epochs}: need at least 2 (the first epoch is reported apart)")
    if args.burners < 0:
        p.error(f"--burners {args.burners}: must be >= 0")
    print(f"cores: {os.cpu_count()}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '(unset)')}, "
          f"overrides: {' '.join(args.extra) or '(none: the default run)'}; load before: "
          f"{os.getloadavg()[0]:.2f}", flush=True)
    results = {}
    with tempfile.TemporaryDirectory(prefix="msvf_epoch_time_") as tmp:
        results["quiet"] = summary(run_default(Path(tmp) / "quiet", args.epochs, args.extra))
        print(f"quiet: first epoch {results['quiet'][0]:.2f} s, then {results['quiet'][1]:.2f} s/epoch", flush=True)
        if args.burners:
            burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.burners)]
            try:
                time.sleep(1.0)  # let the burners reach full speed
                label = f"{args.burners} burners"
                results[label] = summary(run_default(Path(tmp) / "loaded", args.epochs, args.extra))
            finally:
                for b in burners:
                    b.kill()
                    b.wait()
            q, ld = results["quiet"][1], results[label][1]
            print(f"{label}: first epoch {results[label][0]:.2f} s, then {ld:.2f} s/epoch")
            print(f"\n| | quiet | {label} | ratio |\n|---|---|---|---|\n"
                  f"| s/epoch (epochs 2-{args.epochs}) | {q:.2f} | {ld:.2f} | {ld / q:.2f}x |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
