"""Env steps/s of the Franka tasks: the batched TorchRL env next to a plain MuJoCo loop.

    OMP_NUM_THREADS=1 python benchmarks/franka_throughput.py [--num-envs 16] [--steps 200]

Three numbers per task, all one process on one core, the policy being the linear nominal
field ``a = -x_hat`` plus Gaussian noise (so episodes approach the fixture and make contact):

- ``torchrl``: ``make_env(task, num_envs)`` with its transforms, ``step_and_maybe_reset``;
- ``control_step``: the same composer envs through ``task_base.control_step`` only (the
  task hooks: OSC, contact wrench, outcome), i.e. the env minus TorchRL/tensor overhead;
- ``plain mujoco``: the same compiled model and controller (``panda_controller()``:
  ``set_command`` per control step, ``apply`` per substep) in a bare ``mj_step`` loop (no
  contact-wrench accumulation, no composer), the physics+controller floor.

Then the controller's own cost per physics substep, side by side: ``joint_torques`` alone
(``J^T F`` + null space: the default controller) and ``actuator_torques`` of the full OSC
(``full_osc=True``: plus ``Jdot qdot``, Coriolis and damping cancellation and the uniform
torque saturation).
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np
import torch


def _nominal(pose: np.ndarray) -> np.ndarray:
    rv = np.empty(3)
    mujoco.mju_quat2Vel(rv, np.ascontiguousarray(pose[3:7], dtype=np.float64), 1.0)
    return -np.concatenate([pose[:3], rv])


def bench_torchrl(task: str, num_envs: int, steps: int, seed: int = 0) -> float:
    from msvf_rl.envs import make_env

    env = make_env(task, num_envs=num_envs, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    td = env.reset()
    t0 = time.perf_counter()
    for _ in range(steps):
        noise = 0.1 * torch.randn(td["x_hat"].shape, generator=gen)
        td["action"] = -td["x_hat"] + noise
        _, td = env.step_and_maybe_reset(td)
    rate = num_envs * steps / (time.perf_counter() - t0)
    env.close()
    return rate


def bench_control_step(task: str, num_envs: int, steps: int, seed: int = 0) -> float:
    from msvf_rl.envs.registry import make_composer_env
    from msvf_rl.envs.task_base import control_step

    envs = [make_composer_env(task, seed=seed + i) for i in range(num_envs)]
    for env in envs:
        env.reset()
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    for _ in range(steps):
        for env in envs:
            t = env.task
            control_step(env, _nominal(t.pose) + rng.normal(0, 0.1, 6))
            if t.success or t.steps >= t.max_steps:
                env.reset()
    return num_envs * steps / (time.perf_counter() - t0)


def bench_plain_mujoco(task: str, num_envs: int, steps: int, seed: int = 0) -> float:
    """Same model and controller, bare loop: per control step ``set_command`` (clipping,
    update_dynamics, gains), per substep ``apply`` + mj_step; the pose is read from MjData."""
    from msvf_rl.envs.franka_tasks import MAX_STEPS, panda_controller
    from msvf_rl.envs.panda import Q_REST
    from msvf_rl.envs.registry import make_composer_env

    template = make_composer_env(task, seed=seed)
    template.reset()
    t = template.task
    m = template.physics.model.ptr
    n_sub = t.physics_steps_per_control_step
    rng = np.random.default_rng(seed)
    datas, ctrls = [], []
    for _ in range(num_envs):
        d = mujoco.MjData(m)
        c = panda_controller()
        c.bind(m, d, t._site_id, t._dof_ids, t._qpos_ids, t._act_ids)
        datas.append(d)
        ctrls.append(c)

    def reset(d):
        mujoco.mj_resetData(m, d)
        d.qpos[t._qpos_ids] = Q_REST + rng.uniform(-0.05, 0.05, 7)
        mujoco.mj_forward(m, d)

    for d in datas:
        reset(d)
    counts = np.zeros(num_envs, dtype=int)
    body, site = t._object_body_id, t._site_id
    t0 = time.perf_counter()
    for _ in range(steps):
        for i, (d, c) in enumerate(zip(datas, ctrls)):
            pose = np.concatenate([d.site_xpos[site], d.xquat[body]])
            c.set_command(_nominal(pose) + rng.normal(0, 0.1, 6), pose)
            for _ in range(n_sub):
                c.apply()
                mujoco.mj_step(m, d)
            counts[i] += 1
            if counts[i] >= MAX_STEPS:
                counts[i] = 0
                reset(d)
    return num_envs * steps / (time.perf_counter() - t0)


def controller_cost_us(task: str, calls: int = 20000) -> tuple[float, float]:
    """Microseconds per call of ``joint_torques`` and of the full OSC's ``actuator_torques``."""
    from msvf_rl.envs.registry import make_composer_env

    env = make_composer_env(task, seed=0, full_osc=True)
    env.reset()
    c = env.task.controller
    c.update_dynamics()
    wrench = np.ones(6)
    out = []
    for f in (lambda: c.joint_torques(wrench), lambda: c.actuator_torques(wrench)):
        t0 = time.perf_counter()
        for _ in range(calls):
            f()
        out.append(1e6 * (time.perf_counter() - t0) / calls)
    return out[0], out[1]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["franka_box", "franka_ubongo"])
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--steps", type=int, default=200, help="control steps per env")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    print(f"{'task':<15}{'torchrl':>12}{'control_step':>15}{'plain mujoco':>15}   env steps/s "
          f"({args.num_envs} envs x {args.steps} steps, 1 process)")
    for task in args.tasks:
        rates = [f(task, args.num_envs, args.steps)
                 for f in (bench_torchrl, bench_control_step, bench_plain_mujoco)]
        print(f"{task:<15}" + "".join(f"{r:>{w}.0f}" for r, w in zip(rates, (12, 15, 15))))
    for task in args.tasks:
        jt, full = controller_cost_us(task)
        print(f"{task}: controller per substep: joint_torques {jt:.1f} us, actuator_torques (full OSC) "
              f"{full:.1f} us, ratio {full / jt:.1f}")


if __name__ == "__main__":
    main()
