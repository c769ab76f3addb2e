"""How much starting exploration noise does a policy that already inserts tolerate? (issue #24)

    python benchmarks/prior_noise.py env=box3d policy=msvf_residual policy.nominal_limit=true \
        policy.nominal_init=<nominal.pt> [--log-stds -0.5,-1,-1.5,-2,-2.5,-3] [--episodes 200]
    python benchmarks/prior_noise.py env=box3d policy=mlp policy.bc_init=<demos dir>

Builds the epoch-0 actor exactly as ``python -m msvf_rl.train <overrides>`` would (the fitted
nominal or the behaviour-cloned MLP, a zero residual) and runs it in the task with its mean
action and then with every starting ``policy.log_std_init`` of ``--log-stds`` (sampled actions,
as PPO collects them), ``--episodes`` each from the training start region (eval seed 12345;
msvf_rl.training.pretrain.starting_noise_scan). A prior that inserts with its mean action is
worth little to PPO if the starting noise drowns it: log-std -0.5 is sigma 0.61, three times
Box2D's 0.2 velocity limit. Prints one row per log-std and the largest log-std whose sampled
success is within ``--keep`` (default 0.9) of the mean action's (the priors study,
msvf_rl.experiments.priors, chooses its starting noises so; its ``prior_dart_matched`` arm runs
this scan per prior with ``--keep 0.95``).

Env overrides go with the others (``'+env.start_region.x=[-0.99,-0.8]'``: the prior from behind
the Box2D slot), and ``--log-stds ''`` runs the mean action only.
"""

from __future__ import annotations

import argparse
import sys
import time


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("overrides", nargs="+", help="python -m msvf_rl.train overrides (env=, policy=, ...)")
    ap.add_argument("--log-stds", default="-0.5,-1,-1.5,-2,-2.5,-3",
                    help="comma-separated starting log-stds ('' : the mean action only)")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--num-envs", type=int, default=50)
    ap.add_argument("--keep", type=float, default=0.9, help="fraction of the mean action's success to keep")
    args = ap.parse_args(argv)
    try:
        log_stds = [float(s) for s in args.log_stds.split(",") if s.strip()]
    except ValueError:
        ap.error(f"--log-stds {args.log_stds!r} is not a comma-separated list of numbers")
    import torch

    from msvf_rl.training.pretrain import noise_row_text, starting_noise_scan

    torch.set_num_threads(1)
    t0 = time.time()

    def report(row):
        nonlocal t0
        print(f"{noise_row_text(row)} ({row[1].episodes} episodes, {time.time() - t0:.0f} s)", flush=True)
        t0 = time.time()

    rows, chosen = starting_noise_scan(args.overrides, log_stds, episodes=args.episodes, num_envs=args.num_envs,
                                       keep=args.keep, report=report)
    if log_stds:
        print(f"\nmean action {rows[0][1].success_rate:.3f}; largest log-std keeping >= {args.keep:g} of it: "
              + (f"{chosen:g}" if chosen is not None else "none of those tried"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
