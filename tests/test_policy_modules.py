"""Actor/critic composition, impedance head, error handling and reuse in a plain TorchRL pipeline."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from msvf_rl import registry
from msvf_rl.export import policy_mean
from msvf_rl.modules import (ImpedanceHead, LinearNominal, MLPResidual, MSVFNominal, find_msvf,
                             make_actor, make_critic, reset_noise_reference, scale_action_std,
                             switch_off_residual_command)

# (manifold, command_dim, pose_dim): full rotation and fixed-rotation (learn_rotation=False) modes
SETUPS = [("R2xSO2", 3, 3), ("R3xSO3", 6, 7), ("R2", 2, 3), ("R3", 3, 7)]
METHODS = list(registry.METHODS)


def make_td(manifold_dim: int, pose_dim: int, batch=(8,), force_dim: int | None = None) -> TensorDict:
    td = TensorDict({"x_hat": torch.rand(*batch, manifold_dim) * 2 - 1,
                     "pose": torch.randn(*batch, pose_dim)}, batch)
    if force_dim:
        td["force_normalised"] = torch.rand(*batch, force_dim)
    return td


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("manifold,command_dim,pose_dim", SETUPS)
def test_actor_keys_shapes_and_decomposition(method, manifold, command_dim, pose_dim):
    gain_dim = 0 if method == "msvf" else command_dim
    actor = make_actor(method, manifold, command_dim, gain_dim, residual_in_dim=pose_dim)
    td = actor(make_td(command_dim, pose_dim))
    action_dim = command_dim + gain_dim
    for key in ("action", "loc", "scale", "nominal", "residual"):
        assert td[key].shape == (8, action_dim), key
    assert td["action_log_prob"].shape == (8,) and torch.isfinite(td["action_log_prob"]).all()
    torch.testing.assert_close(td["loc"], td["nominal"] + td["residual"], rtol=0, atol=0)
    torch.testing.assert_close(td["scale"], torch.full((8, action_dim), math.exp(-0.5)))
    gains = td["loc"][:, command_dim:]
    assert (gains.abs() <= 1).all()
    if method in ("linear_residual", "msvf_residual"):
        # zero-initialised residual: training starts from the nominal policy, mid-range gains
        torch.testing.assert_close(td["residual"], torch.zeros_like(td["residual"]))
    if method == "linear_residual":
        torch.testing.assert_close(td["nominal"][:, :command_dim], -td["x_hat"], atol=1e-5, rtol=1e-5)
    assert (find_msvf(actor) is not None) == method.startswith("msvf")


def test_deterministic_action_is_mean_and_batch_dims():
    actor = make_actor("msvf_residual", "R3xSO3", 6, 6, residual_in_dim=7)
    td = make_td(6, 7, batch=(4, 5))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = actor(td.clone())
    torch.testing.assert_close(out["action"], out["loc"])
    assert out["action"].shape == (4, 5, 12)
    with set_exploration_type(ExplorationType.RANDOM):
        out = actor(td.clone())
    assert not torch.allclose(out["action"], out["loc"])


def test_scale_action_std_narrows_the_samples_around_the_same_mean():
    torch.manual_seed(0)
    actor = make_actor("msvf_residual", "R2xSO2", 3, 3, residual_in_dim=3)
    td = make_td(3, 3, batch=(4000,))
    with set_exploration_type(ExplorationType.RANDOM):
        before = actor(td.clone())
        scale_action_std(actor, 0.1)
        after = actor(td.clone())
    torch.testing.assert_close(after["loc"], before["loc"])
    torch.testing.assert_close(after["scale"], 0.1 * before["scale"])
    spread = lambda out: (out["action"] - out["loc"]).std(0)  # noqa: E731
    torch.testing.assert_close(spread(after) / spread(before), torch.full((6,), 0.1), atol=0.01, rtol=0)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match=f"std factor {bad!r} is not valid; it must be a finite number > 0"):
            scale_action_std(actor, bad)
    with pytest.raises(ValueError, match="0 StateIndependentScale modules"):
        scale_action_std(MLPResidual(3, 3), 0.5)
    per_dim = [1.0, 2.0, 1.0, 1.0, 1.0, 1e-6]
    scale_action_std(actor, per_dim)  # one factor per action dimension
    torch.testing.assert_close(actor(td.clone())["scale"][0], 0.1 * before["scale"][0] * torch.tensor(per_dim))
    with pytest.raises(ValueError, match="2 std factors for 6 action dimensions; give 1 or 6"):
        scale_action_std(actor, [1.0, 2.0])
    with pytest.raises(ValueError, match="std factor 0.0 is not valid"):
        scale_action_std(actor, [1.0] * 5 + [0.0])


def test_switch_off_residual_command_leaves_the_nominal_and_the_gains():
    torch.manual_seed(0)
    actor = make_actor("msvf_residual", "R2xSO2", 3, 3, residual_in_dim=3, residual_zero_init=False,
                       nominal_limits=(0.2, 0.5))
    td = make_td(3, 3)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        before = actor(td.clone())
        switch_off_residual_command(actor)
        after = actor(td.clone())
    assert before["residual"][:, :3].abs().min() > 0  # the residual did move the command
    torch.testing.assert_close(after["loc"][:, :3], before["nominal"][:, :3])  # the limited nominal alone
    torch.testing.assert_close(after["loc"][:, 3:], before["loc"][:, 3:])  # the gains are the residual's still
    torch.testing.assert_close(after["action"], after["loc"])
    for method, kw, match in (("mlp", {}, "has no nominal"), ("msvf", {}, "has no residual"),
                              ("linear_residual", {"residual_output": "gains"}, "outputs gains only")):
        other = make_actor(method, "R2xSO2", 3, 0 if method == "msvf" else 3, residual_in_dim=3, **kw)
        with pytest.raises(ValueError, match=f"residual_command=false needs a nominal \\+ residual policy.*{match}"):
            switch_off_residual_command(other)


def test_residual_reads_several_keys_and_nominal_reads_x_hat():
    actor = make_actor("msvf_residual", "R2xSO2", 3, 3, residual_in_dim=6,
                       residual_keys=("pose", "force_normalised"), residual_zero_init=False)
    td = make_td(3, 3, force_dim=3)
    out = actor(td.clone())
    # the nominal does not see the force, the residual does
    td2 = td.clone()
    td2["force_normalised"] = torch.rand(8, 3)
    out2 = actor(td2)
    torch.testing.assert_close(out["nominal"], out2["nominal"])
    assert not torch.allclose(out["residual"], out2["residual"])
    msvf = find_msvf(actor)
    torch.testing.assert_close(out["nominal"][:, :3], msvf(td["x_hat"]))


def test_gains_only_mode_and_lambda():
    actor = make_actor("linear_residual", "R2xSO2", 3, 3, residual_in_dim=3,
                       residual_output="gains", residual_zero_init=False)
    out = actor(make_td(3, 3))
    # the velocity command is the nominal's alone; the residual only sets gains
    torch.testing.assert_close(out["loc"][:, :3], -out["x_hat"])
    torch.testing.assert_close(out["residual"][:, :3], torch.zeros(8, 3))
    assert (out["residual"][:, 3:].abs() <= 1).all() and out["residual"][:, 3:].abs().sum() > 0

    td = make_td(3, 3)
    torch.manual_seed(0)
    a1 = make_actor("linear_residual", "R2xSO2", 3, 3, residual_in_dim=3, residual_zero_init=False)
    torch.manual_seed(0)
    a2 = make_actor("linear_residual", "R2xSO2", 3, 3, residual_in_dim=3, residual_zero_init=False, lam=2.0)
    r1, r2 = a1(td.clone())["residual"], a2(td.clone())["residual"]
    torch.testing.assert_close(r2[:, :3], 2 * r1[:, :3])  # lambda scales the command...
    torch.testing.assert_close(r2[:, 3:], r1[:, 3:])  # ...not the gains


def test_impedance_head_and_residual_zero_init():
    head = ImpedanceHead(3, 3)
    cmd, gains = head(torch.tensor([[1.0, 2.0, 3.0, -50.0, 0.0, 50.0]]))
    torch.testing.assert_close(cmd, torch.tensor([[1.0, 2.0, 3.0]]))
    assert gains[0, 0] == pytest.approx(-1.0) and gains[0, 1] == 0 and gains[0, 2] == pytest.approx(1.0)
    res = MLPResidual(4, 5)
    assert (res(torch.randn(3, 4)) == 0).all()
    assert MLPResidual(4, 5, zero_init=False)(torch.randn(3, 4)).abs().sum() > 0


def test_critic_reads_every_in_key():
    critic = make_critic(["pose", "force_normalised"], 10)
    td = critic(make_td(6, 7, force_dim=3))
    assert td["state_value"].shape == (8, 1)
    for key in ("pose", "force_normalised"):  # the value depends on each input, per sample
        other = td.clone()
        other[key] = other[key] + 1.0
        changed = (critic(other)["state_value"] - td["state_value"]).abs().squeeze(-1)
        assert (changed > 0).all(), key


@pytest.mark.parametrize("kwargs,match", [
    (dict(method="msvf", gain_dim=3), "learned network to output the gains"),
    (dict(method="mlp", residual_output="gains"), "linear_residual"),
    (dict(method="msvf", residual_output="gains", gain_dim=0), "linear_residual"),
    (dict(method="linear_residual", residual_output="gains", gain_dim=0), "gain_dim=0"),
    (dict(method="ppo"), "valid"),
    (dict(residual_output="velocity"), "valid"),
    (dict(command_dim=6), "tangent dim 3"),
    (dict(manifold="SE3"), "valid"),
])
def test_invalid_combinations_raise(kwargs, match):
    args = dict(method="msvf_residual", manifold="R2xSO2", command_dim=3, gain_dim=3, residual_in_dim=3)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        make_actor(**args)


def test_bad_inputs_raise():
    actor = make_actor("msvf_residual", "R3xSO3", 6, 6, residual_in_dim=7)
    td = make_td(6, 6)  # pose with 6 instead of 7 features
    with pytest.raises(ValueError, match="expected 7 .*got shape \\(8, 6\\)"):
        actor(td)
    td = make_td(6, 7)
    td["x_hat"][2, 0] = float("nan")
    with pytest.raises(ValueError, match="1 of 8 input rows contain NaN"):
        actor(td)
    td = make_td(6, 7)
    td["pose"][[0, 3, 5], 1] = float("nan")
    with pytest.raises(ValueError, match="3 of 8 input rows contain NaN"):
        actor(td)
    with pytest.raises(ValueError, match="expected 2"):
        LinearNominal("R2")(torch.zeros(3, 3))
    # One x_hat beside a batch of poses: nominal + residual would broadcast to 8 actions silently.
    mean = policy_mean(actor)
    with pytest.raises(ValueError, match=r"batch shapes differ \(x_hat \(1, 6\), pose \(8, 7\)\)"):
        mean(td["x_hat"][:1], td["pose"])
    # A float64 pipeline's input was torch's "expected m1 and m2 to have the same dtype".
    td = make_td(6, 7)
    td["x_hat"], td["pose"] = td["x_hat"].double(), td["pose"].double()
    with pytest.raises(ValueError, match=r"MSVFNominal\(R3xSO3\) x_hat: got a torch.float64 input, but the module's "
                                         r"parameters are torch.float32: .*module.to\(torch.float64\)"):
        actor(td)
    actor.double()  # the way out the message names
    assert actor(td)["action"].dtype == torch.float64


def test_find_msvf_on_plain_modules():
    assert find_msvf(MLPResidual(3, 3)) is None
    m = MSVFNominal("R2")
    assert find_msvf(torch.nn.Sequential(m)) is m


def load_example(name: str):
    """examples/<name>.py as a module (the examples are scripts, not a package)."""
    path = Path(__file__).resolve().parents[1] / "examples" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.timeout(900)  # ~10 s quiet; far above for a loaded machine
@pytest.mark.parametrize("method", ["msvf_residual", "mlp"])
def test_reuse_in_plain_torchrl_ppo(method):
    """TorchRL's PendulumEnv + Collector + GAE + ClipPPOLoss with our actor and critic."""
    example = load_example("torchrl_pendulum_ppo")
    out = example.main(iterations=2, frames_per_batch=100, method=method, verbose=False)
    assert len(out["history"]) == 2
    assert all(math.isfinite(h["loss"]) for h in out["history"])
    assert out["param_change"] > 0


@pytest.mark.parametrize("manifold,command_dim,pose_dim", SETUPS)
def test_command_limit_is_the_envs_clip_and_differentiable(manifold, command_dim, pose_dim):
    """CommandLimit equals the env's numpy clip_by_norm on each part, and its gradient is
    finite, also at the zero command."""
    import numpy as np

    from msvf_rl.control import clip_by_norm
    from msvf_rl.modules import CommandLimit

    limits = (0.2, 0.1)
    lim = CommandLimit(manifold, limits)
    nl = lim.n_lin
    v = torch.randn(200, command_dim, dtype=torch.float64) * torch.logspace(-3, 1, 200, dtype=torch.float64)[:, None]
    v[0] = 0.0
    v.requires_grad_(True)
    out = lim(v)
    for row_in, row_out in zip(v.detach().numpy(), out.detach().numpy()):
        want = [clip_by_norm(row_in[:nl], limits[0])] + ([clip_by_norm(row_in[nl:], limits[1])] if command_dim > nl else [])
        np.testing.assert_allclose(row_out, np.concatenate(want), rtol=1e-12, atol=1e-15)
    out.sum().backward()
    assert torch.isfinite(v.grad).all()
    with pytest.raises(ValueError, match="limits"):
        CommandLimit(manifold, (0.0, 0.1))


@pytest.mark.parametrize("method", ["linear_residual", "msvf_residual"])
def test_limited_nominal_is_what_is_recorded_and_summed(method):
    actor = make_actor(method, "R2xSO2", 3, 0, residual_in_dim=3, nominal_limits=(0.2, 0.1),
                       residual_zero_init=False)
    td = make_td(3, 3, batch=(64,))
    td["x_hat"] = td["x_hat"] * 5  # far from the goal: the unlimited nominal exceeds the limits
    out = actor(td)
    nominal = out["nominal"]
    assert (nominal[:, :2].norm(dim=-1) <= 0.2 + 1e-6).all() and (nominal[:, 2:].abs() <= 0.1 + 1e-6).all()
    assert (nominal[:, :2].norm(dim=-1) > 0.2 - 1e-6).any()  # the limit was reached, not just obeyed
    torch.testing.assert_close(out["loc"], nominal + out["residual"], rtol=0, atol=0)
    with pytest.raises(ValueError, match="no nominal"):
        make_actor("mlp", "R2xSO2", 3, 0, residual_in_dim=3, nominal_limits=(0.2, 0.1))


def test_prior_diagnostics_tell_a_gain_from_a_field():
    from msvf_rl.modules import prior_diagnostics

    # seeded, and a fifth of the points placed inside the limits on purpose: with 500 uniform
    # points alone, about one in five draws had none inside and the fraction was exactly 1
    x = torch.rand(500, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
    x[:100] *= torch.tensor([0.1, 0.1, 0.05])  # |x_pos| <= 0.14 < 0.2, |theta| <= 0.05 < 0.1
    lin = make_actor("linear_residual", "R2xSO2", 3, 0, residual_in_dim=3)
    d = prior_diagnostics(lin, x, limits=(0.2, 0.1))
    # -x_hat exceeds 0.2 / 0.1 exactly where |x_pos| > 0.2 or |theta| > 0.1
    outside = (x[:, :2].norm(dim=-1) > 0.2) | (x[:, 2].abs() > 0.1)
    assert not outside[:100].any() and outside[100:].float().mean() > 0.95
    assert set(d) == {"prior_over_limit"}
    assert d["prior_over_limit"] == pytest.approx(float(outside.float().mean()))
    torch.manual_seed(0)
    msvf_actor = make_actor("msvf_residual", "R2xSO2", 3, 0, residual_in_dim=3)
    m = find_msvf(msvf_actor)
    with torch.no_grad():  # a pure gain: H = 0, speed constant s -> field = -s x / sqrt(|x|^2 + 1)
        for layer in m.h_layers:
            layer.weight.zero_()
            layer.bias.zero_()
        m.speed_net[-1].weight.zero_()
        m.speed_net[-1].bias.fill_(0.5)
    d = prior_diagnostics(msvf_actor, x, limits=(0.2, 0.1), max_points=100)
    assert d["msvf_speed"] == pytest.approx(math.exp(math.tanh(0.5)), rel=1e-5)
    assert d["msvf_angle_deg"] < 1e-2
    expected_gain = (math.exp(math.tanh(0.5)) / (x[::5].norm(dim=-1) ** 2 + 1).sqrt()).median()
    assert d["msvf_gain"] == pytest.approx(float(expected_gain), rel=1e-4)
    assert prior_diagnostics(make_actor("mlp", "R2xSO2", 3, 0, residual_in_dim=3), x, (0.2, 0.1)) == {}


@pytest.mark.parametrize("manifold,command_dim,pose_dim", SETUPS)
def test_nominal_relative_noise_shrinks_with_the_priors_command(manifold, command_dim, pose_dim):
    """noise=nominal_relative: per command part the std is exp(log_std) * clamp(|prior command
    part| / limit, floor, 1), so at the goal (x_hat = 0, a zero command) it is floor times the
    learned one, far away (the command at its limit) the learned one; the gains keep the learned
    std. The samples follow that std and the log-probability is the one of that Normal."""
    from msvf_rl.modules import CommandLimit

    torch.manual_seed(0)
    limits, floor, log_std = (0.2, 0.1), 0.05, -1.0
    kw = dict(residual_in_dim=pose_dim, nominal_limits=limits, log_std_init=log_std)
    actor = make_actor("linear_residual", manifold, command_dim, command_dim, noise="nominal_relative",
                       noise_limits=limits, noise_floor=floor, **kw)
    td = make_td(command_dim, pose_dim, batch=(3,))
    td["x_hat"][0] = 0.0  # at the goal
    td["x_hat"][1] = td["x_hat"][1] * 1e3  # far away: both parts at their limits
    td["x_hat"][2] = 0.05  # near: a command below the limits, above the floor
    out = actor(td.clone())
    sigma = math.exp(log_std)
    scale, nominal = out["scale"], out["nominal"]
    torch.testing.assert_close(scale[0, :command_dim], torch.full((command_dim,), sigma * floor))
    torch.testing.assert_close(scale[1, :command_dim], torch.full((command_dim,), sigma))
    torch.testing.assert_close(scale[:, command_dim:], torch.full((3, command_dim), sigma))  # the gains
    n_lin = CommandLimit(manifold, limits).n_lin
    near = nominal[2, :n_lin].norm() / limits[0]
    assert floor < near < 1
    torch.testing.assert_close(scale[2, :n_lin], (sigma * near).expand(n_lin))
    dist = torch.distributions.Normal(out["loc"], scale)
    torch.testing.assert_close(out["action_log_prob"], dist.log_prob(out["action"]).sum(-1))

    # The sampled spread follows the scale: 4000 draws at the goal and far away.
    big = make_td(command_dim, pose_dim, batch=(4000,))
    big["x_hat"][:2000] = 0.0
    big["x_hat"][2000:] *= 1e3
    with set_exploration_type(ExplorationType.RANDOM):
        s = actor(big)
    spread = (s["action"] - s["loc"])[:, :command_dim]
    torch.testing.assert_close(spread[:2000].std(0), torch.full((command_dim,), sigma * floor), rtol=0.08, atol=0)
    torch.testing.assert_close(spread[2000:].std(0), torch.full((command_dim,), sigma), rtol=0.08, atol=0)


@pytest.mark.parametrize("manifold,command_dim,pose_dim", SETUPS[:2])
def test_nominal_relative_noise_follows_the_prior_not_the_trained_nominal(manifold, command_dim, pose_dim):
    """The std's reference is the nominal as built or as reset after loading a prior, kept in
    the actor's state: training the nominal changes the mean, not the std (PPO recomputes the
    log-probability of collected actions after the nominal moved); no gradient reaches the
    nominal through the std; a loaded actor has the same std."""
    torch.manual_seed(0)
    limits = (0.2, 0.1)
    kw = dict(residual_in_dim=pose_dim, nominal_limits=limits, noise="nominal_relative", noise_limits=limits)
    actor = make_actor("msvf_residual", manifold, command_dim, 0, **kw)
    msvf = find_msvf(actor)
    x = make_td(command_dim, pose_dim, batch=(16,))
    x["x_hat"] = x["x_hat"] * 0.1  # near the goal: the factor is between floor and 1
    with set_exploration_type(ExplorationType.RANDOM):
        out = actor(x.clone())
    before = out["scale"].detach().clone()
    assert (before[:, 0] < math.exp(-0.5)).all()

    grads = torch.autograd.grad(out["scale"].sum(), list(msvf.parameters()), allow_unused=True)
    assert all(g is None for g in grads)
    grads = torch.autograd.grad(torch.distributions.Normal(out["loc"], out["scale"]).log_prob(out["action"].detach())
                                .sum(), list(msvf.parameters()), allow_unused=True)
    assert any(g is not None and g.abs().sum() > 0 for g in grads)  # through the mean
    (g_scale,) = torch.autograd.grad(out["scale"].sum(), [actor.module[0][1].module.log_std])
    assert g_scale.abs().sum() > 0

    with torch.no_grad():  # "training" moves the nominal
        for p in msvf.parameters():
            p.mul_(3.0).add_(0.1)
    moved = actor(x.clone())
    assert not torch.allclose(moved["nominal"], out["nominal"])
    torch.testing.assert_close(moved["scale"], before)
    reset_noise_reference(actor)  # as init_from_prior does after loading a fitted nominal
    reset = actor(x.clone())["scale"]
    assert not torch.allclose(reset, before)

    twin = make_actor("msvf_residual", manifold, command_dim, 0, **kw)
    twin.load_state_dict(actor.state_dict())
    torch.testing.assert_close(twin(x.clone())["scale"], reset)
    assert find_msvf(twin) is twin.module[0][0].module.nominal  # the reference is no second MSVF
    assert sum(isinstance(m, MSVFNominal) for m in twin.modules()) == 1

    before = actor(x.clone())["scale"]
    scale_action_std(actor, 0.5)  # the learned std still answers scale_action_std
    torch.testing.assert_close(actor(x.clone())["scale"], 0.5 * before)


def test_nominal_relative_noise_needs_a_nominal_and_valid_settings():
    with pytest.raises(ValueError, match="policy.noise=nominal_relative .*policy='mlp' has no nominal"):
        make_actor("mlp", "R2xSO2", 3, 0, residual_in_dim=3, noise="nominal_relative", noise_limits=(0.2, 0.1))
    with pytest.raises(ValueError, match="policy.noise.*'gaussian'.*constant.*nominal_relative"):
        make_actor("msvf_residual", "R2xSO2", 3, 0, residual_in_dim=3, noise="gaussian")
    with pytest.raises(ValueError, match="needs noise_limits"):
        make_actor("msvf_residual", "R2xSO2", 3, 0, residual_in_dim=3, noise="nominal_relative")
    for bad in (0.0, -0.1, 1.5):
        with pytest.raises(ValueError, match=f"policy.noise_floor={bad!r} is not valid; it must be in \\(0, 1\\]"):
            make_actor("msvf_residual", "R2xSO2", 3, 0, residual_in_dim=3, noise="nominal_relative",
                       noise_limits=(0.2, 0.1), noise_floor=bad)
