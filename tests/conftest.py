# Import msvf_rl before anything imports mujoco: it picks the headless GL backend (MUJOCO_GL).
import os
import random

import msvf_rl  # noqa: F401
import numpy as np
import pytest
import torch

if os.environ.get("PYTEST_XDIST_WORKER"):
    # One xdist worker per core (README: `-n 2`): each worker, and every subprocess a test starts,
    # computes on one thread; torch's default (a thread per core in every worker) oversubscribes.
    os.environ["OMP_NUM_THREADS"] = "1"
    torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed_every_test():
    """Every test starts from the same seeds, whatever ran before it on its xdist worker: a test
    that draws inputs without seeding sees the same draw in every run, so a rare draw cannot turn
    CI red at random (one did: 500 uniform points with none inside the limits)."""
    random.seed(0)
    np.random.seed(0)
    torch.manual_seed(0)
