"""``python -m msvf_rl.experiments grid|ablation|offpolicy|priors [options]``: the reproduction
grid (``benchmarks/reproduce.py``), the prior ablation (``benchmarks/prior_ablation.py``), SAC
beside PPO (``benchmarks/offpolicy.py``) or residual RL from priors fitted to demonstrations
(``benchmarks/priors_from_demos.py``)."""

from __future__ import annotations

import sys

from msvf_rl.experiments.cli import ablation_main, grid_main, offpolicy_main, priors_main
from msvf_rl.training.cli import default_sigpipe

COMMANDS = {"grid": grid_main, "ablation": ablation_main, "offpolicy": offpolicy_main, "priors": priors_main}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    usage = f"usage: python -m msvf_rl.experiments {{{','.join(COMMANDS)}}} [options]"
    if argv[:1] in (["-h"], ["--help"]):
        print(f"{usage}\n\n{__doc__.strip()}\n\n`python -m msvf_rl.experiments <command> --help` lists its options.")
        return 0
    if not argv or argv[0] not in COMMANDS:
        got = repr(argv[0]) if argv else "nothing"
        print(f"{usage}; got {got} (--help after a command lists its options)", file=sys.stderr)
        return 2
    return COMMANDS[argv[0]](argv[1:], prog=f"python -m msvf_rl.experiments {argv[0]}")


if __name__ == "__main__":
    default_sigpipe()
    raise SystemExit(main())
