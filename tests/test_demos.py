"""Demonstrations: scripted demonstrators insert, the on-disk format round-trips into a TorchRL
replay buffer, MCAP recordings import, the MSVF fit lowers its error, bad input is refused."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from msvf_rl.demos import DemoError, ScriptedInsertion, demonstrator_for, load_demos, record_demos, save_demos
from msvf_rl.envs import make_env

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _record(task: str, episodes: int, seed: int = 0, noise: float = 0.0, **env_options):
    env = make_env(task, num_envs=min(episodes, 10), seed=seed, **env_options)
    try:
        base = env.base_env
        return record_demos(env, ScriptedInsertion(base.manifold, demonstrator_for(task), base.gain_dim), episodes,
                            noise=noise, generator=torch.Generator().manual_seed(seed))
    finally:
        env.close()


@pytest.mark.parametrize("task", ["box2d", "box3d"])
def test_demonstrator_lines_up_then_inserts(task):
    td, summary = _record(task, 10)
    assert summary["success_rate"] >= 0.9, summary
    # episode boundaries: steps count from 0 in every episode, one done per episode at its end
    assert int(td["episode"].max()) + 1 == summary["episodes"] == 10
    assert int(td["next", "done"].sum()) == 10
    first = td[td["step"] == 0]
    assert first.shape[0] == 10
    # "line up, then slide": the insertion-axis coordinate never goes below the clearance
    # distance while the object is still misaligned laterally by more than 2 cm
    g = demonstrator_for(task)
    pos = td["x_hat"][:, : (2 if task == "box2d" else 3)]
    lateral = torch.cat([pos[:, : g.axis], pos[:, g.axis + 1:]], dim=-1).norm(dim=-1)
    assert (pos[lateral > 0.02, g.axis] > 0.25).all()


@pytest.mark.parametrize("region", [{"x": (-0.99, -0.8)}, {"x": (-0.1, 0.1), "y": (0.75, 0.99)},
                                    {"x": (-0.1, 0.1), "y": (-0.99, -0.75)}], ids=["behind", "beside+", "beside-"])
def test_box2d_demonstrator_goes_round_the_slot_from_behind_and_beside(region):
    td, summary = _record("box2d", 10, seed=3, start_region=region)
    assert summary["success_rate"] >= 0.9, summary
    # it goes round: while the box is level with the slot's blocks (x in [-0.35, 0.25]: they span
    # x in [-0.225, 0.125], the box's half size is 0.125), it is clear of them sideways
    # (|y| > 0.5 + 0.125) unless it is sliding into the opening
    pos = td["x_hat"][:, :2]
    level = (pos[:, 0] > -0.35) & (pos[:, 0] < 0.25)
    assert level.sum() > 10  # it did pass the blocks
    assert ((pos[level, 1].abs() > 0.62) | ((pos[level, 1].abs() < 0.01) & (pos[level, 0] > -0.01))).all()


def test_several_demo_sets_load_as_one_and_must_share_the_task(tmp_path):
    sets = []
    for i, region in enumerate([{}, {"x": (-0.99, -0.8)}]):
        td, summary = _record("box2d", 2, seed=i, start_region=region or None)
        sets.append(save_demos(tmp_path / f"s{i}", td, {"task": "box2d", "manifold": "R2xSO2", **summary}))
    both, meta = load_demos(f"{sets[0]},{sets[1]}")
    assert both.shape[0] == sum(load_demos(s)[0].shape[0] for s in sets)
    assert sorted(both["episode"].unique().tolist()) == [0, 1, 2, 3] and len(meta["sets"]) == 2
    td, summary = _record("box3d", 1)
    other = save_demos(tmp_path / "b3", td, {"task": "box3d", "manifold": "R3xSO3", **summary})
    with pytest.raises(DemoError, match="of task 'box3d', not 'box2d'"):
        load_demos([sets[0], other])


def test_saved_demos_load_into_a_replay_buffer_and_refuse_overwrite(tmp_path):
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    td, summary = _record("box2d", 3)
    out = save_demos(tmp_path / "d", td, {"task": "box2d", "manifold": "R2xSO2", **summary})
    loaded, meta = load_demos(out, task="box2d", manifold="R2xSO2")
    torch.testing.assert_close(loaded["x_hat"], td["x_hat"])
    assert meta["episodes"] == 3
    rb = ReplayBuffer(storage=LazyTensorStorage(loaded.numel()))
    rb.extend(loaded)
    assert rb.sample(8)["next", "x_hat"].shape == (8, 3)
    with pytest.raises(DemoError, match="not empty"):
        save_demos(out, td, {"task": "box2d"})
    with pytest.raises(DemoError, match="of task 'box2d', not 'box3d'"):
        load_demos(out, task="box3d")
    with pytest.raises(DemoError, match="manifold 'R2xSO2', not 'R2'"):
        load_demos(out, manifold="R2")


def test_bad_demo_sets_name_the_problem(tmp_path):
    with pytest.raises(DemoError, match="no meta.json"):
        load_demos(tmp_path)
    td, summary = _record("box2d", 1)
    out = save_demos(tmp_path / "d", td, {"task": "box2d", "manifold": "R2xSO2", **summary})
    (out / "meta.json").write_text("{not json")
    with pytest.raises(DemoError, match="corrupt"):
        load_demos(out)
    empty = save_demos(tmp_path / "e", td[:0], {"task": "box2d", "manifold": "R2xSO2"})
    with pytest.raises(DemoError, match="no transitions"):
        load_demos(empty)
    (tmp_path / "x.mcap").write_bytes(b"garbage")
    with pytest.raises(DemoError, match="cannot be read"):
        load_demos(tmp_path / "x.mcap", task="box2d")
    with pytest.raises(DemoError, match="cannot be read"):
        load_demos(tmp_path / "x.mcap")


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_mcap_recording_imports_as_demonstrations(tmp_path):
    run = REPO / "docs/results/runs/box2d_baseline/msvf_residual/seed_0"
    mcap = tmp_path / "rec.mcap"
    proc = subprocess.run([sys.executable, "-m", "msvf_rl.record", f"run={run}", "episodes=2", f"out={mcap}",
                           "video=false"], cwd=REPO, env=ENV, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    td, meta = load_demos(mcap, task="box2d")
    assert meta["manifold"] == "R2xSO2" and meta["episodes"] == 2
    # record names the task in the file: no env=<task> needed, and another task is refused
    td_named, meta_named = load_demos(mcap)
    assert meta_named["task"] == "box2d" and meta_named["recorded"]["epoch"] == "300"
    torch.testing.assert_close(td_named["velocity"], td["velocity"])
    with pytest.raises(DemoError, match="is a recording of task 'box2d', not 'box3d'"):
        load_demos(mcap, task="box3d")
    assert td["step"][0] == 0 and int((td["step"] == 0).sum()) == 2
    # x_hat of consecutive steps and the executed velocity agree
    same_ep = td["episode"][1:] == td["episode"][:-1]
    dx = (td["x_hat"][1:] - td["x_hat"][:-1])[same_ep]
    torch.testing.assert_close(dx / meta["dt"], td["velocity"][:-1][same_ep], rtol=1e-3, atol=1e-3)


def test_fit_lowers_the_error_and_the_prior_initialises_training(tmp_path):
    from msvf_rl.modules import MSVFNominal, find_msvf, make_actor
    from msvf_rl.training.config import ConfigError, TrainConfig
    from msvf_rl.training.pretrain import fit_msvf, init_from_prior, prior_config, save_nominal

    td, summary = _record("box2d", 3)
    torch.manual_seed(0)
    msvf = MSVFNominal("R2xSO2", speed="min_softplus")
    fit = fit_msvf(msvf, td["x_hat"], td["command"], (0.2, 0.1), iterations=100, progress=False)
    assert fit["final_error"] < 0.9 * fit["initial_error"], fit
    ckpt = tmp_path / "nominal.pt"
    save_nominal(ckpt, msvf, task="box2d", msvf_kwargs={"speed": "min_softplus"}, limits=(0.2, 0.1), fit=fit,
                 demos="x")
    cfg = OmegaConf.structured(TrainConfig)
    cfg.policy.method = "msvf_residual"
    cfg.policy.nominal_init = str(ckpt)
    with pytest.raises(ConfigError, match="nominal_limit=true"):
        prior_config(cfg)
    cfg.policy.nominal_limit = True
    cfg.policy.freeze_nominal = True
    prior_config(cfg)
    assert dict(cfg.policy.msvf) == {"speed": "min_softplus"}
    actor = make_actor("msvf_residual", "R2xSO2", 3, 0, residual_in_dim=3, msvf_kwargs=dict(cfg.policy.msvf),
                       nominal_limits=(0.2, 0.1))
    info = {"manifold": "R2xSO2", "command_limits": (0.2, 0.1)}
    init_from_prior(cfg, actor, info)
    m = find_msvf(actor)
    for k, v in msvf.state_dict().items():
        torch.testing.assert_close(m.state_dict()[k], v)
    assert not any(p.requires_grad for p in m.parameters())
    with pytest.raises(ConfigError, match="manifold 'R2xSO2'"):
        init_from_prior(cfg, actor, {"manifold": "R3xSO3", "command_limits": (0.7, 0.7)})
    cfg.policy.msvf = {"speed": "exp_tanh"}
    with pytest.raises(ConfigError, match="differ from those the nominal checkpoint"):
        prior_config(cfg)
    # The MSVF options the policy group sets (conf/policy/msvf_residual.yaml) yield to the
    # checkpoint's; an option given on top that differs from the checkpoint's is still an error.
    from msvf_rl import compose_config
    from msvf_rl.training.config import shipped_msvf

    prior = ["policy=msvf_residual", f"policy.nominal_init={ckpt}", "policy.nominal_limit=true"]
    cfg = compose_config(prior, validate=False)
    assert dict(cfg.policy.msvf) == shipped_msvf("ppo", "msvf_residual")
    prior_config(cfg)
    assert dict(cfg.policy.msvf) == {"speed": "min_softplus"}
    cfg = compose_config(prior + ["++policy.msvf.speed=exp_tanh"], validate=False)
    with pytest.raises(ConfigError, match="differ from those the nominal checkpoint"):
        prior_config(cfg)


def test_the_relative_loss_fits_the_slow_commands_near_the_goal_better():
    from msvf_rl.modules import CommandLimit, MSVFNominal
    from msvf_rl.training.pretrain import RELATIVE_FLOOR, _scaled_error, _target_weights, fit_msvf

    td, _ = _record("box2d", 3)
    limits = (0.2, 0.1)
    limit = CommandLimit("R2xSO2", limits)
    target = limit(td["command"])
    size = _scaled_error(target, torch.zeros_like(target), limit)
    w = _target_weights(target, limit, "relative")
    torch.testing.assert_close(w.mean(), torch.tensor(1.0))
    torch.testing.assert_close(w * (size + RELATIVE_FLOOR ** 2), torch.full_like(w, float(w[0] * (size[0] + RELATIVE_FLOOR ** 2))))
    assert (_target_weights(target, limit, "scaled") == 1).all()
    with pytest.raises(ValueError, match="loss='abs' is not valid; choose one of \\['scaled', 'relative'\\]"):
        _target_weights(target, limit, "abs")
    slow = size <= size.quantile(0.25)  # the last, precise part of each demonstration

    def slow_relative_error(loss):
        torch.manual_seed(0)
        msvf = MSVFNominal("R2xSO2", speed="min_softplus", latent_gain="diagonal")
        fit = fit_msvf(msvf, td["x_hat"], td["command"], limits, iterations=300, lr=1e-2, progress=False, loss=loss)
        assert fit["loss"] == loss
        with torch.no_grad():
            err = _scaled_error(limit(msvf(td["x_hat"])), target, limit)
        return float((err[slow] / (size[slow] + RELATIVE_FLOOR ** 2)).mean()), fit["final_error"]

    (rel_slow, rel_all), (sc_slow, sc_all) = slow_relative_error("relative"), slow_relative_error("scaled")
    assert rel_slow < 0.9 * sc_slow, (rel_slow, sc_slow)  # measured: 6.78 against 8.42
    assert sc_all <= rel_all  # what each loss trades: the scaled loss fits the fast approach better


def test_behaviour_cloning_lowers_the_mean_error_and_a_rewritten_prior_is_reread(tmp_path):
    from msvf_rl.modules import MSVFNominal, make_actor
    from msvf_rl.training.config import ConfigError
    from msvf_rl.training.pretrain import behaviour_clone, load_nominal, save_nominal

    td, _ = _record("box2d", 3)
    info = {"manifold": "R2xSO2", "command_limits": (0.2, 0.1)}
    torch.manual_seed(0)
    actor = make_actor("mlp", "R2xSO2", 3, 0, residual_in_dim=3)
    before = behaviour_clone(actor, td, info, iterations=0)["bc_error"]
    after = behaviour_clone(actor, td, info, iterations=300)["bc_error"]
    assert after < 0.5 * before, (before, after)
    with pytest.raises(ConfigError, match=r"have no \['pose'\]"):
        behaviour_clone(actor, td.exclude("pose"), info, iterations=1)

    ckpt = tmp_path / "nominal.pt"
    for speed in ("min_softplus", "exp_tanh"):  # same path, new contents: the cache must not serve the old one
        save_nominal(ckpt, MSVFNominal("R2xSO2", speed=speed), task="box2d", msvf_kwargs={"speed": speed},
                     limits=(0.2, 0.1), fit={}, demos="x")
        assert load_nominal(ckpt)["msvf_kwargs"] == {"speed": speed}
    load_nominal(ckpt)["msvf_kwargs"]["speed"] = "mutated"  # a caller's edit must not reach the next reader
    assert load_nominal(ckpt)["msvf_kwargs"] == {"speed": "exp_tanh"}


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_noisy_demonstrations_record_the_demonstrators_correction_off_its_path():
    """noise: the executed action is the demonstrator's command plus noise of that std, the
    recorded command is the demonstrator's command of the state visited (the label to fit),
    and the states spread off the clean path; noise 0 records the action as the command."""
    g = demonstrator_for("box3d")
    demo = ScriptedInsertion("R3xSO3", g)
    clean, _ = _record("box3d", 4)
    assert torch.equal(clean["action"], clean["command"])
    noisy, summary = _record("box3d", 4, noise=0.05)
    assert summary["noise"] == 0.05  # success is not asked: box3d's 2 mm tolerance rarely holds at 0.05
    command, _ = demo(noisy["x_hat"])
    assert torch.allclose(noisy["command"], command, atol=1e-6)
    eps = noisy["action"] - noisy["command"]
    assert eps.std().item() == pytest.approx(0.05, rel=0.1) and abs(eps.mean().item()) < 0.01
    # the same starts (the seed's), then off the clean path
    start = lambda td, ep: td["x_hat"][(td["episode"] == ep) & (td["step"] == 0)]  # noqa: E731
    at = lambda td, ep, k: td["x_hat"][(td["episode"] == ep) & (td["step"] == k)]  # noqa: E731
    assert torch.equal(start(noisy, 0), start(clean, 0))
    assert (at(noisy, 0, 20) - at(clean, 0, 20)).abs().max() > 1e-3
    with pytest.raises(DemoError, match="noise=-1"):
        _record("box3d", 1, noise=-1.0)


def test_demos_cli_writes_nothing_on_bad_input(tmp_path):
    def run(*args):
        return subprocess.run([sys.executable, "-m", "msvf_rl.demos", *args], cwd=tmp_path, env=ENV,
                              capture_output=True, text=True, timeout=300)

    bad = run("env=box9", f"out={tmp_path / 'a'}")
    assert bad.returncode == 2 and "env='box9' is not valid" in bad.stderr
    typo = run("env=box2d", "episods=3", f"out={tmp_path / 'a'}")
    assert typo.returncode == 2 and "unknown option 'episods'" in typo.stderr
    strict = run("env=box2d", "episodes=2", "min_success=1.01", f"out={tmp_path / 'a'}")
    assert strict.returncode == 2 and "below min_success" in strict.stderr
    noisy = run("env=box2d", "noise=-0.1", f"out={tmp_path / 'a'}")
    assert noisy.returncode == 2 and "noise=-0.1 is not valid" in noisy.stderr
    typed = run("env=box2d", "episodes=x", f"out={tmp_path / 'a'}")  # OmegaConf's line named no key
    assert typed.returncode == 2 and "episodes=x is not valid; it must be an integer" in typed.stderr
    assert not (tmp_path / "a").exists() and sorted(p.name for p in tmp_path.iterdir()) == []
    ok = run("env=box2d", "episodes=2", f"out={tmp_path / 'a'}")
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert json.loads((tmp_path / "a" / "meta.json").read_text())["episodes"] == 2


def test_a_diverging_fit_stops_with_a_clear_error_and_writes_nothing(tmp_path, monkeypatch):
    from msvf_rl.training.pretrain import regress

    w = torch.nn.Parameter(torch.ones(2))
    calls = []

    def loss_of(idx):
        calls.append(1)
        return (w.sum() * (float("nan") if len(calls) == 4 else 1.0)) ** 2

    with pytest.raises(FloatingPointError, match="non-finite loss at iteration 3 of 10 \\(lr=0.1\\)"):
        regress([w], loss_of, 5, iterations=10, lr=0.1)
    assert len(calls) == 4 and torch.isfinite(w).all()  # stopped there, before a NaN step
    # With its progress bar it says nothing but the bar (float() of the loss once warned); the
    # bar shows on a terminal only, so stderr plays one here.
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        w2 = torch.nn.Parameter(torch.ones(2))
        regress([w2], lambda idx: (w2 ** 2).sum(), 5, iterations=60, lr=0.1, desc="fit")
    assert float(w2.detach().abs().max()) < 1.0
    # The command line: one error line, no checkpoint (lr 1e9 drives the MSVF fit to inf/NaN).
    td, summary = _record("box2d", 2)
    demos = save_demos(tmp_path / "d", td, {"task": "box2d", "manifold": "R2xSO2", **summary})
    out = tmp_path / "n.pt"
    proc = subprocess.run([sys.executable, "-m", "msvf_rl.pretrain", f"demos={demos}", "lr=1e9", "iterations=400",
                           "eval_episodes=0", f"out={out}", "progress=false", "+policy.msvf.lipschitz=false"],
                          capture_output=True, text=True, env=ENV, cwd=REPO, timeout=900)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "msvf_rl.pretrain: error: the regression diverged" in proc.stderr and "nothing written" in proc.stderr
    assert not out.exists() and not out.with_suffix(".json").exists()
    # A misspelt MSVF option: the one check train's config uses, before any fitting.
    proc = subprocess.run([sys.executable, "-m", "msvf_rl.pretrain", f"demos={demos}", f"out={out}",
                           "+policy.msvf.stepz=4"], capture_output=True, text=True, env=ENV, cwd=REPO, timeout=900)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "policy.msvf.stepz is not an MSVF option (did you mean 'steps'?)" in proc.stderr.strip().splitlines()[-1]
    assert not out.exists()
    # An existing checkpoint (runs may name it as policy.nominal_init) is kept unless overwrite=true.
    out.write_bytes(b"a fit that runs start from")
    fit = [sys.executable, "-m", "msvf_rl.pretrain", f"demos={demos}", f"out={out}", "iterations=5",
           "eval_episodes=0", "progress=false"]
    proc = subprocess.run(fit, capture_output=True, text=True, env=ENV, cwd=REPO, timeout=900)
    assert proc.returncode == 2 and (f"out={out} already holds a nominal checkpoint; give another out= or "
                                     "overwrite=true") in proc.stderr
    assert out.read_bytes() == b"a fit that runs start from"
    # (with the default progress=true: stderr is a pipe here, where the bar's carriage-return
    # updates once piled up into one long line, so it stays off)
    proc = subprocess.run([a for a in fit if a != "progress=false"] + ["overwrite=true"], capture_output=True,
                          text=True, env=ENV, cwd=REPO, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "\r" not in proc.stderr and "fit MSVF" not in proc.stderr, proc.stderr[-2000:]
    assert f"transitions of 2 demonstrations ({summary['success_rate'] * 2:.0f} inserted)" in proc.stdout
    assert out.read_bytes() != b"a fit that runs start from" and out.with_suffix(".json").is_file()
    # the next command, with the setting the prior was fitted in (a train without it is refused)
    hint = proc.stdout.strip().splitlines()[-1]
    assert hint.startswith("msvf_rl.pretrain: train from it: python -m msvf_rl.train env=box2d policy=msvf_residual")
    assert hint.endswith(f"policy.nominal_limit=true policy.nominal_init={out}")
    # out=<name>.json was overwritten by the fit's own report (<name>.json beside the checkpoint)
    proc = subprocess.run([*fit[:4], f"out={tmp_path / 'fit.json'}", *fit[5:]], capture_output=True, text=True,
                          env=ENV, cwd=REPO, timeout=900)
    assert proc.returncode == 2 and proc.stderr.strip().splitlines()[-1] == (
        f"msvf_rl.pretrain: error: out={tmp_path / 'fit.json'} is not valid; it must end in .pt (the checkpoint; "
        "the fit's report is written beside it as fit.json)")
    assert not (tmp_path / "fit.json").exists()
    # vic demonstrations: the nominal alone cannot be run in their env, said before the fit, not after it
    td, summary = _record("box2d", 2, vic=True)
    vic_demos = save_demos(tmp_path / "dv", td, {"task": "box2d", "manifold": "R2xSO2", "env_options": {"vic": True},
                                                 **summary})
    proc = subprocess.run([*fit[:3], f"demos={vic_demos}", f"out={tmp_path / 'v.pt'}", "iterations=5", "progress=false"],
                          capture_output=True, text=True, env=ENV, cwd=REPO, timeout=900)
    assert proc.returncode == 2 and "recorded with vic=true" in proc.stderr and "eval_episodes=0" in proc.stderr
    assert "fitted to" not in proc.stdout and not (tmp_path / "v.pt").exists()


def test_the_starting_noise_scan_runs_each_log_std_and_stops_at_the_largest_kept(monkeypatch):
    """The scan builds the epoch-0 actor at each candidate log-std (read back from the actor the
    evaluation is handed) and, stopping at the first kept, never runs the smaller ones."""
    from msvf_rl.training import evaluation
    from msvf_rl.training.pretrain import starting_noise_scan

    ran = []

    def fake_run_episodes(env, actor, episodes, deterministic, max_steps, progress=None):
        log_std = next(p for n, p in actor.named_parameters() if n.endswith("log_std"))
        ls = None if deterministic else round(float(log_std[0].detach()), 3)
        ran.append(ls)
        rate = 0.9 if ls is None else (0.88 if ls <= -3.0 else 0.5)
        return evaluation.EpisodeStats(episodes, deterministic, rate, 100.0, 100.0, max_steps, 0)

    monkeypatch.setattr(evaluation, "run_episodes", fake_run_episodes)
    rows, chosen = starting_noise_scan(["env=box2d", "policy=linear_residual"], [-4, -2, -3, -1], episodes=4,
                                       num_envs=2, keep=0.95, stop_at_kept=True)
    assert ran == [None, -1.0, -2.0, -3.0] and chosen == -3.0  # 0.88 >= 0.95 * 0.9; -4 never ran
    assert [ls for ls, _ in rows] == ran
    ran.clear()
    rows, chosen = starting_noise_scan(["env=box2d", "policy=linear_residual"], [-1, -4], episodes=4, num_envs=2,
                                       keep=0.99)
    assert ran == [None, -1.0, -4.0] and chosen is None  # 0.88 < 0.99 * 0.9: none kept
    with pytest.raises(ValueError, match=r"log-stds \[nan\]"):
        starting_noise_scan(["env=box2d"], [float("nan")], keep=0.9)
    with pytest.raises(ValueError, match="stop_at_kept needs keep"):
        starting_noise_scan(["env=box2d"], [-1], stop_at_kept=True)
