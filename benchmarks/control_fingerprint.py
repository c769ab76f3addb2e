"""Fingerprint of the env dynamics: every observation, reward and contact force of fixed rollouts.

    OMP_NUM_THREADS=1 python benchmarks/control_fingerprint.py --save /tmp/ctrl_before.npz
    OMP_NUM_THREADS=1 python benchmarks/control_fingerprint.py --compare /tmp/ctrl_before.npz

For a refactor that must keep results bit-identical (the controller, the tasks): run ``--save``
on the old code, ``--compare`` on the new; ``--compare`` asserts ``np.array_equal`` for every
array and exits non-zero naming the first arrays that differ.

Each case builds ``make_env(task, 2 envs, seed 0, ...)`` and runs ``--steps`` control steps
with ``step_and_maybe_reset`` (a short ``max_steps`` so episodes end and reset inside the
run; box2d starts near the slot so that it touches it). The action is a fixed pseudo-random sequence around the linear nominal: ``-3 x_hat``
(drives the objects into contact) plus N(0, 1) noise, so commands often exceed the norm
limits, and with ``vic`` N(0, 2) gain parts (mostly outside [-1, 1]). Cases: box2d, box3d,
franka_box, franka_ubongo x vic on/off x learn_rotation on/off, plus a push (box2d, box3d,
franka_box) and ``full_osc`` (franka_box, franka_ubongo, vic on).
"""

from __future__ import annotations

import argparse
import sys
import time

import msvf_rl  # noqa: F401  (first: it picks the headless GL backend before mujoco loads)
import numpy as np
import torch

from msvf_rl.envs import make_env

KEYS = ("pose", "force", "x_hat", "force_normalised", "reward", "done", "terminated", "truncated",
        "success", "unstable")
PUSH = {"box2d": [0.1, 0.5, 0.3], "box3d": [0.1, 0.5, -0.2, 0.3, -0.1, 0.2],
        "franka_box": [0.0, 0.3, 0.0, 0.0, 0.0, 0.2]}


def cases():
    for task in ("box2d", "box3d", "franka_box", "franka_ubongo"):
        for vic in (False, True):
            for learn_rotation in (True, False):
                yield f"{task}-vic{int(vic)}-rot{int(learn_rotation)}", task, dict(
                    vic=vic, learn_rotation=learn_rotation)
    for task, dv in PUSH.items():
        yield f"{task}-push", task, dict(vic=True, push={"step": 3, "impulse": dv})
    for task in ("franka_box", "franka_ubongo"):
        yield f"{task}-full_osc", task, dict(vic=True, full_osc=True)


def rollout(task: str, options: dict, steps: int) -> dict[str, np.ndarray]:
    if task == "box2d":  # starts near the slot: contact within the short episodes
        options = dict(options, start_region={"x": (0.2, 0.4), "y": (-0.2, 0.2)})
    env = make_env(task, 2, 0, max_steps=25, **options)
    rng = np.random.default_rng(1234)
    C, G = env.base_env.command_dim, env.base_env.gain_dim
    td = env.reset()
    out = {f"reset/{k}": td[k].numpy().copy() for k in ("pose", "x_hat")}
    rows = {k: [] for k in KEYS}
    rows["qpos"], rows["qvel"], rows["action"] = [], [], []
    for _ in range(steps):
        a = np.empty((2, C + G))
        a[:, :C] = -3.0 * td["x_hat"].numpy()[:, :C] + rng.normal(0.0, 1.0, (2, C))
        a[:, C:] = rng.normal(0.0, 2.0, (2, G))
        td["action"] = torch.as_tensor(a, dtype=torch.float32)
        result, td = env.step_and_maybe_reset(td)
        for k in KEYS:
            rows[k].append(result["next", k].numpy().copy())
        rows["action"].append(a)
        envs = env.base_env.composer_envs
        rows["qpos"].append(np.stack([e.physics.data.qpos.copy() for e in envs]))
        rows["qvel"].append(np.stack([e.physics.data.qvel.copy() for e in envs]))
    env.close()
    out.update({k: np.stack(v) for k, v in rows.items()})
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--save", help="write the fingerprint to this .npz")
    g.add_argument("--compare", help="assert equality with this .npz")
    p.add_argument("--steps", type=int, default=60)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    arrays = {}
    for name, task, options in cases():
        t0 = time.perf_counter()
        res = rollout(task, options, a.steps)
        arrays.update({f"{name}/{k}": v for k, v in res.items()})
        n_force = int((np.abs(res["force"]).sum(-1) > 0).sum())
        print(f"{name:<28} {time.perf_counter() - t0:6.1f} s  steps with contact force {n_force:3d}"
              f"/{2 * a.steps}, episode ends {int(res['done'].sum())}, unstable {int(res['unstable'].sum())}",
              flush=True)
    if a.save:
        np.savez_compressed(a.save, **arrays)
        print(f"saved {len(arrays)} arrays to {a.save}")
        return 0
    ref = np.load(a.compare)
    missing = sorted(set(ref.files) ^ set(arrays))
    differ = [k for k in ref.files if k in arrays and not np.array_equal(ref[k], arrays[k])]
    if missing or differ:
        print(f"MISMATCH: {len(differ)} arrays differ {differ[:10]}; not in both: {missing[:10]}")
        return 1
    print(f"all {len(arrays)} arrays equal (np.array_equal) to {a.compare}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
