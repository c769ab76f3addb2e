# Import msvf_rl before anything imports mujoco: it picks the headless GL backend (MUJOCO_GL).
import os

import msvf_rl  # noqa: F401

if os.environ.get("PYTEST_XDIST_WORKER"):
    # One xdist worker per core (README: `-n 2`): each worker, and every subprocess a test starts,
    # computes on one thread; torch's default (a thread per core in every worker) oversubscribes.
    import torch

    os.environ["OMP_NUM_THREADS"] = "1"
    torch.set_num_threads(1)
