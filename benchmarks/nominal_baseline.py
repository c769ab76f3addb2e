"""The linear nominal policy alone (no learning): success rate and steps to insert.

Action = -x_hat in the world frame (the stable field x_hat_dot = -x_hat; with the identity
goal the SO(3) part maps to the world command -rotvec), clipped by the env. Each of the
``--num-envs`` envs runs exactly ``episodes / num-envs`` episodes (counting the first
episodes to finish instead would bias the sample towards short episodes). Failures count
as the step limit.

    OMP_NUM_THREADS=1 python benchmarks/nominal_baseline.py [--episodes 1000] [--tasks box2d box3d]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from msvf_rl.envs import make_env


def run(task: str, episodes: int, num_envs: int, seed: int, **kw) -> dict:
    env = make_env(task, num_envs, seed, **kw)
    per_env = episodes // num_envs
    done_eps = np.zeros(num_envs, dtype=int)
    successes, steps = [], []
    count = np.zeros(num_envs, dtype=int)
    td = env.reset()
    t0 = time.perf_counter()
    n_steps = 0
    while (done_eps < per_env).any():
        td["action"] = -td["x_hat"]
        td, td_next = env.step_and_maybe_reset(td)
        n_steps += num_envs
        nxt = td["next"]
        count += 1
        done = nxt["done"].squeeze(-1).numpy()
        for i in np.flatnonzero(done):
            if done_eps[i] < per_env:
                ok = bool(nxt["success"][i])
                successes.append(ok)
                steps.append(count[i] if ok else env.max_steps)
                done_eps[i] += 1
            count[i] = 0
        td = td_next
    dt = time.perf_counter() - t0
    s = np.array(successes)
    st = np.array(steps, dtype=float)
    env.close()
    return dict(task=task, episodes=len(s), success_rate=s.mean(), mean_steps=st.mean(),
                mean_steps_successful=st[s].mean() if s.any() else float("nan"),
                ci95_steps=1.96 * st.std(ddof=1) / np.sqrt(len(st)),
                instabilities=env.instability_count, seconds=dt, env_steps_per_s=n_steps / dt)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--num-envs", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tasks", nargs="+", default=["box2d", "box3d"])
    p.add_argument("--clearance", type=float, default=0.005)
    a = p.parse_args()
    torch.set_num_threads(1)
    for task in a.tasks:
        r = run(task, a.episodes, a.num_envs, a.seed, clearance=a.clearance)
        print(f"{r['task']}: linear nominal over {r['episodes']} episodes "
              f"(clearance {a.clearance}): success rate {r['success_rate']:.3f}, "
              f"mean steps {r['mean_steps']:.1f} +- {r['ci95_steps']:.1f} (95% CI; failures "
              f"count as the step limit), mean steps of successes "
              f"{r['mean_steps_successful']:.1f}, instabilities {r['instabilities']}, "
              f"{r['seconds']:.0f} s ({r['env_steps_per_s']:.0f} env steps/s)", flush=True)


if __name__ == "__main__":
    main()
