"""Learning benchmark: msvf_residual on Box2D with variable impedance (vic=true) against
fixed impedance (vic=false), equal budget, several seeds (thesis 5.2.4).

    python benchmarks/learning_vic_box2d.py                  # 3 seeds x 300 epochs per arm (thesis protocol)
    python benchmarks/learning_vic_box2d.py --seeds 0 1 --epochs 100
    python benchmarks/learning_vic_box2d.py --epochs 2 --episodes 10 --seeds 0 \\
        --root /tmp/vic_smoke --variant num_envs=4 eval_episodes=0       # smoke test

Both arms use ``benchmarks/learning_box2d.py``'s ``run_variant`` (same settings, seeds,
epochs and evaluation: 1,000 stochastic episodes per snapshot, failures counted as the
300-step limit). With the default ``--root`` the runs live next to learning_box2d.py's, so the
vic=false arm *is* that benchmark's run (``msvf_residual/seed_<s>``) and a finished one is
reused, not retrained; do not run both scripts at the same time on the same seeds. The
vic=true arm runs first. Thesis (epoch 300): vic=true 22.67 steps, vic=false 51.82 steps, both
at success 1.00.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from learning_box2d import parser, run_variant  # noqa: E402

from msvf_rl.training.report import mean_ci95  # noqa: E402

THESIS = {"vic=true": (1.00, 22.67), "vic=false": (1.00, 51.82)}


def main() -> None:
    p = parser(__doc__)
    args = p.parse_args()
    if any(v.split("=", 1)[0] == "vic" for v in args.variant):
        p.error("--variant must not set vic: the benchmark runs both vic=true and vic=false")

    # vic=false adds no override, so its runs are learning_box2d.py's own (same directory name).
    arms = {"vic=true": [*args.variant, "vic=true"], "vic=false": list(args.variant)}
    rows = {arm: run_variant(ov, args.seeds, args.epochs, args.episodes, args.policy, root=args.root)
            for arm, ov in arms.items()}

    last = args.epochs
    print(f"\n{args.policy} on Box2D, epoch {last}: mean ± 95% CI over {len(args.seeds)} seeds "
          f"({args.episodes} episodes each); thesis at epoch 300")
    print("| arm | success rate | mean steps | thesis success | thesis steps |\n|---|---|---|---|---|")
    for arm, r in rows.items():
        s = mean_ci95([r[k][2][last]["success_rate"] for k in args.seeds])
        m = mean_ci95([r[k][2][last]["mean_steps"] for k in args.seeds])
        ts, tm = THESIS[arm]
        print(f"| {arm} | {s[0]:.3f} ± {s[1]:.3f} | {m[0]:.2f} ± {m[1]:.2f} | {ts:.2f} | {tm:.2f} |")


if __name__ == "__main__":
    main()
