"""Reproduce the thesis' comparison (tables 5.1 and 5.2) and test robustness beyond it.

The grid runner lives in msvf_rl.experiments (``python benchmarks/reproduce.py --help``, or
``python -m msvf_rl.experiments grid --help``, describes its options).
"""

from msvf_rl.experiments.cli import grid_main

if __name__ == "__main__":
    raise SystemExit(grid_main())
