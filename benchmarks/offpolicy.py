"""Off-policy vs PPO (issue #25): SAC with the same actor beside the archived PPO grid runs.

The experiment lives in msvf_rl.experiments.offpolicy (``python benchmarks/offpolicy.py
--help``, or ``python -m msvf_rl.experiments offpolicy --help``, describes its options).
"""

from msvf_rl.experiments.cli import offpolicy_main

if __name__ == "__main__":
    raise SystemExit(offpolicy_main())
