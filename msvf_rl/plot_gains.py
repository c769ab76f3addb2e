"""Learned gains of a vic=true policy over one episode (thesis fig. 5.8).

``python -m msvf_rl.plot_gains run=<run_dir> [epoch=N|last] [seed=0] [out=<file>.png]``;
see ``msvf_rl.record`` for the options.
"""

from msvf_rl.recording.cli import entry_point
from msvf_rl.recording.commands import plot_gains_run

if __name__ == "__main__":
    entry_point("msvf_rl.plot_gains", plot_gains_run)
