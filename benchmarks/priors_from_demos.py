"""Residual RL from priors fitted to demonstrations (issue #24), beside PPO from scratch and
the behaviour-cloned MLP.

The study lives in msvf_rl.experiments.priors (``python benchmarks/priors_from_demos.py
--help``, or ``python -m msvf_rl.experiments priors --help``, describes its options).
"""

from msvf_rl.experiments.cli import priors_main

if __name__ == "__main__":
    raise SystemExit(priors_main())
