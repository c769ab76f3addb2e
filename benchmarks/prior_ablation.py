"""What makes the stable prior help: the residual-authority / MSVF-gain ablation (issue #23).

The ablation lives in msvf_rl.experiments.ablation (``python benchmarks/prior_ablation.py
--help``, or ``python -m msvf_rl.experiments ablation --help``, describes its options).
"""

from msvf_rl.experiments.cli import ablation_main

if __name__ == "__main__":
    raise SystemExit(ablation_main())
