"""The Python API (msvf_rl.compose_config / build_env / build_actor / load_policy) and packaging."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest
import torch

import msvf_rl
from msvf_rl.training.cli import CONF_DIR

REPO = Path(__file__).resolve().parents[1]
BOX2D = REPO / "docs/results/runs/box2d_baseline/msvf_residual/seed_0"


def test_pyproject_lists_every_package_and_ships_conf():
    if sys.version_info < (3, 11):
        pytest.skip("tomllib")
    import tomllib

    from setuptools import find_packages

    conf = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    found = set(find_packages(str(REPO), include=["msvf_rl*"]))
    assert set(conf["packages"]) == found | {"msvf_rl.conf"}
    assert conf["package-dir"] == {"msvf_rl.conf": "conf"}
    assert (Path(CONF_DIR) / "config.yaml").is_file()


def test_compose_config_from_python():
    cfg = msvf_rl.compose_config(["env=box3d", "vic=true", "policy.lam=0.5"])
    assert cfg.env.name == "box3d" and cfg.vic and cfg.policy.lam == 0.5
    assert cfg.policy.method == "msvf_residual"
    # composing twice in one process works (Hydra's global state is handled inside)
    assert msvf_rl.compose_config().env.name == "box2d"
    with pytest.raises(Exception, match="policy.lamda"):
        msvf_rl.compose_config(["policy.lamda=0.5"])
    # the command line's key check: Hydra took a "+" key silently, and said "use +vicc=true"
    from msvf_rl.training.config import ConfigError

    with pytest.raises(ConfigError, match=r"'ppo.entropy_coeff' \(did you mean 'ppo.entropy_coef'\?\)"):
        msvf_rl.compose_config(["+ppo.entropy_coeff=0"])
    with pytest.raises(ConfigError, match=r"unknown option 'vicc' \(did you mean 'vic'\?\)"):
        msvf_rl.compose_config(["vicc=true"])
    assert msvf_rl.compose_config(["+policy.msvf.steps=4"]).policy.msvf.steps == 4  # an open dict takes new keys
    # a wrong type or a missing group option: Hydra's exceptions once, now the command line's line
    with pytest.raises(ConfigError, match=re.escape("epochs=abc is not valid; it must be an integer")):
        msvf_rl.compose_config(["epochs=abc"])
    with pytest.raises(ConfigError, match=re.escape("epochs=abc is not valid; it must be an integer")):
        msvf_rl.compose_config(["epochs=abc", "epochs=5"])  # it named the valid epochs=5
    with pytest.raises(ConfigError, match="Could not find 'env/box9'.*box2d box3d franka_box franka_ubongo"):
        msvf_rl.compose_config(["env=box9"])
    # settings nothing reads: the other algorithm's, a demonstration share without demonstrations
    with pytest.raises(ConfigError, match=re.escape("ppo.horizon: ppo settings, but algo=sac")):
        msvf_rl.compose_config(["algo=sac", "ppo.horizon=5"])
    with pytest.raises(ConfigError, match=re.escape("sac.demo_ratio=0.5 sets the demonstrations' share")):
        msvf_rl.compose_config(["algo=sac", "sac.demo_ratio=0.5"])


def test_build_env_and_actor_from_config_and_keywords():
    cfg = msvf_rl.compose_config(["vic=true", "num_envs=2"])
    env = msvf_rl.build_env(cfg)
    try:
        models = msvf_rl.build_actor(cfg, env)
        td = env.rollout(3, models.actor)
        assert td.batch_size == torch.Size([2, 3])
        assert {"action", "loc", "nominal", "residual"} <= set(td.keys())
        assert models.input_keys == ["x_hat", "pose"]
        first = td[:, 0]
        mean = models.deterministic(*(first[k] for k in models.input_keys))
        torch.testing.assert_close(mean, first["loc"])
        assert models.critic(first.clone())["state_value"].shape == (2, 1)
    finally:
        env.close()
    env = msvf_rl.build_env(task="box2d", num_envs=1, vic=False)
    try:
        models = msvf_rl.build_actor(env=env, method="linear_residual")
        assert models.actor(env.reset())["action"].shape == (1, 3)
    finally:
        env.close()
    with pytest.raises(TypeError, match="config or task"):
        msvf_rl.build_env()
    env = msvf_rl.build_env(msvf_rl.compose_config(["force_obs=true"]), num_envs=1)
    try:
        assert env.policy_keys == ("pose", "force_normalised")
    finally:
        env.close()


def test_the_readme_python_api_block_runs_as_written():
    """The README's Python API block, run as a new user pastes it (the run directory it loads
    replaced by an archived one): it must not drift from the API."""
    readme = (REPO / "README.md").read_text()
    start = readme.index("```python\nimport msvf_rl\n")
    block = readme[start + len("```python\n"):readme.index("```", start + 3)]
    run_dir = next(iter(re.findall(r'load_policy\("([^"]+)"\)', block)))
    ns: dict = {}
    try:
        exec(compile(block.replace(run_dir, str(BOX2D)), "README.md", "exec"), ns)
        td = ns["td"]
        assert td.batch_size == torch.Size([4, 50])
        torch.testing.assert_close(ns["mean"], td[:, 0]["loc"])
        assert ns["policy"].cfg.env.name == "box2d"
    finally:
        if "env" in ns:
            ns["env"].close()


@pytest.mark.timeout(900)  # ~25 s quiet
@pytest.mark.filterwarnings("error::FutureWarning")  # a user running the example sees none
def test_the_sac_td3_example_trains_both_losses():
    """examples/torchrl_sac_td3.py: TorchRL's SACLoss and TD3Loss on our env and actor, with
    gradients reaching the MSVF (the example raises otherwise) and finite losses."""
    import math

    from test_policy_modules import load_example

    example = load_example("torchrl_sac_td3")
    for name, keys in (("sac", {"loss_actor", "loss_qvalue", "loss_alpha"}), ("td3", {"loss_actor", "loss_qvalue"})):
        out = example.train(name, "box2d", frames=200, num_envs=2)
        assert set(out) == keys and all(math.isfinite(v) for v in out.values())


def test_models_deterministic_follows_the_actor_after_training_steps():
    env = msvf_rl.build_env(task="box2d", num_envs=2)
    try:
        models = msvf_rl.build_actor(env=env, method="msvf_residual", residual_zero_init=False)
        td = env.reset()
        inputs = [td[k] for k in models.input_keys]
        before = models.deterministic(*inputs)
        assert models.deterministic is models.deterministic  # no copy per call while the weights stay
        opt = torch.optim.SGD(models.actor.parameters(), lr=0.1)
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        models.actor(td.clone())["loc"].sum().backward()
        opt.step()
        after = models.deterministic(*inputs)
        assert not torch.allclose(before, after)
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            torch.testing.assert_close(after, models.actor(td.clone())["action"])
    finally:
        env.close()


def test_api_misuse_names_the_keyword_and_what_is_allowed():
    cfg = msvf_rl.compose_config(["num_envs=3"])
    with pytest.raises(ValueError, match="num_envs=3 and workers=2: workers must be >= 1 and divide num_envs"):
        msvf_rl.build_env(cfg, workers=2)
    # vic="no" was truthy (a VIC env, silently); num_envs=2.5 was truncated to 2
    with pytest.raises(ValueError, match=r"make_env\('box2d'\): vic='no' is not valid; it must be True or False"):
        msvf_rl.build_env(task="box2d", vic="no")
    with pytest.raises(ValueError, match=r"num_envs=2.5 is not valid; it must be an integer > 0"):
        msvf_rl.build_env(task="box2d", num_envs=2.5)
    env = msvf_rl.build_env(task="box2d", num_envs=1)
    try:
        with pytest.raises(TypeError, match=r"unknown make_actor keyword\(s\) \['methd'\] \(did you mean 'method'\?\)"):
            msvf_rl.build_actor(env=env, methd="msvf")
        with pytest.raises(ValueError, match="method='linear' is not valid"):
            msvf_rl.build_actor(env=env, method="linear")
        with pytest.raises(TypeError, match=r"not both \(got \['lam'\]"):
            msvf_rl.build_actor(cfg, env, lam=2.0)
        # values the config check refuses are refused from keywords too (they were accepted)
        with pytest.raises(ValueError, match=r"lam=-2.0 is not valid; it must be a finite number >= 0"):
            msvf_rl.build_actor(env=env, method="msvf_residual", lam=-2.0)
        with pytest.raises(ValueError, match=r"log_std_init=nan is not valid; it must be a finite number"):
            msvf_rl.build_actor(env=env, method="msvf_residual", log_std_init=float("nan"))
        # a config's actor with the env's action spec goes into TorchRL's SACLoss as it is
        from torchrl.modules import MLP, ValueOperator
        from torchrl.objectives import SACLoss

        models = msvf_rl.build_actor(cfg, env, spec=env.action_spec)
        q = ValueOperator(MLP(in_features=6, out_features=1, num_cells=[8]), in_keys=["pose", "action"])
        assert SACLoss(models.actor, q, num_qvalue_nets=2).target_entropy == -3
    finally:
        env.close()


def test_load_policy_matches_evaluate_build():
    loaded = msvf_rl.load_policy(BOX2D)
    assert loaded.epoch == 300 and loaded.cfg.env.name == "box2d"
    assert loaded.input_keys == ["x_hat", "pose"]
    x_hat = torch.tensor([[0.1, -0.05, 0.3]])
    pose = torch.tensor([[0.1, -0.05, 0.3]])
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    with set_exploration_type(ExplorationType.DETERMINISTIC):
        want = loaded.actor(TensorDict(x_hat=x_hat, pose=pose, batch_size=[1]))["action"]
    torch.testing.assert_close(loaded.deterministic(x_hat, pose), want)
    from msvf_rl.training.run_files import CheckpointError

    with pytest.raises(CheckpointError, match=r"epoch=7 has no snapshot .*available: \[300\]"):
        msvf_rl.load_policy(BOX2D, epoch=7)
    assert msvf_rl.load_policy(BOX2D, epoch="last").epoch == 300  # as evaluate, record and export read it


def test_nominal_and_residual_as_tensordict_modules():
    from tensordict import TensorDict

    from msvf_rl.modules import LinearNominal, find_msvf, nominal_module, residual_module

    x_hat = torch.tensor([[3.0, 0.0, 0.1], [0.01, 0.02, -0.1]])
    td = TensorDict(x_hat=x_hat, pose=torch.zeros(2, 3), batch_size=[2])
    lin = nominal_module("linear", "R2xSO2", nominal_limits=(0.5, 1.0))
    assert lin.in_keys == ["x_hat"] and lin.out_keys == ["nominal"]
    out = lin(td.clone())["nominal"]
    torch.testing.assert_close(out[0], torch.tensor([-0.5, 0.0, -0.1]))  # linear part limited to 0.5
    torch.testing.assert_close(out[1], LinearNominal("R2xSO2")(x_hat[1:])[0])
    msvf = nominal_module("msvf", "R2xSO2", in_key="x_hat", out_key="prior", steps=4)
    field = find_msvf(msvf)
    assert field.steps == 4  # the keyword reaches the MSVF
    torch.testing.assert_close(msvf(td.clone())["prior"], field(x_hat))
    res = residual_module(["pose", "x_hat"], 6, 3)
    assert res.out_keys == ["residual"] and (res(td.clone())["residual"] == 0).all()  # zero init
    td["x_hat"][0, 0] = float("nan")
    with pytest.raises(ValueError, match="1 of 2 input rows contain NaN or inf"):
        msvf(td)
    with pytest.raises(ValueError, match="unknown nominal kind 'quadratic'"):
        nominal_module("quadratic", "R2")


def test_actor_handles_an_empty_batch_and_keeps_log_probs():
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from torchrl.modules import IndependentNormal

    from msvf_rl.modules import make_actor

    actor = make_actor("msvf_residual", "R3xSO3", 6, 6, 7)
    with set_exploration_type(ExplorationType.RANDOM):
        out = actor(TensorDict(x_hat=torch.zeros(0, 6), pose=torch.zeros(0, 7), batch_size=[0]))
        assert out["action"].shape == (0, 12) and out["action_log_prob"].shape == (0,)
        td = TensorDict(x_hat=torch.randn(5, 6), pose=torch.randn(5, 7), batch_size=[5])
        out = actor(td)
    ref = IndependentNormal(out["loc"], out["scale"])
    assert torch.equal(actor.get_dist(td).log_prob(out["action"]), ref.log_prob(out["action"]))
    assert torch.equal(actor.get_dist(td).entropy(), ref.entropy())


def test_the_minibatch_bound_is_the_batch_as_trained_on():
    """A PPO minibatch over the batch was silently the whole batch. The batch is num_envs x
    horizon frames, twice that where quaternion duplication doubles it (SO(3) tasks only)."""
    from msvf_rl.training.config import ConfigError, check_minibatch

    cfg = msvf_rl.compose_config(["num_envs=10", "ppo.horizon=50", "ppo.minibatch_size=1000"])
    check_minibatch(cfg, has_quaternion=True)  # 10 x 50 x 2 = 1000
    with pytest.raises(ConfigError, match=re.escape("num_envs=10 x ppo.horizon=50 = 500 frames")):
        check_minibatch(cfg, has_quaternion=False)
    cfg.ppo.quaternion_duplication = False
    with pytest.raises(ConfigError, match="ppo.minibatch_size=1000 is larger than a PPO batch"):
        check_minibatch(cfg, has_quaternion=True)
    cfg.algo.name = "sac"  # SAC draws sac.batch_size from its replay buffer instead
    check_minibatch(cfg, has_quaternion=False)


def test_ppo_train_refuses_a_minibatch_over_the_batch_before_any_file(tmp_path):
    """The Python API's path (ppo.train on a composed config) gets the command line's check."""
    from msvf_rl.training import ppo
    from msvf_rl.training.config import ConfigError

    cfg = msvf_rl.compose_config(["num_envs=2", "ppo.horizon=10", "ppo.minibatch_size=21", "epochs=1",
                                  "eval_episodes=0", "tensorboard=false", "progress=false"])
    with pytest.raises(ConfigError, match=re.escape("num_envs=2 x ppo.horizon=10 = 20 frames")):
        ppo.train(cfg, tmp_path / "run")
    assert not (tmp_path / "run").exists()
