"""See what a policy does: MCAP recordings for Foxglove, offscreen videos, vector-field and
gain plots (``episodes``: the episode loop and a run's policy; ``mcap_writer``, ``video``,
``plots``: its consumers).

Importing this package imports neither torchrl nor mujoco (rendering must choose its GL backend
before mujoco is imported; ``msvf_rl.recording.video.configure_headless_gl``).
"""

from msvf_rl.recording.episodes import EpisodeTrace, RunInEnv, composer_env, load_run_in_env, record_episodes

__all__ = ["EpisodeTrace", "RunInEnv", "composer_env", "load_run_in_env", "record_episodes"]
