"""Vector fields of a Box2D policy with evaluation trajectories (thesis fig. 4.3).

``python -m msvf_rl.plot_fields run=<run_dir> [epoch=N|last] [episodes=3] [seed=0] [out=<file>.png]``;
see ``msvf_rl.record`` for the options.
"""

from msvf_rl.recording.cli import entry_point
from msvf_rl.recording.commands import plot_fields_run

if __name__ == "__main__":
    entry_point("msvf_rl.plot_fields", plot_fields_run)
