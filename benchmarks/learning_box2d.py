"""Learning benchmark: msvf_residual on Box2D with the thesis settings, several seeds.

    python benchmarks/learning_box2d.py                    # 3 seeds x 300 epochs (thesis protocol)
    python benchmarks/learning_box2d.py --seeds 0 1 --epochs 100 --variant vic=true

Runs live in outputs/benchmarks/learning_box2d/<policy>[_<variant, '=' -> '-'>]/seed_<s> (e.g.
msvf_residual_vic-true/seed_0); a second invocation skips
finished runs and resumes interrupted ones. Prints success rate and mean steps (1,000
stochastic episodes per snapshot, failures counted as the 300-step limit) at epochs 50, 100,
200, 300 and the training wall time per run. Targets: success >= 0.95 at epoch 300 for every
seed (thesis: 1.00 +- 0.00, 51.82 steps), <= 30 min per 300-epoch run on a 2-core machine.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from msvf_rl.training.report import mean_ci95
from msvf_rl.experiments.sweep import ensure_evaluated, ensure_trained, wall_minutes

ROOT = Path("outputs/benchmarks/learning_box2d")


def run_variant(variant: list[str], seeds: list[int], epochs: int, episodes: int, policy: str,
                root: Path = ROOT) -> dict:
    """Train/evaluate ``policy`` + ``variant`` overrides on Box2D for each seed under
    ``root/<policy>_<variant>/seed_<s>``; returns {seed: (status, wall minutes, {epoch: result})}."""
    name = "_".join([policy, *variant]).replace("=", "-") or policy
    checkpoints = [e for e in (50, 100, 200, 300) if e <= epochs] or [epochs]
    if epochs not in checkpoints:
        checkpoints.append(epochs)
    rows = {}
    for seed in seeds:
        run_dir = Path(root) / name / f"seed_{seed}"
        status = ensure_trained(run_dir, ["env=box2d", f"policy={policy}", f"seed={seed}", "threads=1",
                                          "eval_every=50", *variant], epochs)
        res = {e: ensure_evaluated(run_dir, e, episodes) for e in checkpoints}
        rows[seed] = (status, wall_minutes(run_dir), res)
        line = "  ".join(f"@{e}: {r['success_rate']:.3f} / {r['mean_steps']:.1f}" for e, r in res.items())
        print(f"[{name}] seed {seed} ({status}, {rows[seed][1]:.1f} min): success / mean steps  {line}", flush=True)
    print(f"\n{name}: mean ± 95% CI over {len(seeds)} seeds ({episodes} episodes each)")
    print("| epoch | success rate | mean steps |\n|---|---|---|")
    for e in checkpoints:
        s = mean_ci95([rows[k][2][e]["success_rate"] for k in seeds])
        m = mean_ci95([rows[k][2][e]["mean_steps"] for k in seeds])
        print(f"| {e} | {s[0]:.3f} ± {s[1]:.3f} | {m[0]:.2f} ± {m[1]:.2f} |")
    walls = [rows[k][1] for k in seeds]
    print(f"wall time per run (min): {', '.join(f'{w:.1f}' for w in walls)}")
    return rows


def parser(doc: str) -> argparse.ArgumentParser:
    """The options of the Box2D learning benchmarks (this one and learning_vic_box2d.py)."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--epochs", type=int, default=300)
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--policy", default="msvf_residual")
    p.add_argument("--root", type=Path, default=ROOT, help=f"run directory root (default {ROOT})")
    p.add_argument("--variant", nargs="*", default=[], help="extra python -m msvf_rl.train overrides, e.g. vic=true")
    return p


def main() -> None:
    args = parser(__doc__).parse_args()
    run_variant(args.variant, args.seeds, args.epochs, args.episodes, args.policy, root=args.root)


if __name__ == "__main__":
    main()
