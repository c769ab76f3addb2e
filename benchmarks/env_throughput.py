"""Env steps per second: InsertionEnv (1 process, ParallelEnv x 2) vs a plain MuJoCo loop.

All runs drive the linear nominal (action = -x_hat), so most boxes end up pressed on the rim
(the contact path of every substep runs). The plain loop steps the same compiled model with
the same controller (``task_space_force`` every substep, norm clipping per control step,
contact wrench via ``mj_rnePostConstraint`` when there are contacts) in a bare Python loop
over ``mujoco.MjData``s: the floor for any Python-side implementation. Target (issue #4):
>= 3,000 Box2D env steps/s with N = 100 and a ratio >= 0.5 to the plain loop; the Franka tasks
(issue #6) >= 800 env steps/s per process, beside their own plain loop. Timings on a
shared machine are noisy: run it a few times.

    OMP_NUM_THREADS=1 python benchmarks/env_throughput.py [--seconds 5] [--num-envs 100]
"""

from __future__ import annotations

import argparse
import functools
import time

import msvf_rl  # noqa: F401  (first: it picks the headless GL backend before mujoco loads)
import mujoco
import numpy as np
import torch
from tensordict.nn import TensorDictModule

from msvf_rl.control import clip_by_norm, task_space_force
from msvf_rl.envs import make_composer_env, make_env


def _nominal_policy():
    return TensorDictModule(lambda x: -x, in_keys=["x_hat"], out_keys=["action"])


def torchrl_rate(task: str, num_envs: int, seconds: float) -> float:
    env = make_env(task, num_envs, 0)
    policy = _nominal_policy()
    td = env.reset()
    for _ in range(5):  # warm-up
        td = env.step_and_maybe_reset(policy(td))[1]
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        td = env.step_and_maybe_reset(policy(td))[1]
        n += 1
    rate = n * num_envs / (time.perf_counter() - t0)
    env.close()
    return rate


def parallel_rate(task: str, num_envs: int, workers: int, seconds: float) -> float:
    from torchrl.envs import ParallelEnv

    penv = ParallelEnv(workers, functools.partial(make_env, task, num_envs // workers, 0),
                       mp_start_method="spawn")
    try:
        penv.set_seed(0)
        policy = _nominal_policy()
        td = penv.reset()
        for _ in range(5):
            td = penv.step_and_maybe_reset(policy(td))[1]
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            td = penv.step_and_maybe_reset(policy(td))[1]
            n += 1
        return n * (num_envs // workers) * workers / (time.perf_counter() - t0)
    finally:
        penv.close()


def plain_mujoco_rate(task: str, num_envs: int, seconds: float) -> float:
    """The same model and controller in a bare loop (2D only: qpos is the pose)."""
    cenv = make_composer_env(task, seed=0)
    cenv.reset()
    t = cenv.task
    m = cenv.physics.model.ptr
    n_sub = t.physics_steps_per_control_step
    Lam = np.diag(t.controller.Lambda.diagonal())
    kp = t.controller.kp_nominal
    kd = 2 * np.sqrt(kp)
    body = t._object_body_id
    rng = np.random.default_rng(0)
    lo = np.array([v[0] for v in t.start_region.values()])
    hi = np.array([v[1] for v in t.start_region.values()])
    datas = [mujoco.MjData(m) for _ in range(num_envs)]
    steps = np.zeros(num_envs, int)

    def reset(d):
        mujoco.mj_resetData(m, d)
        d.qpos[:] = rng.uniform(lo, hi)
        mujoco.mj_forward(m, d)

    for d in datas:
        reset(d)
    force = np.zeros(6)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for i, d in enumerate(datas):
            pose = d.qpos.copy()
            a = np.r_[clip_by_norm(-pose[:2], t.lin_limit), clip_by_norm(-pose[2:], t.ang_limit)]
            force[:] = 0
            for _ in range(n_sub):
                d.qfrc_applied[:] = task_space_force(Lam, kp, kd, a, d.qvel)
                mujoco.mj_step(m, d)
                if d.ncon:
                    mujoco.mj_rnePostConstraint(m, d)
                    force += d.cfrc_ext[body]
            steps[i] += 1
            if steps[i] >= t.max_steps or np.linalg.norm(pose[:2]) < 0.025:
                steps[i] = 0
                reset(d)
        n += 1
    return n * num_envs / (time.perf_counter() - t0)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--num-envs", type=int, default=100)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--franka-envs", type=int, default=16, help="0 skips the Franka tasks")
    p.add_argument("--franka-steps", type=int, default=200, help="control steps per Franka env")
    a = p.parse_args()
    torch.set_num_threads(1)
    N, S = a.num_envs, a.seconds
    plain = plain_mujoco_rate("box2d", N, S)
    one = torchrl_rate("box2d", N, S)
    plain2 = plain_mujoco_rate("box2d", N, S)  # again: the machine is shared and noisy
    print(f"box2d plain MuJoCo loop, N={N}: {plain:.0f} / {plain2:.0f} env steps/s (before / "
          f"after)")
    print(f"box2d InsertionEnv (+transforms), N={N}, 1 process: {one:.0f} env steps/s, "
          f"ratio to the plain loop {one / max(plain, plain2):.2f} - "
          f"{one / min(plain, plain2):.2f}")
    par = parallel_rate("box2d", N, a.workers, S)
    print(f"box2d ParallelEnv({a.workers}) x N={N // a.workers}: {par:.0f} env steps/s total")
    print(f"box3d InsertionEnv (+transforms), N={N}, 1 process: "
          f"{torchrl_rate('box3d', N, S):.0f} env steps/s")
    if a.franka_envs > 0:
        # The Franka tasks' plain loop needs their controller: benchmarks/franka_throughput.py.
        from franka_throughput import bench_plain_mujoco, bench_torchrl

        for task in ("franka_box", "franka_ubongo"):
            env_rate = bench_torchrl(task, a.franka_envs, a.franka_steps)
            plain_rate = bench_plain_mujoco(task, a.franka_envs, a.franka_steps)
            print(f"{task} InsertionEnv (+transforms), N={a.franka_envs}, 1 process: {env_rate:.0f} "
                  f"env steps/s; plain MuJoCo loop {plain_rate:.0f}; ratio {env_rate / plain_rate:.2f} "
                  f"(target >= 800 env steps/s per process)")


if __name__ == "__main__":
    main()
