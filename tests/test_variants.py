"""Every thesis variant is one override away for every task and method (issue #7).

Variants: ``learn_rotation=false``, ``vic=true``, ``policy.residual_output=gains`` (with
``vic=true``), ``force_obs=true``, ``clearance=0.002``, deterministic evaluation, and the
``conf/experiment/`` entries. The configs are composed in-process with Hydra's compose API
(as ``msvf_rl.train`` composes them), then checked structurally (env + models, no training)
for the full task x variant x method matrix; one tiny training run per task x variant
exercises ``msvf_rl.training.ppo.train`` end to end.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf
from torchrl.envs.utils import ExplorationType, set_exploration_type

from msvf_rl import registry
from msvf_rl.api import compose_config
from msvf_rl.build import build_env, build_models, env_info, policy_keys
from msvf_rl.geometry import POSITION_MANIFOLD
from msvf_rl.modules.policy import ResidualPolicyMean
from msvf_rl.training.cli import CONF_DIR
from msvf_rl.training.config import ConfigError, EvaluateConfig, validate_config
from msvf_rl.training.logs import metrics_columns
from msvf_rl.training.ppo import train


TASKS = registry.BUILTIN_TASKS
METHODS = registry.METHODS
LEARNED = tuple(m for m in METHODS if registry.method(m).residual)  # methods with an MLP (can output gains)
NOMINAL = {m: registry.method(m).nominal is not None for m in METHODS}
# (linear dims, rotation dims, pose size, force size) per task
DIMS = {"box2d": (2, 1, 3, 3), "box3d": (3, 3, 7, 6), "franka_box": (3, 3, 7, 6), "franka_ubongo": (3, 3, 7, 6)}
FULL = {"box2d": "R2xSO2", "box3d": "R3xSO3", "franka_box": "R3xSO3", "franka_ubongo": "R3xSO3"}
POSITION = POSITION_MANIFOLD

# name -> (overrides, methods it applies to)
VARIANTS = {
    "baseline": ([], METHODS),
    "fixed_rotation": (["learn_rotation=false"], METHODS),
    "vic": (["vic=true"], LEARNED),
    "fixed_rotation_vic": (["learn_rotation=false", "vic=true"], LEARNED),
    "force_obs": (["force_obs=true"], LEARNED),
    "gains_only": (["vic=true", "policy.residual_output=gains"], ("linear_residual", "msvf_residual")),
    "reduced_clearance": (["clearance=0.002", "vic=true"], LEARNED),
}
TINY = [
    "num_envs=2",
    "ppo.horizon=10",
    "ppo.mini_epochs=1",
    "ppo.minibatch_size=10",
    "eval_episodes=0",
    "eval_every=1",
    "progress=false",
    "tensorboard=false",
]
EXPERIMENTS = ("baseline", "fixed_rotation", "vic", "force_obs", "gains_only", "ubongo", "reduced_clearance")


def make_cfg(*overrides: str, hydra_cfg: bool = False):
    """Composed, not validated: the tests validate themselves (some expect the error)."""
    return compose_config(overrides, return_hydra_config=hydra_cfg, validate=False)


def policy_mean(actor) -> ResidualPolicyMean:
    return next(m for m in actor.modules() if isinstance(m, ResidualPolicyMean))


def expected_layout(task: str, cfg) -> tuple[int, int, str]:
    n_lin, n_rot, _, _ = DIMS[task]
    command = n_lin + n_rot if cfg.learn_rotation else n_lin
    gains = n_lin + n_rot if cfg.vic else 0
    manifold = FULL[task] if cfg.learn_rotation else POSITION[FULL[task]]
    return command, gains, manifold


def composer_envs(env):
    while not hasattr(env, "composer_envs"):
        env = env.base_env
    return env.composer_envs


def tasks_of(env):
    return [e.task for e in composer_envs(env)]


# ----------------------------------------------------------------------------- structure
@pytest.mark.slow
@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("task", TASKS)
def test_variant_structure_every_method(task, variant):
    """Action size, manifold, observation keys of the nominal, residual and critic, and the
    loc = nominal + residual decomposition, for every method of the variant (no training)."""
    overrides, methods = VARIANTS[variant]
    env = None
    for method in methods:
        cfg = make_cfg(f"env={task}", f"policy={method}", *overrides, *TINY)
        validate_config(cfg)
        C, G, manifold = expected_layout(task, cfg)
        if env is None:  # the env depends on the variant, not on the method
            env = build_env(cfg, num_envs=2, seed=0)
            info = env_info(env)
            assert (info["command_dim"], info["gain_dim"], info["manifold"]) == (C, G, manifold)
            assert env.action_spec.shape == (2, C + G)
            td0 = env.reset()
            assert td0["x_hat"].shape == (2, C)
        _, _, pose_dim, force_dim = DIMS[task]
        keys = ("pose", "force_normalised") if cfg.force_obs else ("pose",)
        assert policy_keys(cfg) == keys

        torch.manual_seed(0)
        actor, critic, _ = build_models(cfg, info)
        mean = policy_mean(actor)
        # Who sees what: the nominal only x_hat, the MLP/residual and the critic the pose
        # (+ the normalised force with force_obs).
        expected_in = (["x_hat"] if NOMINAL[method] else []) + (list(keys) if method != "msvf" else [])
        assert list(actor.module[0][0].in_keys) == expected_in
        assert list(critic.in_keys) == list(keys)
        if method != "msvf":
            assert mean.residual.in_features == pose_dim + (force_dim if cfg.force_obs else 0)
            raw = (C if cfg.policy.residual_output == "both" else 0) + G
            assert mean.residual.out_features == raw
        else:
            assert mean.residual is None

        td = actor(td0.clone())
        for k in ("action", "loc", "scale", "nominal", "residual"):
            assert td[k].shape == (2, C + G), (method, k)
        torch.testing.assert_close(td["loc"], td["nominal"] + td["residual"], rtol=0, atol=0)
        assert (td["nominal"][:, C:] == 0).all()
        if G:
            assert (td["loc"][:, C:].abs() <= 1).all()  # tanh gain means
        if method == "linear_residual":
            # The linear field x_hat_dot = -x_hat (identity goal: the world command is -x_hat).
            torch.testing.assert_close(td["nominal"][:, :C], -td0["x_hat"], rtol=1e-5, atol=1e-6)
        # One env step with the policy's action.
        nxt = env.step(td.clone())["next"]
        assert torch.isfinite(nxt["pose"]).all() and not nxt["unstable"].any()
    env.close()


# ----------------------------------------------------------------------------- VIC
@pytest.mark.parametrize("task", TASKS)
def test_vic_gains_stay_in_range_and_kd_is_critical(task):
    """With random and extreme gain actions (and the policy's own), the stiffness the task
    uses stays in [0.5 Kp, 2 Kp] of its nominal Kp, reaches both ends, and Kd = 2 sqrt(M Kp);
    the normalised force stays in [0, 1]. Starts next to the fixture so there is contact."""
    region = {
        "box2d": ["+env.start_region.x=[0.3,0.32]", "+env.start_region.y=[0.2,0.25]", "+env.start_region.theta=[-0.05,0.05]"],
        "box3d": ["+env.start_region.x=[0.2,0.25]", "+env.start_region.y=[-0.05,0.05]", "+env.start_region.z=[0.3,0.32]",
                  "+env.start_region.rx=[-0.05,0.05]", "+env.start_region.ry=[-0.05,0.05]", "+env.start_region.rz=[-0.05,0.05]"],
    }.get(task, [])
    cfg = make_cfg(f"env={task}", "policy=msvf_residual", "vic=true", "policy.residual_zero_init=false", *region, *TINY)
    env = build_env(cfg, num_envs=2, seed=3)
    info = env_info(env)
    C, G, _ = expected_layout(task, cfg)
    assert info["gain_dim"] == G > 0
    n_lin = DIMS[task][0]
    actor, _, _ = build_models(cfg, info)
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    nominal = None  # the box tasks derive Kp / m from the task inertia at their first step
    ratios, contact = [], False
    for t in range(40):
        if t % 2:
            td = actor(td)
            action = td["action"].clone()
        else:
            action = torch.zeros(2, C + G)
            action[:, C:] = 4 * torch.randn(2, G, generator=gen)  # mostly far outside [-1, 1]
        # Push towards the fixture (down on the Franka tasks, towards the goal on the boxes).
        if task.startswith("franka"):
            action[:, :n_lin] = torch.tensor([0.0, 0.0, -1.0])
        else:
            action[:, :n_lin] = -10 * td["x_hat"][:, :n_lin]
        td["action"] = action
        td = env.step(td)["next"]
        assert not td["unstable"].any()
        assert ((td["force_normalised"] >= 0) & (td["force_normalised"] <= 1)).all()
        contact |= bool(td["force"].abs().sum() > 0)
        if nominal is None:
            nominal = [t.controller.kp_nominal.copy() for t in tasks_of(env)]
            for t_obj in tasks_of(env):
                c = t_obj.controller
                kp_ref = (np.full(6, 150.0) if task.startswith("franka")
                          else c.kp_force / np.diag(c.Lambda))  # Kp 100 N/m, 25 Nm/rad
                np.testing.assert_allclose(c.kp_nominal, kp_ref)
        for i, task_obj in enumerate(tasks_of(env)):
            c = task_obj.controller
            np.testing.assert_array_equal(c.kp_nominal, nominal[i])  # VIC never moves Kp
            r = c.kp / c.kp_nominal
            assert (r >= 0.5 - 1e-12).all() and (r <= 2.0 + 1e-12).all(), r
            np.testing.assert_allclose(c.kd, 2 * np.sqrt(c.kp), rtol=1e-12)
            if not task.startswith("franka"):
                # In force units (Kp_f = m kp, Kd_f = m kd): Kd_f = 2 sqrt(M Kp_f).
                m = np.diag(c.Lambda)
                np.testing.assert_allclose(m * c.kd, 2 * np.sqrt(m * m * c.kp), rtol=1e-12)
            ratios.append(r)
    ratios = np.concatenate(ratios)
    assert ratios.min() == pytest.approx(0.5) and ratios.max() == pytest.approx(2.0)
    assert contact, "no contact in the rollout: the force check saw only zeros"
    # vic=false: always the nominal stiffness.
    cfg0 = make_cfg(f"env={task}", "vic=false", *TINY)
    env0 = build_env(cfg0, num_envs=1, seed=0)
    td = env0.reset()
    td["action"] = torch.ones(1, env_info(env0)["command_dim"])
    env0.step(td)
    (t0,) = tasks_of(env0)
    np.testing.assert_array_equal(t0.controller.kp, t0.controller.kp_nominal)
    env.close(), env0.close()


# ----------------------------------------------------------------------------- force_obs
@pytest.mark.parametrize("method", ["linear_residual", "msvf_residual"])
@pytest.mark.parametrize("task", ["box2d", "franka_box"])
def test_force_obs_leaves_the_nominal_input_unchanged(task, method):
    cfgs = [make_cfg(f"env={task}", f"policy={method}", f"force_obs={f}", "policy.residual_zero_init=false", *TINY)
            for f in ("false", "true")]
    env = build_env(cfgs[0], num_envs=2, seed=0)
    info = env_info(env)
    td = env.reset()
    td["action"] = torch.zeros(env.action_spec.shape)
    td = env.step(td)["next"]
    actors = []
    for cfg in cfgs:
        torch.manual_seed(0)
        actors.append(build_models(cfg, info)[0])
    plain, forced = actors
    policy_mean(forced).nominal.load_state_dict(policy_mean(plain).nominal.state_dict())
    a, b = plain(td.clone()), forced(td.clone())
    assert torch.equal(a["nominal"], b["nominal"])
    # A different force changes the force_obs residual, never the nominal (nor the plain policy).
    td2 = td.clone()
    td2["force_normalised"] = torch.rand(td["force_normalised"].shape, generator=torch.Generator().manual_seed(1))
    a2, b2 = plain(td2.clone()), forced(td2.clone())
    assert torch.equal(b2["nominal"], b["nominal"]) and torch.equal(a2["loc"], a["loc"])
    assert not torch.allclose(b2["residual"], b["residual"])
    env.close()


# ----------------------------------------------------------------------------- learn_rotation
@pytest.mark.parametrize("task", TASKS)
def test_fixed_rotation_is_driven_by_the_linear_controller(task):
    """learn_rotation=false: manifold R2/R3, x_hat and command are position-only, and with a
    zero action the env's own linear controller removes the rotation error (with
    learn_rotation=true a zero action leaves it)."""
    errors = {}
    for learn in ("false", "true"):
        cfg = make_cfg(f"env={task}", f"learn_rotation={learn}", *TINY)
        env = build_env(cfg, num_envs=2, seed=1)
        info = env_info(env)
        if learn == "false":
            assert info["manifold"] == POSITION[FULL[task]] and info["command_dim"] == DIMS[task][0]
        td = env.reset()
        start = [_rot_err(t) for t in tasks_of(env)]
        for _ in range(30):
            td["action"] = torch.zeros(env.action_spec.shape)
            td = env.step(td)["next"]
        errors[learn] = (np.array(start), np.array([_rot_err(t) for t in tasks_of(env)]))
        env.close()
    start, end = errors["false"]
    assert (start > 0.03).all() and (end < 0.1 * start).all(), errors["false"]
    start, end = errors["true"]
    np.testing.assert_allclose(end, start, rtol=0.05)


def _rot_err(task_obj) -> float:
    from msvf_rl.envs.task_base import rotation_error

    return float(np.linalg.norm(rotation_error(task_obj.pose, task_obj.manifold_full)))


# ----------------------------------------------------------------------------- gains only
@pytest.mark.parametrize("method", ["linear_residual", "msvf_residual"])
@pytest.mark.parametrize("task", ["box2d", "box3d", "franka_ubongo"])
def test_gains_only_command_is_exactly_the_nominal(task, method):
    cfg = make_cfg(f"env={task}", f"policy={method}", "vic=true", "policy.residual_output=gains",
                   "policy.residual_zero_init=false", "learn_rotation=true", *TINY)
    validate_config(cfg)
    env = build_env(cfg, num_envs=2, seed=0)
    info = env_info(env)
    C, G = info["command_dim"], info["gain_dim"]
    actor, _, _ = build_models(cfg, info)
    td = env.reset()
    for _ in range(3):
        td = actor(td)
        assert torch.equal(td["loc"][:, :C], td["nominal"][:, :C])
        assert (td["residual"][:, :C] == 0).all()
        gains = td["loc"][:, C:]
        assert gains.shape == (2, G) and (gains.abs() < 1).all() and (gains != 0).any()
        td = env.step(td)["next"]
    env.close()


# ----------------------------------------------------------------------------- clearance
def _geom(model, suffix: str) -> int:
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i) or "" for i in range(model.ngeom)]
    (idx,) = [i for i, n in enumerate(names) if n.endswith(suffix)]
    return idx


def measured_clearance(physics, task: str) -> float:
    """Width of the fixture opening minus the object's width, from the compiled model."""
    m, d = physics.model.ptr, physics.data.ptr
    lo_wall, hi_wall, obj, axis = {
        "box2d": ("side_neg", "side_pos", "box/geom", 1),
        "box3d": ("wall_xneg", "wall_xpos", "box/geom", 0),
        "franka_box": ("wall_xneg", "wall_xpos", "peg", 0),
        "franka_ubongo": ("green_0_-3", "blue_0_1", "red_0_0", 0),  # the stem slot
    }[task]
    lo, hi, o = _geom(m, lo_wall), _geom(m, hi_wall), _geom(m, obj)
    gap = (d.geom_xpos[hi, axis] - m.geom_size[hi, axis]) - (d.geom_xpos[lo, axis] + m.geom_size[lo, axis])
    return float(gap - 2 * m.geom_size[o, axis])


@pytest.mark.parametrize("task", TASKS)
def test_clearance_override_reaches_the_fixture(task):
    for override, expected in (([], 0.005), (["clearance=0.002"], 0.002)):
        cfg = make_cfg(f"env={task}", *override, *TINY)
        validate_config(cfg)
        env = build_env(cfg, num_envs=1, seed=0)
        cenv = composer_envs(env)[0]
        assert measured_clearance(cenv.physics, task) == pytest.approx(expected, abs=1e-9)
        env.close()


# ----------------------------------------------------------------------------- training
def _train_cases():
    cases = []
    for j, task in enumerate(TASKS):
        for i, (variant, (_, methods)) in enumerate(VARIANTS.items()):
            cases.append((task, variant, methods[(i + j) % len(methods)]))
    return cases


@pytest.mark.slow
@pytest.mark.parametrize("task,variant,method", _train_cases())
def test_variant_trains(task, variant, method, tmp_path):
    """Two tiny PPO epochs of every task x variant (the methods rotate over the grid)."""
    overrides, _ = VARIANTS[variant]
    cfg = make_cfg(f"env={task}", f"policy={method}", *overrides, *TINY, "epochs=2", "env.max_steps=8")
    validate_config(cfg)
    row = train(cfg, tmp_path)
    assert row["epoch"] == 2 and row["frames"] == 2 * 2 * 10
    for k, v in row.items():
        if k.startswith("loss_"):
            assert math.isfinite(v), (k, v)
    assert row["episodes"] > 0  # max_steps=8 < horizon: episodes end inside each batch
    ckpt = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    C, G, manifold = expected_layout(task, cfg)
    assert (ckpt["info"]["command_dim"], ckpt["info"]["gain_dim"], ckpt["info"]["manifold"]) == (C, G, manifold)
    log_std = [v for k, v in ckpt["actor"].items() if k.endswith("log_std")]
    assert log_std[0].shape == (C + G,)
    assert (tmp_path / "policy" / "epoch_2.pt").is_file()
    # metrics.csv: the header fixed by the configuration, every column but the evaluation's
    # (eval_episodes=0) filled in every row: no key of a row is missing from the header.
    with open(tmp_path / "metrics.csv", newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    assert reader.fieldnames == metrics_columns(cfg) and len(rows) == 2
    for r in rows:
        assert [k for k, v in r.items() if v == ""] == ["eval_success", "eval_steps"], r
    saved = OmegaConf.load(tmp_path / "config.yaml")
    assert (saved.vic, saved.learn_rotation, saved.force_obs, saved.policy.residual_output) == (
        cfg.vic, cfg.learn_rotation, cfg.force_obs, cfg.policy.residual_output)
    assert saved.clearance == cfg.clearance


@pytest.mark.slow
def test_deterministic_evaluation_and_gains_plot(tmp_path):
    """``python -m msvf_rl.evaluate ... deterministic=true`` path on a vic run: the action is
    the mean, the result file is epoch_N_det.json; the gains plot of the same run."""
    from msvf_rl.training.evaluation import evaluate_run
    from msvf_rl.recording.commands import plot_gains_run
    from msvf_rl.training.config import RecordConfig

    run = tmp_path / "run"
    cfg = make_cfg("env=franka_box", "policy=msvf_residual", "vic=true", "force_obs=true", *TINY,
                   "epochs=1", "env.max_steps=6")
    train(cfg, run)
    ecfg = OmegaConf.structured(EvaluateConfig(run=str(run), episodes=4, deterministic=True, num_envs=2,
                                               tag="short"))
    ecfg.env = {"max_steps": 5}
    (res,) = evaluate_run(run, ecfg)
    assert res["deterministic"] is True and res["episodes"] == 4 and res["epoch"] == 1
    saved = json.loads((run / "eval" / "epoch_1_det_short.json").read_text())
    assert saved["success_rate"] == res["success_rate"] and saved["max_steps"] == 5
    # Deterministic: the same result again; the action equals loc.
    (again,) = evaluate_run(run, ecfg)
    assert again["mean_steps"] == res["mean_steps"]
    env = build_env(cfg, num_envs=2, seed=0)
    actor, _, _ = build_models(cfg, env_info(env))
    actor.load_state_dict(torch.load(run / "policy" / "epoch_1.pt", weights_only=False)["actor"])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = actor(env.reset())
    assert torch.equal(td["action"], td["loc"])
    env.close()
    png = plot_gains_run(run, OmegaConf.structured(RecordConfig(run=str(run), out=str(tmp_path / "gains.png"))))
    assert Path(png).is_file() and Path(png).stat().st_size > 1000


# ----------------------------------------------------------------------------- experiments
def test_experiment_entries_exist():
    names = {p.stem for p in (Path(CONF_DIR) / "experiment").glob("*.yaml")}
    assert set(EXPERIMENTS) <= names, sorted(set(EXPERIMENTS) - names)


@pytest.mark.slow
@pytest.mark.parametrize("experiment", sorted(p.stem for p in (Path(CONF_DIR) / "experiment").glob("*.yaml")))
def test_experiment_sweep_jobs_compose_and_validate(experiment):
    """``python -m msvf_rl.train -m +experiment=<name>``: every job of the sweep composes
    (Hydra's own override grammar parses the sweep params) and passes validate_config."""
    base = make_cfg(f"+experiment={experiment}", hydra_cfg=True)
    params = OmegaConf.to_container(base.hydra.sweeper.params)
    assert params, f"{experiment} has no hydra.sweeper.params"
    parsed = OverridesParser.create().parse_overrides([f"{k}={v}" for k, v in params.items()])
    choices = {o.key_or_group: list(o.sweep_string_iterator()) if o.is_sweep_override() else [o.get_value_element_as_str()]
               for o in parsed}
    assert "seed" in choices and all(s.isdigit() for s in choices["seed"]), choices
    fixed = {k: OmegaConf.select(base, k) for k in ("vic", "learn_rotation", "force_obs", "clearance", "policy.residual_output")}
    # Every job except the seed (an int, checked above); the last seed composes too.
    keys = [k for k in choices if k != "seed"]
    jobs = [dict(zip(keys, vals)) for vals in itertools.product(*(choices[k] for k in keys))]
    jobs[-1]["seed"] = choices["seed"][-1]
    for job in jobs:
        cfg = make_cfg(f"+experiment={experiment}", *(f"{k}={v}" for k, v in job.items()))
        validate_config(cfg)
        if "env" in job:
            assert cfg.env.name == job["env"]
        if "policy" in job:
            assert cfg.policy.method == job["policy"]
        for k, v in fixed.items():
            if k not in job:
                assert OmegaConf.select(cfg, k) == v, (experiment, job, k)
        if "seed" in job:
            assert cfg.seed == int(job["seed"])
        if "vic" in job:
            assert cfg.vic == (job["vic"].lower() == "true")
    expected = {
        "fixed_rotation": dict(learn_rotation=False),
        "vic": dict(vic=True),
        "force_obs": dict(force_obs=True),
        "gains_only": dict(vic=True, **{"policy.residual_output": "gains"}),
        "reduced_clearance": dict(clearance=0.002, vic=True),
        "ubongo": {"env.name": "franka_ubongo"},
    }.get(experiment, {})
    for k, v in expected.items():
        assert OmegaConf.select(base, k) == v, (experiment, k)


# ----------------------------------------------------------------------------- invalid combinations
@pytest.mark.parametrize(
    "overrides, must_contain",
    [
        (["policy=msvf", "vic=true"], ["vic=true", "'msvf'", "mlp, linear_residual or msvf_residual"]),
        (["+experiment=vic", "policy=msvf"], ["vic=true", "mlp, linear_residual or msvf_residual"]),
        (["policy=linear_residual", "policy.residual_output=gains"], ["residual_output=gains", "vic=true"]),
        (["policy=mlp", "vic=true", "policy.residual_output=gains"], ["'mlp'", "linear_residual or msvf_residual"]),
        (["+experiment=gains_only", "policy=mlp"], ["'mlp'", "linear_residual or msvf_residual"]),
        (["policy.residual_output=velocity"], ["'velocity'", "both, gains"]),
        (["clearance=0.07"], ["clearance=0.07", "(0, 0.05)"]),
        (["clearance=0"], ["clearance=0", "(0, 0.05)"]),
    ],
)
def test_invalid_variant_combinations_raise_config_error(overrides, must_contain):
    cfg = make_cfg(*overrides)
    with pytest.raises(ConfigError) as exc:
        validate_config(cfg)
    for s in must_contain:
        assert s in str(exc.value), str(exc.value)


@pytest.mark.parametrize("flag", [False, True])
def test_full_osc_override_reaches_the_franka_controller(flag):
    cfg = make_cfg("env=franka_box", "num_envs=2", f"env.full_osc={str(flag).lower()}")
    validate_config(cfg)
    env = build_env(cfg, num_envs=2, seed=0)
    try:
        assert all(t.controller.full_dynamics is flag for t in tasks_of(env))
    finally:
        env.close()
