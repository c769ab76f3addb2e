"""The linear nominal policy alone (no learning): success rate and steps to insert.

Action = -x_hat in the world frame (the stable field x_hat_dot = -x_hat; with the identity
goal the SO(3) part maps to the world command -rotvec), clipped by the env. Each of the
``--num-envs`` envs runs its share of the episodes back to back (``run_episodes``, the
evaluation protocol of trained policies). Failures count as the step limit.

    OMP_NUM_THREADS=1 python benchmarks/nominal_baseline.py [--episodes 1000] [--tasks box2d box3d]
        [--full-osc]   # Franka tasks with the full OSC (env.full_osc=true)
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from msvf_rl.envs import make_env
from msvf_rl.training.evaluation import run_episodes


def linear_nominal(td):
    td["action"] = -td["x_hat"]
    return td


def run(task: str, episodes: int, num_envs: int, seed: int, **kw) -> dict:
    env = make_env(task, num_envs, seed, **kw)
    t0 = time.perf_counter()
    stats = run_episodes(env, linear_nominal, episodes, deterministic=True, max_steps=env.max_steps)
    dt = time.perf_counter() - t0
    st = np.array(stats.steps, dtype=float)
    instabilities = env.instability_count
    env.close()
    return dict(task=task, episodes=stats.episodes, success_rate=stats.success_rate, mean_steps=stats.mean_steps,
                mean_steps_successful=stats.mean_steps_success or float("nan"),
                ci95_steps=1.96 * st.std(ddof=1) / np.sqrt(len(st)), instabilities=instabilities, seconds=dt)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--num-envs", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tasks", nargs="+", default=["box2d", "box3d"])
    p.add_argument("--clearance", type=float, default=0.005)
    p.add_argument("--full-osc", action="store_true", help="Franka tasks: the full OSC (env.full_osc=true)")
    a = p.parse_args()
    torch.set_num_threads(1)
    for task in a.tasks:
        kw = dict(full_osc=True) if a.full_osc and task.startswith("franka") else {}
        r = run(task, a.episodes, a.num_envs, a.seed, clearance=a.clearance, **kw)
        print(f"{r['task']}{' (full OSC)' if kw else ''}: linear nominal over {r['episodes']} episodes "
              f"(clearance {a.clearance}): success rate {r['success_rate']:.3f}, "
              f"mean steps {r['mean_steps']:.1f} +- {r['ci95_steps']:.1f} (95% CI; failures "
              f"count as the step limit), mean steps of successes "
              f"{r['mean_steps_successful']:.1f}, instabilities {r['instabilities']}, "
              f"{r['seconds']:.0f} s", flush=True)


if __name__ == "__main__":
    main()
