"""The evaluation protocol (msvf_rl.training.evaluation.run_episodes): exactly the requested
episodes, failures counted at the step limit, and the same start states for every policy."""

from __future__ import annotations

import pytest
import torch

from msvf_rl.envs import make_env
from msvf_rl.training.evaluation import run_episodes

MAX_STEPS = 30
# Aligned starts just outside the slot: the nominal direction inserts in a few steps, a zero
# command never does.
NEAR = {"x": (0.2, 0.3), "y": (-0.001, 0.001), "theta": (-0.01, 0.01)}


class Recorder:
    """A policy that logs each env's start pose (step_count 0) and commands ``gain * -x_hat``."""

    def __init__(self, gain: float):
        self.gain, self.starts = gain, {}

    def __call__(self, td):
        first = td["step_count"].reshape(-1) == 0
        for i in first.nonzero().squeeze(-1).tolist():
            self.starts.setdefault(i, []).append(td["pose"][i].clone())
        td["action"] = (-self.gain * td["x_hat"]).clamp(-1.0, 1.0)
        return td


@pytest.fixture(scope="module")
def env():
    e = make_env("box2d", num_envs=4, seed=0, start_region=NEAR, max_steps=MAX_STEPS)
    yield e
    e.close()


def test_counts_failures_at_the_step_limit_and_returns_exactly_the_episodes(env):
    env.set_seed(3)
    stats = run_episodes(env, Recorder(0.0), episodes=10, deterministic=True, max_steps=MAX_STEPS)
    assert stats.episodes == 10 and len(stats.steps) == 10
    assert stats.success_rate == 0.0 and stats.steps == [MAX_STEPS] * 10 and stats.mean_steps == MAX_STEPS
    env.set_seed(3)
    good = run_episodes(env, Recorder(5.0), episodes=10, deterministic=True, max_steps=MAX_STEPS)
    assert good.success_rate == 1.0 and max(good.steps) < MAX_STEPS
    assert good.mean_steps_success == pytest.approx(sum(good.steps) / 10)
    with pytest.raises(ValueError, match="episodes=0"):
        run_episodes(env, Recorder(1.0), episodes=0, deterministic=True, max_steps=MAX_STEPS)


def test_every_policy_sees_the_same_starts(env):
    """Short and long episodes draw the same start states per env after the same seed (episodes
    that end early do not shift the later starts), so snapshots and methods are compared on
    the same 1,000 starts."""
    runs = {}
    for gain in (0.0, 5.0):  # every episode MAX_STEPS long / a few steps long
        rec = Recorder(gain)
        env.set_seed(11)
        run_episodes(env, rec, episodes=10, deterministic=True, max_steps=MAX_STEPS)
        runs[gain] = rec.starts
    quota = [3, 3, 2, 2]  # 10 episodes over 4 envs, in episode order
    for i, q in enumerate(quota):
        slow, fast = runs[0.0][i][:q], runs[5.0][i][:q]
        assert len(slow) == len(fast) == q
        for a, b in zip(slow, fast):
            assert torch.equal(a, b)
    assert not torch.equal(runs[0.0][0][0], runs[0.0][0][1])  # successive starts differ


def test_failures_end_where_the_episodes_ended():
    """failures_end summarises the last goal-frame error of the failed episodes: a policy that
    holds the box at a free point beside the slot ends every episode there, and one that aims
    into the fixture with the box tilted ends against it (the box cannot pass the wall), not at
    its aim.
    Successful episodes and a blown-up episode's non-finite state are left out."""
    from tensordict.nn import TensorDictModule

    from msvf_rl.training.evaluation import EpisodeStats

    e = make_env("box2d", num_envs=10, seed=3, max_steps=300)
    try:
        ends = {}
        for name, aim in {"free": (0.6, 0.3, 0.3), "into the fixture, tilted": (0.15, 0.10, 0.3)}.items():
            aim = torch.tensor(aim)
            hold = TensorDictModule(lambda x, aim=aim: (-3.0 * (x - aim)).clamp(-0.2, 0.2),
                                    in_keys=["x_hat"], out_keys=["action"])
            e.set_seed(3)
            stats = run_episodes(e, hold, episodes=20, deterministic=True, max_steps=300)
            assert stats.success_rate == 0.0 and stats.failures_end["episodes"] == 20
            ends[name] = stats.failures_end
    finally:
        e.close()
    free = ends["free"]
    for q in ("x_hat_p10", "x_hat_median", "x_hat_p90"):
        assert free[q] == pytest.approx([0.6, 0.3, 0.3], abs=2e-3)
    # Tilted 0.3 rad, the box cannot enter: it stops at the fixture (x 0.207-0.280 for 10-90 %
    # measured, median y 0.02: some slid to the slot's mouth and jam there), none near x = 0.15.
    blocked = ends["into the fixture, tilted"]
    assert blocked["x_hat_p10"][0] > 0.19 and blocked["x_hat_median"][2] == pytest.approx(0.3, abs=0.02)

    steps = torch.tensor([[5, 30], [30, 30], [30, -1]])
    success = torch.tensor([[True, False], [False, False], [False, False]])
    final = torch.tensor([[[9.0], [1.0]], [[2.0], [float("nan")]], [[3.0], [7.0]]])
    stats = EpisodeStats.from_rounds(steps, success, deterministic=True, max_steps=30, unstable=1, final_x_hat=final)
    assert stats.failures_end == {"episodes": 3, "x_hat_median": [2.0], "x_hat_p10": [1.2], "x_hat_p90": [2.8]}
    assert EpisodeStats.from_rounds(steps, success, deterministic=True, max_steps=30, unstable=1).failures_end is None


def _evaluate_with_a_spy(tmp_path, monkeypatch, env=None, **options):
    """``evaluate_run`` on a copy of an archived Box2D run, with the policy that reaches
    ``run_episodes`` wrapped so every step's action, mean and std are kept."""
    import shutil
    from pathlib import Path

    from omegaconf import OmegaConf

    from msvf_rl.training import evaluation
    from msvf_rl.training.config import EvaluateConfig

    src = Path(__file__).resolve().parents[1] / "docs/results/runs/box2d_baseline/msvf_residual/seed_0"
    run = tmp_path / "run"
    shutil.copytree(src, run, ignore=shutil.ignore_patterns("eval", "recordings"))
    seen = []

    def spy(env, policy, *args, **kwargs):
        def recorded(td):
            td = policy(td)
            seen.append({k: td[k].clone() for k in ("action", "loc", "scale", "pose", "step_count")})
            return td
        return run_episodes(env, recorded, *args, **kwargs)

    monkeypatch.setattr(evaluation, "run_episodes", spy)
    options.setdefault("tag", "short")  # a changed task (8 steps) writes a tagged result
    ecfg = OmegaConf.structured(EvaluateConfig(run=str(run), episodes=2, num_envs=2, **options))
    ecfg.env = {"max_steps": 8, **(env or {})}
    evaluation.evaluate_run(run, ecfg)
    assert seen
    return seen, torch.load(run / "policy" / "epoch_300.pt", weights_only=False)["actor"]


def test_evaluate_deterministic_runs_the_mean_action_and_sampled_does_not(tmp_path, monkeypatch):
    seen, _ = _evaluate_with_a_spy(tmp_path / "det", monkeypatch, deterministic=True)
    assert all(torch.equal(s["action"], s["loc"]) for s in seen)
    seen, _ = _evaluate_with_a_spy(tmp_path / "sampled", monkeypatch, deterministic=False)
    assert all(not torch.isclose(s["action"], s["loc"]).any() for s in seen)


def test_evaluate_noise_scale_and_dims_reach_the_sampled_std(tmp_path, monkeypatch):
    seen, state = _evaluate_with_a_spy(tmp_path / "half", monkeypatch, noise_scale=0.5, tag="half")
    (log_std,) = [v for k, v in state.items() if k.endswith("log_std")]
    for s in seen:
        torch.testing.assert_close(s["scale"], (0.5 * log_std.exp()).expand_as(s["scale"]))
    seen, _ = _evaluate_with_a_spy(tmp_path / "dims", monkeypatch, noise_dims=[0, 1], tag="xy")
    for s in seen:  # the std of the dimensions left out is (almost) zero, the others as trained
        torch.testing.assert_close(s["scale"][:, :2], log_std.exp()[:2].expand(s["scale"].shape[0], 2))
        assert (s["scale"][:, 2] < 1e-3 * log_std.exp()[2]).all()


def test_evaluate_start_region_reaches_the_starts_the_policy_sees(tmp_path, monkeypatch):
    """``+env.start_region.x=[-0.99,-0.9]`` (behind the Box2D slot): every episode the policy
    is evaluated on starts there, not in the training region x in [0.8, 0.99]."""
    seen, _ = _evaluate_with_a_spy(tmp_path, monkeypatch, env={"start_region": {"x": [-0.99, -0.9]}}, tag="behind")
    starts = torch.cat([s["pose"][s["step_count"].squeeze(-1) == 0] for s in seen])
    assert len(starts) >= 2
    assert ((starts[:, 0] >= -0.99) & (starts[:, 0] <= -0.9)).all(), starts[:, 0]


@pytest.mark.parametrize("tag", ["a/b", "../x", "a b", "_x", "det", "det_behind", "noise0.3", "noise2_x"])
def test_evaluate_refuses_a_tag_that_is_not_one_new_file_name(tmp_path, tag):
    """A tag with a path separator would write into another folder, and ``tag=det`` sampled
    would overwrite the mean action's result: refused before anything is built or written."""
    import shutil
    from pathlib import Path

    from omegaconf import OmegaConf

    from msvf_rl.training.config import ConfigError, EvaluateConfig
    from msvf_rl.training.evaluation import evaluate_run

    src = Path(__file__).resolve().parents[1] / "docs/results/runs/box2d_baseline/msvf_residual/seed_0"
    run = tmp_path / "run"
    shutil.copytree(src, run)
    before = sorted(p.relative_to(run) for p in run.rglob("*"))
    ecfg = OmegaConf.structured(EvaluateConfig(run=str(run), episodes=2, num_envs=2, tag=tag))
    with pytest.raises(ConfigError, match=f"tag={tag!r} is not valid"):
        evaluate_run(run, ecfg)
    assert sorted(p.relative_to(run) for p in run.rglob("*")) == before


def test_evaluate_tags_in_use_are_valid():
    from msvf_rl.training.evaluation import check_tag

    for tag in ["", "behind", "c2mm", "push", "wide_angle", "noisedims_rotation", "detail", "noise", "v1.2-b"]:
        assert check_tag(tag) == tag
