"""InsertionEnv (TorchRL): specs, seeding, resets, episode ends, instability, transforms."""

from __future__ import annotations

import functools
import re

import numpy as np
import pytest
import torch
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

from tensordict.nn import TensorDictModule

from msvf_rl.envs import QuaternionSignDuplication, make_env
from msvf_rl.geometry import goal_frame_log

_NOMINAL = TensorDictModule(lambda x: -x, in_keys=["x_hat"], out_keys=["action"])


@pytest.mark.parametrize("task", ["box2d", "box3d"])
@pytest.mark.parametrize("kw", [{}, {"vic": True}, {"learn_rotation": False},
                                {"vic": True, "learn_rotation": False}])
def test_check_env_specs_and_layout(task, kw):
    env = make_env(task, 3, 0, **kw)
    check_env_specs(env)
    n_lin, D = (2, 3) if task == "box2d" else (3, 6)
    learn_rot = kw.get("learn_rotation", True)
    assert env.command_dim == (D if learn_rot else n_lin)
    assert env.gain_dim == (D if kw.get("vic") else 0)
    assert env.action_spec.shape == (3, env.command_dim + env.gain_dim)
    assert env.manifold == ({"box2d": "R2xSO2", "box3d": "R3xSO3"}[task] if learn_rot
                            else {"box2d": "R2", "box3d": "R3"}[task])
    assert env.max_steps == (300 if task == "box2d" else 400)
    td = env.reset()
    assert td["pose"].shape == (3, 3 if task == "box2d" else 7)
    assert td["x_hat"].shape == (3, {"R2": 2, "R2xSO2": 3, "R3": 3, "R3xSO3": 6}[env.manifold])
    assert td["force"].shape == (3, D) and td["pose"].dtype == torch.float32
    env.close()


def _rollout(seed, steps=25, task="box2d"):
    env = make_env(task, 3, seed)
    gen = torch.Generator().manual_seed(123)
    td = env.reset()
    out = [td["pose"].clone()]
    for _ in range(steps):
        td["action"] = torch.randn(env.action_spec.shape, generator=gen) * 0.3 - td["x_hat"]
        td = env.step_and_maybe_reset(td)[1]
        out.append(torch.cat([td["pose"], td["force"]], -1))
    env.close()
    return out


def test_same_seed_bit_identical_different_seed_differs():
    a, b, c = _rollout(7), _rollout(7), _rollout(8)
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert not torch.equal(a[0], c[0])
    a3, b3 = _rollout(3, 10, "box3d"), _rollout(3, 10, "box3d")
    assert all(torch.equal(x, y) for x, y in zip(a3, b3, strict=True))


def test_a_bad_seed_is_refused_naming_it():
    env = make_env("box2d", 2, 0)
    try:
        for bad in (-1, 1.5, "3", True, 2**63):
            with pytest.raises(ValueError, match=re.escape(f"seed={bad!r} is not valid; it must be an integer in [0, 2**63)")):
                env.set_seed(bad)
        env.set_seed(np.int64(5))  # numpy integers are seeds too
    finally:
        env.close()


def test_partial_reset_only_masked_envs():
    env = make_env("box2d", 4, 0)
    td = env.reset()
    for _ in range(5):
        td["action"] = -td["x_hat"]
        td = env.step(td)["next"]
    before = td["pose"].clone()
    mask = torch.tensor([[True], [False], [True], [False]])
    inp = td.clone().set("_reset", mask)
    out = env.reset(inp).clone()
    keep = ~mask.squeeze(-1)
    assert torch.equal(out["pose"][keep], before[keep])
    assert not torch.equal(out["pose"][~keep], before[~keep])
    # The reset envs are back in the start region (x in [0.8, 0.99]); their step counters too.
    assert ((out["pose"][~keep, 0] >= 0.8) & (out["pose"][~keep, 0] <= 0.99)).all()
    assert out["step_count"].squeeze(-1).tolist() == [0, 5, 0, 5]
    assert env.base_env._reset(inp) is not inp  # _reset builds a new TensorDict


def test_truncation_at_step_limit_and_termination_on_success():
    env = make_env("box2d", 2, 0, max_steps=4)
    td = env.reset()
    for t in range(4):
        td["action"] = torch.zeros(2, 3)
        td = env.step(td)["next"]
        assert td["truncated"].all() == (t == 3) and not td["terminated"].any()
    assert td["done"].all()
    # The limit is StepCounter's: the bare env steps on past it.
    bare = make_env("box2d", 1, 0, max_steps=2, transforms=False)
    td = bare.reset()
    for _ in range(3):
        td = bare.step(td.set("action", torch.zeros(1, 3)))["next"]
    assert not td["done"].any()
    # Start inside the slot at the goal: the first step succeeds -> terminated, not truncated.
    env = make_env("box2d", 2, 0, start_region={"x": (0.002, 0.004), "y": (-0.001, 0.001),
                                                 "theta": (-0.002, 0.002)})
    td = env.reset()
    td["action"] = -td["x_hat"]
    nxt = env.step(td)["next"]
    assert nxt["terminated"].all() and nxt["success"].all() and not nxt["truncated"].any()
    assert (nxt["reward"] <= 0).all() and (nxt["reward"] > -0.01).all()
    # The composer path agrees: discount 0 on success (TorchRL's "terminated").
    cenv = env.base_env.composer_envs[0]
    assert cenv.task.get_discount(cenv.physics) == 0.0


@pytest.mark.parametrize("task,bad", [("box2d", 1e12), ("box3d", float("nan"))])
def test_instability_truncates_that_env_only(task, bad):
    env = make_env(task, 3, 0)
    td = env.reset()
    td["action"] = -td["x_hat"]
    td = env.step(td)["next"]
    env.base_env.composer_envs[1].physics.data.qvel[:] = bad
    td["action"] = -td["x_hat"]
    nxt = env.step(td)["next"]
    assert nxt["unstable"].squeeze(-1).tolist() == [False, True, False]
    assert nxt["truncated"].squeeze(-1).tolist() == [False, True, False]
    assert not nxt["terminated"].any()
    assert env.instability_count == 1
    assert torch.isfinite(nxt["pose"]).all() and torch.isfinite(nxt["reward"]).all()
    assert torch.isfinite(nxt["x_hat"]).all()
    # The env recovers after its reset and keeps stepping.
    td = env.reset(nxt.clone().set("_reset", nxt["done"]))
    td["action"] = -td["x_hat"]
    nxt = env.step(td)["next"]
    assert not nxt["unstable"].any() and env.instability_count == 1


def test_bad_actions_raise_value_error():
    env = make_env("box3d", 3, 0, vic=True)
    td = env.reset()
    a = torch.zeros(3, 12)
    a[2, 0] = float("nan")
    a[0, 5] = float("inf")
    with pytest.raises(ValueError, match=r"index\(es\) \[0, 2\]"):
        env.step(td.clone().set("action", a))
    with pytest.raises(ValueError, match=r"\(3, 12\).*got \(3, 6\)"):
        env.base_env._check_action(torch.zeros(3, 6))


def test_transforms():
    env = make_env("box3d", 4, 0)
    td = env.reset()
    torch.testing.assert_close(td["x_hat"], goal_frame_log(td["pose"], "R3xSO3"))
    roll = env.rollout(6, policy=_NOMINAL)
    fn = roll["next", "force_normalised"]
    assert ((fn >= 0) & (fn <= 1)).all()
    f, fmax = roll["next", "force"], torch.as_tensor(env.max_force, dtype=torch.float32)
    torch.testing.assert_close(fn, (f.clamp(-fmax, fmax) + fmax) / (2 * fmax))
    # Sign duplication on an [N, T] batch: doubled, q -> -q in root and next, rest equal.
    dup = QuaternionSignDuplication()(roll)
    assert dup.batch_size == (8, 6)
    torch.testing.assert_close(dup[:4], roll)
    for key in ("pose", ("next", "pose")):
        torch.testing.assert_close(dup[4:][key][..., 3:], -roll[key][..., 3:])
        torch.testing.assert_close(dup[4:][key][..., :3], roll[key][..., :3])
    torch.testing.assert_close(dup[4:]["x_hat"], roll["x_hat"])
    # learn_rotation=False: x_hat is the position only.
    env2 = make_env("box2d", 2, 0, learn_rotation=False)
    td2 = env2.reset()
    torch.testing.assert_close(td2["x_hat"], td2["pose"][:, :2])


@pytest.mark.slow
def test_parallel_env_two_workers():
    penv = ParallelEnv(2, functools.partial(make_env, "box2d", 3, 0), mp_start_method="spawn")
    try:
        penv.set_seed(0)
        roll = penv.rollout(3, policy=_NOMINAL)
        assert roll.batch_size == (2, 3, 3)
        assert torch.isfinite(roll["next", "pose"]).all()
        # Workers are seeded differently (set_seed passes on a new seed to the next one).
        assert not torch.equal(roll["pose"][0, :, 0], roll["pose"][1, :, 0])
    finally:
        penv.close()


@pytest.mark.parametrize("old_layout", [False, True])
def test_runtime_state_restores_task_and_controller_exactly(old_layout):
    """A restored env continues bit-identically; a state saved before the controller moved out
    of the task (controller keys on the task, no "controller" entry) restores too."""
    def run(env, td, steps, seed):
        gen, out = torch.Generator().manual_seed(seed), []
        for _ in range(steps):
            td["action"] = -td["x_hat"] + 0.3 * torch.randn(td["x_hat"].shape, generator=gen)
            td["action"] = torch.cat([td["action"], torch.randn(td["action"].shape, generator=gen)], -1)
            result, td = env.step_and_maybe_reset(td)
            out.append(result["next"].select("pose", "force", "reward", "done").clone())
        return td, torch.stack(out)

    env = make_env("box3d", 2, 0, vic=True, max_steps=15)
    td, _ = run(env, env.reset(), 8, seed=1)
    state = env.base_env.get_runtime_state()
    assert state["envs"][0]["controller"]["kp"].shape == (6,)
    _, expected = run(env, td.clone(), 12, seed=2)
    if old_layout:
        for s in state["envs"]:
            c = s.pop("controller")
            s["task"].update(_cmd=c["command"], _kp=c["kp"], _kd=c["kd"], n_lin=3, command_dim=6, vic=True)
    fresh = make_env("box3d", 2, 0, vic=True, max_steps=15)
    fresh.base_env.set_runtime_state(state)
    _, got = run(fresh, td.clone(), 12, seed=2)
    assert (got == expected).all()
    env.close(), fresh.close()
