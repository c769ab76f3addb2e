"""algo=sac: n-step targets, the per-sample discount, exact resume with the replay buffer,
demonstrations in the buffer, bad options refused, and a SAC run read by evaluate."""

from __future__ import annotations

import json
import math

import pytest
import torch
from tensordict import TensorDict

from msvf_rl.api import compose_config
from msvf_rl.training import sac
from msvf_rl.training.checkpoint import load_resume_state
from msvf_rl.training.config import ConfigError

# 2 envs x 10 steps = 20 frames an epoch; updates from the first epoch on.
TINY = ["algo=sac", "env=box2d", "num_envs=2", "sac.horizon=10", "sac.warmup_frames=20", "sac.batch_size=16",
        "sac.utd_ratio=0.5", "sac.n_steps=2", "sac.q_hidden=[32,32]", "eval_every=2", "eval_episodes=0",
        "progress=false", "tensorboard=false"]


def _chain(rewards, dones, terminated=None):
    T = len(rewards)
    r = torch.tensor(rewards, dtype=torch.float32).view(1, T, 1)
    d = torch.tensor(dones, dtype=torch.bool).view(1, T, 1)
    term = d.clone() if terminated is None else torch.tensor(terminated, dtype=torch.bool).view(1, T, 1)
    nxt = TensorDict({"obs": torch.arange(1.0, T + 1).view(1, T, 1), "reward": r, "done": d, "terminated": term},
                     [1, T])
    return TensorDict({"obs": torch.arange(float(T)).view(1, T, 1), "next": nxt}, [1, T])


def test_n_step_sums_within_an_episode_and_the_batch():
    # an episode ends (terminated) after step 2; the batch ends after step 5
    out = sac.n_step(_chain([1, 2, 3, 4, 5, 6], [0, 0, 1, 0, 0, 0]), 3, 0.5)
    assert out["next", "reward"].flatten().tolist() == [1 + 1 + 0.75, 2 + 1.5, 3, 4 + 2.5 + 1.5, 5 + 3, 6]
    assert out["gamma"].flatten().tolist() == [0.125, 0.25, 0.5, 0.125, 0.25, 0.5]
    # the next observation and the done flags are those of the last step summed
    assert out["next", "obs"].flatten().tolist() == [3, 3, 3, 6, 6, 6]
    assert out["next", "terminated"].flatten().tolist() == [True, True, True, False, False, False]
    # a truncated end (done, not terminated) stops the sum too, and keeps the bootstrap
    trunc = sac.n_step(_chain([1, 1, 1], [0, 1, 0], terminated=[0, 0, 0]), 3, 0.5)
    assert trunc["next", "reward"].flatten().tolist() == [1.5, 1, 1]
    assert trunc["next", "terminated"].flatten().tolist() == [False, False, False]
    # n = 1 is the batch as collected
    one = sac.n_step(_chain([1, 2], [0, 0]), 1, 0.9)
    assert one["next", "reward"].flatten().tolist() == [1, 2]
    assert torch.allclose(one["gamma"], torch.full((1, 2, 1), 0.9))


def test_target_entropy_is_minus_dim_in_units_of_the_limits():
    cfg = compose_config(TINY)
    info = dict(manifold="R2xSO2", command_dim=3, gain_dim=0, command_limits=(0.2, 0.1))
    assert sac.action_half_widths(info).tolist() == pytest.approx([0.2, 0.2, 0.1])
    assert sac.target_entropy(cfg, info) == pytest.approx(-3 + 2 * math.log(0.2) + math.log(0.1))
    vic = dict(manifold="R3xSO3", command_dim=6, gain_dim=6, command_limits=(0.7, 0.7))
    assert sac.action_half_widths(vic).tolist() == pytest.approx([0.7] * 6 + [1.0] * 6)
    cfg.sac.target_entropy = -2.5
    assert sac.target_entropy(cfg, info) == -2.5


def _loss_and_batch(cfg):
    from msvf_rl.build import build_env, build_models, env_info

    env = build_env(cfg, num_envs=4)
    info = env_info(env)
    actor, _, _ = build_models(cfg, info)
    with torch.no_grad():
        data = env.rollout(6, actor, break_when_any_done=False)
    env.close()
    return sac.make_update(cfg, info, actor), sac.transitions(cfg, data)


def test_the_loss_discounts_each_sample_by_its_own_gamma():
    """gamma = 0 in the batch must give the same critic loss as a batch whose every step
    terminated (both targets are the reward alone): the batch's gamma is what the target uses."""
    u, batch = _loss_and_batch(compose_config(TINY))
    zero = batch.clone()
    zero["gamma"] = torch.zeros_like(zero["gamma"])
    terminal = batch.clone()
    terminal["next", "terminated"] = torch.ones_like(terminal["next", "terminated"])
    losses = []
    for td in (batch, zero, terminal):
        torch.manual_seed(0)
        losses.append(float(u.loss(td)["loss_qvalue"].detach()))
    assert losses[1] == pytest.approx(losses[2], rel=1e-6)
    assert losses[0] != pytest.approx(losses[1], rel=1e-3)
    assert float(u.loss.value_estimator.gamma) == pytest.approx(0.99)  # the scalar is put back


def test_critic_burn_in_leaves_the_actor_and_temperature_alone(tmp_path):
    cfg = compose_config(TINY)
    u, batch = _loss_and_batch(cfg)
    buffer = sac.make_buffer(cfg, tmp_path, 8)
    buffer.extend(batch)
    actor0 = {k: v.clone() for k, v in u.actor.state_dict().items()}
    q0 = {k: v.clone() for k, v in u.loss.qvalue_network_params.flatten_keys().items()}
    alpha0 = u.loss.log_alpha.detach().clone()
    sac.update(u, buffer, None, 3, critic_only=True)
    assert all(torch.equal(actor0[k], v) for k, v in u.actor.state_dict().items())
    assert torch.equal(u.loss.log_alpha.detach(), alpha0)
    assert any(not torch.equal(q0[k], v) for k, v in u.loss.qvalue_network_params.flatten_keys().items())
    sac.update(u, buffer, None, 3)
    assert any(not torch.equal(actor0[k], v) for k, v in u.actor.state_dict().items())
    assert not torch.equal(u.loss.log_alpha.detach(), alpha0)


def _rows(run_dir):
    return (run_dir / "metrics.csv").read_text().strip().splitlines()


@pytest.mark.slow
def test_interrupted_sac_run_resumes_to_the_uninterrupted_result(tmp_path):
    """In process, with the memmap storage (the killed CLI run below uses the in-memory one),
    and a stale replay chunk left by a kill between chunk and checkpoint."""
    storage = "memmap"
    cfg = compose_config([*TINY, "epochs=4", f"sac.storage={storage}"])
    ref, cut = tmp_path / "ref", tmp_path / "cut"
    sac.train(cfg, ref)
    sac.train(cfg, cut, stop_after_epochs=2)
    # what a kill between the replay chunk and the checkpoint of epoch 3 leaves behind
    torch.save({"junk": torch.zeros(1)}, cut / "replay" / "epoch_3.pt")
    sac.train(cfg, cut, resume_state=load_resume_state(cut))
    a, b = load_resume_state(ref), load_resume_state(cut)
    assert a["epoch"] == b["epoch"] == 4 and a["frames"] == b["frames"] == 80 and a["updates"] == b["updates"] == 40
    for part in ("actor", "loss"):
        assert a[part].keys() == b[part].keys()
        for k in a[part]:
            assert torch.equal(a[part][k], b[part][k]), f"{part}.{k} differs"
    assert torch.equal(a["torch_rng"], b["torch_rng"])
    assert _rows(ref)[1:] != [] and [r.split(",")[:12] for r in _rows(ref)] == [r.split(",")[:12] for r in _rows(cut)]
    assert sorted(p.name for p in (cut / "replay").iterdir()) == [f"epoch_{n}.pt" for n in (1, 2, 3, 4)]
    if storage == "memmap":
        assert any((cut / "replay_memmap").rglob("*.memmap"))


@pytest.mark.slow
def test_resume_without_the_replay_chunks_is_a_clear_error(tmp_path):
    from msvf_rl.training.run_files import CheckpointError

    cfg = compose_config([*TINY, "epochs=2"])
    sac.train(cfg, tmp_path, stop_after_epochs=1)
    (tmp_path / "replay" / "epoch_1.pt").unlink()
    with pytest.raises(CheckpointError, match=r"lacks the transitions of epoch\(s\) \[1\]"):
        sac.train(cfg, tmp_path, resume_state=load_resume_state(tmp_path))


@pytest.fixture(scope="module")
def box2d_demos(tmp_path_factory):
    from msvf_rl.demos import ScriptedInsertion, demonstrator_for, record_demos, save_demos
    from msvf_rl.envs import make_env

    env = make_env("box2d", num_envs=4, seed=3)
    base = env.base_env
    td, meta = record_demos(env, ScriptedInsertion(base.manifold, demonstrator_for("box2d"), base.gain_dim), 4)
    env.close()
    out = tmp_path_factory.mktemp("demos") / "box2d"
    save_demos(out, td, {**meta, "task": "box2d", "manifold": base.manifold})
    return out


@pytest.mark.slow
def test_demonstrations_fill_their_share_of_every_minibatch(box2d_demos, tmp_path):
    cfg = compose_config([*TINY, "epochs=1", f"sac.demos={box2d_demos}", "sac.demo_ratio=0.25"])
    seen = []
    original = sac.InsertionSACLoss.forward

    def spy(self, td):
        seen.append(td.clone())
        return original(self, td)

    sac.InsertionSACLoss.forward = spy
    try:
        row = sac.train(cfg, tmp_path)
    finally:
        sac.InsertionSACLoss.forward = original
    assert row["updates"] == 10 and len(seen) == 10
    demos = sac.load_demo_transitions(cfg, {"manifold": "R2xSO2", "command_dim": 3, "gain_dim": 0})
    demo_poses = {tuple(p.tolist()) for p in demos["pose"]}
    for td in seen:
        assert td.batch_size == torch.Size([16])
        from_demos = [tuple(p.tolist()) in demo_poses for p in td["pose"]]
        assert from_demos[-4:] == [True] * 4  # round(16 * 0.25) demo samples, after the online ones
        assert sum(from_demos[:12]) < 12


def test_demonstrations_of_another_task_are_refused(box2d_demos):
    cfg = compose_config(["algo=sac", "env=box3d", f"sac.demos={box2d_demos}"])
    with pytest.raises(ConfigError, match="box2d"):
        sac.load_demo_transitions(cfg, {"manifold": "R3xSO3", "command_dim": 6, "gain_dim": 0})
    vic = compose_config(["algo=sac", "env=box2d", "vic=true", f"sac.demos={box2d_demos}"])
    with pytest.raises(ConfigError, match="vic=True"):
        sac.load_demo_transitions(vic, {"manifold": "R2xSO2", "command_dim": 3, "gain_dim": 3})


@pytest.mark.slow
def test_a_sac_run_is_evaluated_like_a_ppo_run(tmp_path):
    from msvf_rl.training.evaluation import evaluate_run

    cfg = compose_config([*TINY, "epochs=2", "policy=linear_residual"])
    sac.train(cfg, tmp_path)
    results = evaluate_run(tmp_path, compose_config([f"run={tmp_path}", "episodes=4", "num_envs=2"], "evaluate"))
    assert [r["epoch"] for r in results] == [2]
    saved = json.loads((tmp_path / "eval" / "epoch_2.json").read_text())
    assert saved == results[0] and saved["episodes"] == 4
    # the evaluation ran the SAC snapshot: evaluating it again from the same seed repeats it
    (again,) = evaluate_run(tmp_path, compose_config([f"run={tmp_path}", "episodes=4", "num_envs=2"], "evaluate"))
    assert again == saved


@pytest.mark.parametrize("overrides, must_contain", [
    (["algo=sac", "ppo.horizon=5"], ["ppo.horizon", "algo=sac", "sac.*"]),
    (["sac.utd_ratio=1"], ["sac.utd_ratio", "algo=ppo"]),
    (["algo=sac", "sac.storage=disk"], ["sac.storage='disk'", "memory", "memmap"]),
    (["algo=sac", "sac.n_steps=0"], ["sac.n_steps=0", "> 0"]),
    (["algo=sac", "sac.demo_ratio=1.5", "sac.demos=x"], ["sac.demo_ratio=1.5", "(0, 1)"]),
    (["algo=sac", "force_obs=true", "sac.demos=x"], ["force_obs", "sac.demos"]),
])
def test_bad_sac_options_name_the_value_and_what_is_allowed(overrides, must_contain):
    from msvf_rl.training.config import check_algo_overrides, validate_config

    cfg = compose_config([o for o in overrides if not o.startswith(("ppo.", "sac.utd"))]) \
        if any(o.startswith(("ppo.", "sac.utd")) for o in overrides) else None
    with pytest.raises(ConfigError) as exc:
        if cfg is not None:
            check_algo_overrides(cfg, [o.split("=")[0] for o in overrides])
        else:
            validate_config(compose_config(overrides))
    for s in must_contain:
        assert s in str(exc.value), str(exc.value)


@pytest.mark.slow
@pytest.mark.parametrize("overrides", [
    ["env=box3d", "policy=msvf_residual", "vic=true"],
    ["env=box3d", "policy=linear_residual", "force_obs=true"],
    ["env=box3d", "policy=msvf_residual", "learn_rotation=false"],
    ["env=box2d", "policy=mlp"],
])
def test_every_policy_variant_trains_with_sac(overrides, tmp_path):
    """The SAC actor is the PPO actor: vic (gain dims), force_obs (the Q-networks read the force
    too), learn_rotation=false (a smaller manifold) and the plain MLP all train (the actor's
    noise moves off its initial value)."""
    from msvf_rl.training.logs import metrics_columns

    cfg = compose_config([*TINY, "epochs=1", *overrides])
    row = sac.train(cfg, tmp_path)
    assert row["updates"] == 10 and row["log_std"] != pytest.approx(cfg.policy.log_std_init, abs=1e-6)
    for k in ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy"):
        assert math.isfinite(row[k]), (k, row[k])
    header = (tmp_path / "metrics.csv").read_text().splitlines()[0].split(",")
    assert header == metrics_columns(cfg)
    state = load_resume_state(tmp_path)
    info = state["info"]
    assert info["gain_dim"] == (6 if "vic=true" in overrides else 0)
    q_in = [v for k, v in state["loss"].items() if k.startswith("qvalue_network_params") and k.endswith("0.weight")]
    force = info["force_dim"] if "force_obs=true" in overrides else 0
    assert q_in[0].shape[-1] == info["pose_dim"] + force + info["command_dim"] + info["gain_dim"]


@pytest.mark.slow
def test_sac_collects_from_env_workers_and_closes_them_after_an_error(tmp_path, monkeypatch):
    """env.workers=2: the ParallelEnv's [workers, envs, time] batch becomes n-step transitions
    (it once failed to unpack); an error in the loop still closes the worker processes, which
    had kept the process alive after the traceback."""
    envs = []
    real_make_env = sac.make_env

    def make_env(cfg):
        env, info = real_make_env(cfg)
        envs.append(env)
        return env, info

    def fail_after_the_first_epoch(*args, **kwargs):
        raise RuntimeError("planted after epoch 1")

    monkeypatch.setattr(sac, "make_env", make_env)
    monkeypatch.setattr(sac, "snapshot_and_evaluate", fail_after_the_first_epoch)
    cfg = compose_config([*TINY, "epochs=2", "env.workers=2"])
    with pytest.raises(RuntimeError, match="planted after epoch 1"):
        sac.train(cfg, tmp_path)
    chunk = torch.load(tmp_path / "replay" / "epoch_1.pt", weights_only=False)
    assert chunk["batch_size"] == [20]  # 2 workers x 1 env x 10 steps
    gammas = chunk["transitions"]["gamma"].flatten()
    assert all(min(abs(g - 0.99), abs(g - 0.99 ** 2)) < 1e-6 for g in gammas.tolist())
    # one env per worker, 10 steps, no episode ends: only each env's last step has one reward
    assert torch.nonzero(gammas > 0.985).flatten().tolist() == [9, 19]
    assert type(envs[0]).__name__ == "ParallelEnv" and envs[0].is_closed


@pytest.mark.slow
def test_killed_sac_run_resumes_to_the_uninterrupted_result(tmp_path):
    """``python -m msvf_rl.train algo=sac`` killed with SIGKILL after its second checkpoint,
    then ``resume=``: the same networks, temperature, optimiser state and RNG as a run never
    interrupted."""
    from test_training_cli import run_cli, train_killed_after_checkpoint

    small = [*TINY, "epochs=4"]
    ref, cut = tmp_path / "ref", tmp_path / "cut"
    run_cli("msvf_rl.train", *small, f"hydra.run.dir={ref}", check_rc=0)
    train_killed_after_checkpoint(2, *small, f"hydra.run.dir={cut}")
    assert load_resume_state(cut)["epoch"] == 2
    run_cli("msvf_rl.train", f"resume={cut}", f"hydra.run.dir={tmp_path / 'resume_log'}", check_rc=0)
    a, b = load_resume_state(ref), load_resume_state(cut)
    assert (a["epoch"], a["updates"]) == (b["epoch"], b["updates"]) == (4, 40)
    for k in a["loss"]:
        assert torch.equal(a["loss"][k], b["loss"][k]), f"loss.{k} differs"
    assert a["optim"]["critic"]["state"].keys() == b["optim"]["critic"]["state"].keys()
    for i, s in a["optim"]["critic"]["state"].items():
        assert torch.equal(s["exp_avg"], b["optim"]["critic"]["state"][i]["exp_avg"])
    assert torch.equal(a["torch_rng"], b["torch_rng"])
    assert len((cut / "metrics.csv").read_text().strip().splitlines()) == 1 + 4
