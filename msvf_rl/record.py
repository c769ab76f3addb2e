"""See what a trained policy does: MCAP recordings for Foxglove, videos, field and gain plots.

``python -m msvf_rl.record run=<run_dir> [episodes=3] [epoch=N|last] [deterministic=true] [seed=0]
[out=<path>] [video=true]`` runs ``episodes`` episodes one after the other and writes
``<run_dir>/recordings/epoch_<N>.mcap`` plus a video next to it (``epoch_<N>.mp4``).
``out=<file>.mcap`` names the MCAP (the video goes next to it as .mp4); ``out=<file>.gif`` or
``out=<file>.mp4`` names the video (the MCAP goes next to it as .mcap); an existing file at
either path is replaced only with ``overwrite=true``. Topics and schemas:
``msvf_rl/recording/mcap_writer.py``. Ctrl-C stops after the current step and still leaves a
complete, readable MCAP file (exit status 130).

Same options, other outputs (``video`` is ignored):

- ``python -m msvf_rl.plot_fields run=<box2d run>``: linear nominal, learned MSVF nominal and
  nominal + residual over the workspace at theta = 0 with ``episodes`` evaluation
  trajectories (thesis fig. 4.3) -> ``<run_dir>/plots/vector_field_epoch_<N>.png``;
- ``python -m msvf_rl.plot_gains run=<vic=true run>``: the gain actions (tanh of the gain part
  of the action mean) over one episode (thesis fig. 5.8) -> ``<run_dir>/plots/gains_epoch_<N>.png``.

Rendering is offscreen: ``MUJOCO_GL`` is set to egl (else osmesa) unless already set, see
``msvf_rl/recording/video.py``.
"""

from __future__ import annotations

from msvf_rl.recording.cli import entry_point
from msvf_rl.recording.commands import output_paths, record_run

__all__ = ["output_paths", "record_run"]
PROG = "msvf_rl.record"

if __name__ == "__main__":
    entry_point(PROG, record_run)
