# Import msvf_rl before anything imports mujoco: it picks the headless GL backend (MUJOCO_GL).
import msvf_rl  # noqa: F401
