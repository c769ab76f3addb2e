"""msvf_rl.experiments without training: the learning curves' bands, the grid and ablation run
lists and their selection, and the command lines' handling of bad input. (The grid end to end,
with training, archive and restore, is tests/test_robustness.py.)"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from msvf_rl.experiments import ablation, priors
from msvf_rl.experiments.__main__ import main as experiments_main
from msvf_rl.experiments.cli import ablation_main, grid_main, offpolicy_main, priors_main
from msvf_rl.experiments.curves import curve, plot_learning_curves, pooled_success, wilson_interval
from msvf_rl.experiments.grid import GRID, expand, select, unknown_words
from msvf_rl.training.report import Run, mean_ci95, mean_ci_cell, step_limit


# ----------------------------------------------------------------------------- success bands
@pytest.mark.parametrize("successes, episodes", [(0, 100), (100, 100), (1, 1), (0, 1), (50, 100), (999, 1000)])
def test_wilson_interval_stays_in_unit_interval_and_holds_the_rate(successes, episodes):
    low, high = wilson_interval(successes, episodes)
    assert 0.0 <= low <= successes / episodes <= high <= 1.0
    assert high - low > 0.0  # never the zero-width band of a t-interval at 0/n or n/n


def test_wilson_interval_matches_the_closed_form_at_the_edges():
    z2 = 1.959963984540054 ** 2
    # k = 0: [0, z^2 / (n + z^2)]; k = n: [n / (n + z^2), 1]
    assert wilson_interval(0, 100) == pytest.approx((0.0, z2 / (100 + z2)), abs=1e-12)
    assert wilson_interval(100, 100) == pytest.approx((100 / (100 + z2), 1.0), abs=1e-12)
    assert wilson_interval(0, 100)[1] == pytest.approx(0.0370, abs=1e-4)


@pytest.mark.parametrize("successes, episodes, match", [
    (0, 0, "episodes=0 is not valid"), (5, 4, "successes=5 is not valid"), (-1, 4, "successes=-1 is not valid"),
    (1, 2.0, "episodes=2.0 is not valid"),
])
def test_wilson_interval_rejects_bad_counts(successes, episodes, match):
    with pytest.raises(ValueError, match=match):
        wilson_interval(successes, episodes)


def _result(rate, episodes=100):
    return {"success_rate": rate, "episodes": episodes, "mean_steps": 100.0 * (1.0 - rate) + 50.0}


@pytest.mark.parametrize("rates", [[0.0], [1.0], [0.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.97, 1.0, 0.99]])
def test_pooled_success_band_of_seeds_stays_in_unit_interval(rates):
    rate, low, high = pooled_success([_result(r) for r in rates])
    assert rate == pytest.approx(sum(rates) / len(rates))
    assert 0.0 <= low <= rate <= high <= 1.0


def test_pooled_success_pools_episodes_not_seed_means():
    # seeds 0.0 and 1.0, 100 episodes each: 100 of 200 episodes, a narrow band around 0.5
    # (a t-interval over the two seeds spans 0.5 +- 6.35)
    rate, low, high = pooled_success([_result(0.0), _result(1.0)])
    assert rate == 0.5 and (low, high) == pytest.approx(wilson_interval(100, 200))
    assert 0.43 < low < 0.5 < high < 0.57
    # unequal episode counts weigh each seed by its episodes
    rate, _, _ = pooled_success([_result(0.0, 100), _result(1.0, 300)])
    assert rate == 0.75


def test_pooled_success_without_episode_counts_has_no_band():
    rate, low, high = pooled_success([{"success_rate": 0.2}, {"success_rate": 0.4}])  # metrics.csv rows
    assert rate == pytest.approx(0.3) and math.isnan(low) and math.isnan(high)
    with pytest.raises(ValueError, match="at least one result"):
        pooled_success([])


def _curve_run(seed, rates):
    return Run(Path(f"/runs/msvf_residual/{seed}"), "box2d", "msvf_residual", "baseline", seed,
               evals={50 * (i + 1): _result(r) for i, r in enumerate(rates)},
               curve={50 * (i + 1): _result(r) for i, r in enumerate(rates)})


def test_learning_curve_success_band_stays_in_unit_interval_for_disagreeing_seeds(tmp_path):
    runs = [_curve_run(0, [0.0, 0.0, 1.0]), _curve_run(1, [1.0, 0.0, 1.0])]
    epochs, stats = curve(runs, "success_rate")
    assert epochs == [50, 100, 150]
    for rate, low, high in stats:
        assert 0.0 <= low <= rate <= high <= 1.0
    assert stats[0][0] == 0.5 and stats[1][2] > 0.0 and stats[2][1] < 1.0
    _, steps = curve(runs, "mean_steps")  # steps keep the t-interval over seeds
    # steps 150 and 50: sd 50 sqrt(2), t_1 12.706, ci t sd / sqrt(2)
    assert steps[0] == pytest.approx((100.0, 100.0 - 12.706 * 50.0, 100.0 + 12.706 * 50.0))
    (png,) = plot_learning_curves(runs, tmp_path)
    assert png.name == "learning_curves_baseline.png" and png.stat().st_size > 1000


# ----------------------------------------------------------------------------- run lists
def test_seed_cell_keeps_a_rate_interval_inside_zero_one():
    # two seeds that disagree: the t-interval (12.7 * 0.41) runs far outside [0, 1]
    m, ci = mean_ci95([0.166, 1.0])
    assert m - ci < 0 and m + ci > 1
    assert mean_ci_cell([0.166, 1.0], ".3f", 0.0, 1.0) == "0.583 [0.000, 1.000] (n=2)"
    # an interval inside the range keeps the symmetric form; one seed has no interval
    assert mean_ci_cell([0.95, 0.97, 0.96], ".3f", 0.0, 1.0) == "0.960 ± 0.025 (n=3)"
    assert mean_ci_cell([0.5], ".2f", 0.0, 1.0) == "0.50 (n=1)"
    # steps are bounded by the results' step limit (failures count it)
    assert step_limit([{"max_steps": 300}, {"max_steps": 400}, {"episodes": 5}]) == 400
    assert step_limit([{}]) is None
    assert mean_ci_cell([45.0, 333.0], ".1f", 0.0, 400) == "189.0 [0.0, 400.0] (n=2)"
    # a count bounded only below: only the low end is cut
    assert mean_ci_cell([25_000, 175_000], ".0f", 0.0) == "100000 [0, 1052950] (n=2)"
    assert mean_ci_cell([], ".2f") == "-" and mean_ci_cell([math.nan, None], ".2f") == "-"


def test_grid_expands_in_sitting_order_and_selects_by_words(tmp_path):
    runs = expand(GRID, tmp_path)
    assert len(runs) == 54  # 46 of the thesis' blocks, 8 of the default MSVF since #23
    assert [r.id for r in runs[:5]] == ["box2d_baseline/mlp/seed_0", "box2d_baseline/msvf/seed_0",
                                        "box2d_baseline/linear_residual/seed_0", "box2d_baseline/msvf_residual/seed_0",
                                        "box2d_baseline/mlp/seed_1"]
    chosen = select(runs, ["box2d,box3d", "msvf_residual", "vic"])
    assert [r.id for r in chosen] == [f"{e}_vic/msvf_residual/seed_{s}" for e in ("box2d", "box3d") for s in (0, 1, 2)]
    assert chosen[0].dir == tmp_path / "runs" / "box2d_vic" / "msvf_residual" / "seed_0"
    assert "vic=true" in chosen[0].overrides and chosen[0].frames_planned() == 3_000_000
    assert unknown_words(runs, ["box2d,box4d", "seed_9"]) == ["box4d", "seed_9"]
    # One quoted argument reads as the words it holds (a shell user's `--only "box2d seed_0"`).
    assert select(runs, ["box2d,box3d msvf_residual  vic"]) == chosen
    assert unknown_words(runs, ["box2d seed_9"]) == ["seed_9"]


def test_ablation_runs_seed_by_seed_with_their_arms(tmp_path):
    runs = ablation.ablation_runs(tmp_path)
    assert len(runs) == len(ablation.TASKS) * len(ablation.ARMS) * len(ablation.SEEDS) == 42
    first = runs[: len(ablation.TASKS) * len(ablation.ARMS)]
    assert {r.seed for r in first} == {0}
    assert [ablation.arm_of(r) for r in first[:len(ablation.ARMS)]] == list(ablation.ARMS)
    r = next(r for r in runs if r.id == "franka_box_msvf_thesis_limited/msvf_residual/seed_2")
    assert r.overrides[-5:] == ["eval_every=25", *ablation.THESIS_MSVF, "policy.nominal_limit=true"]
    assert r.entry.block == "ablation" and r.epochs == 150


def test_the_matched_noise_arm_starts_at_the_log_std_its_priors_scan_chose(tmp_path, monkeypatch):
    from msvf_rl.training import pretrain
    from msvf_rl.training.evaluation import EpisodeStats

    def by_id():
        return {r.id: r for r in priors.priors_runs(tmp_path)}

    rid = "franka_box_prior_dart_matched/msvf_residual/seed_1"
    assert not any("prior_dart_matched" in i and not i.startswith("franka_box_") for i in by_id())
    r = by_id()[rid]
    assert r.epochs == priors.MATCHED_EPOCHS and f"ppo.lr_actor={priors.MATCHED_LR}" in r.overrides
    assert f"policy.log_std_init={priors.LOG_STD_SLOT}" in r.overrides  # not scanned yet
    d = priors.prior_dir(tmp_path, "franka_box", 1, "dart")
    assert f"policy.nominal_init={d / 'nominal.pt'}" in r.overrides
    seen = []

    def scan(overrides, log_stds, *, success, **kw):
        seen.append((overrides, kw))
        rows = [(None, EpisodeStats(200, True, 0.99, 50.0, 50.0, 500, 0))]
        rows += [(ls, EpisodeStats(200, False, success(ls), 60.0, 60.0, 500, 0)) for ls in sorted(log_stds)[::-1]]
        kept = [ls for ls, st in rows[1:] if st.success_rate >= kw["keep"] * 0.99]
        return rows, (max(kept) if kept else None)

    monkeypatch.setattr(pretrain, "starting_noise_scan", lambda o, ls, **kw: scan(o, ls, success=lambda x: 0.5, **kw))
    with pytest.raises(RuntimeError, match="no starting log-std .* keeps >= 0.95 of the mean action's success 0.990"):
        priors.ensure_matched_noise(tmp_path, "franka_box", 1)
    assert not (d / priors.MATCHED_FILE).exists() and priors.matched_log_std(tmp_path, "franka_box", 1) is None

    monkeypatch.setattr(pretrain, "starting_noise_scan",
                        lambda o, ls, **kw: scan(o, ls, success=lambda x: 0.98 if x <= -3.5 else 0.9, **kw))
    assert priors.ensure_matched_noise(tmp_path, "franka_box", 1) == -3.5
    overrides, kw = seen[-1]
    assert kw["keep"] == priors.MATCHED_KEEP and kw["stop_at_kept"] and f"policy.nominal_init={d / 'nominal.pt'}" in overrides
    assert priors.ensure_matched_noise(tmp_path, "franka_box", 1) == -3.5 and len(seen) == 2  # read back, not rescanned
    r = by_id()[rid]
    assert "policy.log_std_init=-3.5" in r.overrides and not any(priors.LOG_STD_SLOT in o for o in r.overrides)
    assert "s1: mean action 0.990, -2 0.900, -2.5 0.900, -3 0.900, -3.5 0.980, -4 0.980 -> **-3.5**" in priors.markdown(
        priors.priors_runs(tmp_path), tmp_path)


def test_priors_runs_start_each_arm_from_its_own_seeds_prior(tmp_path):
    runs = priors.priors_runs(tmp_path)
    box3d_arms = [a for a in priors.ARMS if "box3d" in priors.ARM_TASKS.get(a, priors.TASKS)]
    assert len(runs) == sum(len(priors.ARM_TASKS.get(a, priors.TASKS)) for a in priors.ARMS) * len(priors.SEEDS)
    assert [(r.seed, r.entry.env, priors.arm_of(r)) for r in runs[:len(box3d_arms)]] == [
        (0, "box3d", a) for a in box3d_arms]
    by_id = {r.id: r for r in runs}
    fit = tmp_path / "fits" / "franka_box" / "seed_2"
    prior = by_id["franka_box_prior/msvf_residual/seed_2"].overrides
    assert f"policy.nominal_init={fit / 'nominal.pt'}" in prior and "policy.nominal_limit=true" in prior
    assert f"policy.log_std_init={priors.LOG_STD}" in prior and "policy.noise=nominal_relative" in prior
    bc = by_id["franka_box_bc_mlp/mlp/seed_2"].overrides
    assert f"policy.bc_init={fit / 'demos'}" in bc and "policy=mlp" in bc and not any("log_std" in o for o in bc)
    dart = by_id["franka_box_prior_dart/msvf_residual/seed_2"].overrides
    assert f"policy.nominal_init={fit.parent / 'seed_2_dart' / 'nominal.pt'}" in dart
    assert [o for o in dart if "nominal_init" not in o] == [o for o in prior if "nominal_init" not in o]
    cmds = priors.prior_commands(tmp_path, "franka_box", 2, "dart")
    assert f"noise={priors.DART_NOISE['franka_box']}" in cmds[0] and not any(
        "noise" in a for a in priors.prior_commands(tmp_path, "franka_box", 2)[0])
    scratch = by_id["franka_box_scratch/msvf_residual/seed_2"].overrides
    assert not any("init" in o or "log_std" in o or "noise" in o for o in scratch)


@pytest.mark.parametrize("main", [grid_main, ablation_main, offpolicy_main, priors_main])
def test_cli_rejects_an_unknown_only_word(main, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--dry-run", "--root", str(tmp_path), "--archive", str(tmp_path / "none"), "--only", "box3d,box9d"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--only: unknown word(s) ['box9d']; valid: [" in err and "'box3d'" in err


@pytest.mark.parametrize("main", [grid_main, ablation_main, offpolicy_main, priors_main])
def test_cli_rejects_a_count_that_is_not_positive(main, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--dry-run", "--root", str(tmp_path), "--archive", str(tmp_path / "none"), "--epochs", "0"])
    assert exc.value.code == 2
    assert "--epochs 0 is not valid; it must be > 0" in capsys.readouterr().err


@pytest.mark.parametrize("given, must_contain", [
    # the declared budget came later on the train command and won, silently
    ("epochs=50", "--set epochs=50: the sitting sets epochs of every run itself; use --epochs"),
    ("seed=4", "--set seed=4: the sitting sets seed of every run itself; use --only"),
    # a misspelt key, a wrong type, a value one of the selected runs refuses: each run failed in turn
    ("vicc=true", "--set vicc=true: box2d_baseline/mlp/seed_0: unknown option 'vicc' (did you mean 'vic'?)"),
    ("ppo.horizon=abc", "ppo.horizon=abc is not valid; it must be an integer"),
    ("env.full_osc=true", "box2d_baseline/mlp/seed_0: env.full_osc=true is a Franka controller option"),
])
def test_grid_checks_set_overrides_against_its_runs_before_anything_runs(given, must_contain, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        grid_main(["--dry-run", "--root", str(tmp_path), "--no-archive", "--only", "box2d", "--set", given])
    assert exc.value.code == 2
    assert must_contain in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
    assert grid_main(["--dry-run", "--root", str(tmp_path), "--no-archive", "--only", "box2d_baseline", "seed_0",
                      "--set", "ppo.horizon=50"]) == 0
    assert "ppo.horizon=50 epochs=300" in capsys.readouterr().out  # a valid one reaches the train commands


def test_experiments_module_names_its_commands(capsys):
    assert experiments_main(["train"]) == 2
    assert "python -m msvf_rl.experiments {grid,ablation,offpolicy,priors} [options]; got 'train'" in capsys.readouterr().err
    for flag in ("--help", "-h"):  # it once answered --help as an unknown command, with status 2
        assert experiments_main([flag]) == 0
        out = capsys.readouterr().out
        assert out.startswith("usage: python -m msvf_rl.experiments {grid,ablation,offpolicy,priors}")
        assert "benchmarks/prior_ablation.py" in out and "<command> --help" in out


def test_ablation_dry_run_lists_every_run_with_its_command(tmp_path, capsys):
    assert experiments_main(["ablation", "--dry-run", "--root", str(tmp_path), "--archive", str(tmp_path / "none"),
                             "--only", "box3d", "seed_1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == len(ablation.ARMS)
    assert lines[0] == ("box3d_linear_limited/linear_residual/seed_1: missing (0/150)  python -m msvf_rl.train "
                        "env=box3d policy=linear_residual seed=1 threads=1 eval_every=50 eval_every=25 "
                        "policy.nominal_limit=true")


def test_archive_keeps_what_was_added_beside_the_same_run_and_drops_it_for_a_replaced_one(tmp_path, capsys):
    from msvf_rl.experiments.archive import _carry_extras

    old, new = tmp_path / "old", tmp_path / "new"
    for d in (old, new):
        (d / "eval").mkdir(parents=True)
        (d / "config.yaml").write_text("seed: 0\n")
        (d / "git.json").write_text('{"commit": "abc"}')
    (old / "recordings").mkdir()
    (old / "recordings" / "episode.mcap").write_bytes(b"mcap")
    (old / "checkpoint.pt").write_bytes(b"ckpt")  # a finished run's archive drops its checkpoint on purpose
    _carry_extras(old, new, "run")
    assert (new / "recordings" / "episode.mcap").read_bytes() == b"mcap"
    assert not (new / "checkpoint.pt").exists()

    replaced = tmp_path / "replaced"
    (replaced / "eval").mkdir(parents=True)
    (replaced / "config.yaml").write_text("seed: 0\n")
    (replaced / "git.json").write_text('{"commit": "def"}')
    _carry_extras(old, replaced, "run")
    assert not (replaced / "recordings").exists()
    assert "dropped ['recordings']" in capsys.readouterr().out


def test_a_restored_run_keeps_the_command_that_started_it_when_resumed_here(tmp_path):
    # A run restored from the archive and resumed in a fresh working copy logs only its resume
    # command; the archive then lost the command that had started the run (session 41).
    from msvf_rl.experiments.state import train_commands

    (run,) = select(expand(GRID, tmp_path), ["box2d_baseline", "mlp", "seed_0"])
    run.dir.mkdir(parents=True)
    log = run.dir.parent / f"{run.dir.name}.log"
    start = "python -m msvf_rl.train env=box2d policy=mlp seed=0 epochs=300"
    resume = f"python -m msvf_rl.train resume={run.dir} epochs=300"
    assert train_commands(run) == []
    log.write_text(f"\n$ {sys.executable} -m msvf_rl.train env=box2d policy=mlp seed=0 epochs=300\nepoch 1\n")
    assert train_commands(run) == [start]  # a run trained here: its log
    (run.dir / "train_commands.json").write_text(json.dumps({"overrides": [], "commands": [start]}))
    log.write_text(f"\n$ {sys.executable} -m msvf_rl.train resume={run.dir} epochs=300\n")
    assert train_commands(run) == [start, resume]  # restored, then resumed here
    log.write_text(f"\n$ {sys.executable} -m msvf_rl.train env=box2d policy=mlp seed=0 epochs=300\n"
                   f"\n$ {sys.executable} -m msvf_rl.train resume={run.dir} epochs=300\n")
    assert train_commands(run) == [start, resume]  # both in the log too: each once


def test_archiving_the_same_run_again_keeps_the_commands_archived_before(tmp_path):
    # A working copy whose log and restored train_commands.json hold only a resume command wrote
    # that alone over the archive's [start, resume] (docs/results.md lost the start command).
    from msvf_rl.experiments.archive import archive_runs
    from msvf_rl.experiments.grid import Entry

    entry = Entry("box2d_baseline", "box2d", ("mlp",), (0,), 2)
    (run,) = expand([entry], tmp_path / "work")
    dest = tmp_path / "arch"
    arch = dest / "box2d_baseline" / "mlp" / "seed_0"
    for d in (run.dir, arch):
        (d / "eval").mkdir(parents=True)
        (d / "policy").mkdir()
        (d / "config.yaml").write_text("seed: 0\n")
        (d / "git.json").write_text('{"commit": "abc"}')
        (d / "policy" / "epoch_2.pt").write_bytes(b"snapshot")
        (d / "eval" / "epoch_2.json").write_text('{"success_rate": 1.0}')
    start, resume = "python -m msvf_rl.train env=box2d seed=0", "python -m msvf_rl.train resume=run"
    (arch / "train_commands.json").write_text(json.dumps({"overrides": [], "commands": [start, resume]}))
    (run.dir / "train_commands.json").write_text(json.dumps({"overrides": [], "commands": [resume]}))
    later = "python -m msvf_rl.train resume=run epochs=3"
    (run.dir.parent / "seed_0.log").write_text(f"\n$ {later}\n")
    assert archive_runs(tmp_path / "work", [run], dest) == 1
    assert json.loads((arch / "train_commands.json").read_text())["commands"] == [start, resume, later]
    # another run (another commit) in the same place gets its own commands only
    (run.dir / "git.json").write_text('{"commit": "def"}')
    assert archive_runs(tmp_path / "work", [run], dest) == 1
    assert json.loads((arch / "train_commands.json").read_text())["commands"] == [resume, later]


@pytest.mark.parametrize("algo, restored, chunks, expect", [
    ("sac", True, 0, "anew"),     # restored from the archive, which keeps no replay chunks
    ("sac", True, 3, "resume"),   # its chunks are here (restored onto the working copy that trained it)
    ("sac", False, 0, "resume"),  # trained here: not removed, its resume names the missing chunks
    ("ppo", True, 0, "resume"),   # PPO needs no replay buffer
])
def test_a_sac_run_restored_without_its_replay_buffer_trains_anew(algo, restored, chunks, expect, tmp_path,
                                                                  monkeypatch, capsys):
    # A fresh clone's off-policy sitting resumed such a run and failed: "replay lacks the transitions".
    import torch

    from msvf_rl.experiments import sweep
    from msvf_rl.training.checkpoint import CHECKPOINT_FORMAT

    run = tmp_path / "runs" / "box2d_sac" / "linear_residual" / "seed_0"
    (run / "replay").mkdir(parents=True)
    (run / "config.yaml").write_text(f"seed: 0\nalgo:\n  name: {algo}\n")
    torch.save({"format": CHECKPOINT_FORMAT, "epoch": 3}, run / "checkpoint.pt")
    if restored:
        (run / "train_commands.json").write_text(json.dumps({"overrides": [], "commands": ["python -m ..."]}))
    for n in range(1, chunks + 1):
        (run / "replay" / f"epoch_{n}.pt").write_bytes(b"chunk")
    # --dry-run (the study's listing) says what the sitting below does, and touches nothing
    from msvf_rl.experiments.cli import offpolicy_main
    assert offpolicy_main(["--dry-run", "--root", str(tmp_path), "--archive", str(tmp_path / "none"),
                           "--only", "box2d", "linear_residual", "seed_0"]) == 0
    (listed,) = capsys.readouterr().out.splitlines()
    assert listed.startswith("box2d_sac/linear_residual/seed_0: partial (3/")
    assert ("restored without its replay buffer: trains anew" in listed) == (expect == "anew")
    assert (run / "checkpoint.pt").is_file()
    calls = []
    monkeypatch.setattr(sweep, "run_logged", lambda cmd, log: calls.append(cmd))
    status = sweep.ensure_trained(run, ["env=box2d", "algo=sac"], 5)
    (cmd,) = calls
    if expect == "anew":
        assert status == "started" and not run.exists()  # the archive keeps the restored files
        assert "env=box2d" in cmd and "epochs=5" in cmd and not any(a.startswith("resume=") for a in cmd)
        assert "without its replay buffer (epochs 1-3): training it again from epoch 0" in capsys.readouterr().out
    else:
        assert status == "resumed" and f"resume={run}" in cmd and (run / "checkpoint.pt").is_file()


def test_ablation_first_snapshot_over_threshold_reads_the_untagged_results(tmp_path):
    import json
    from types import SimpleNamespace

    from msvf_rl.experiments.ablation import _first_over

    (tmp_path / "eval").mkdir()
    for epoch, rate in ((25, 0.4), (50, 0.96), (75, 0.99)):
        (tmp_path / "eval" / f"epoch_{epoch}.json").write_text(json.dumps({"success_rate": rate}))
    (tmp_path / "eval" / "epoch_25_det.json").write_text(json.dumps({"success_rate": 1.0}))  # tagged: not counted
    assert _first_over(SimpleNamespace(dir=tmp_path)) == "50"
    assert _first_over(SimpleNamespace(dir=tmp_path), threshold=0.995) == ">75"


def _fake_run(run_dir, rows, evals, quick=()):
    import csv as _csv

    (run_dir / "eval").mkdir(parents=True)
    with open(run_dir / "metrics.csv", "w", newline="") as f:
        w = _csv.DictWriter(f, fieldnames=["epoch", "frames", "collect_s", "update_s", "wall_s"])
        w.writeheader()
        w.writerows(rows)
    for e, (s, steps) in evals.items():
        (run_dir / "eval" / f"epoch_{e}.json").write_text(json.dumps({"success_rate": s, "mean_steps": steps}))
    for e, s in quick:
        (run_dir / "eval" / f"train_epoch_{e}.json").write_text(json.dumps({"success_rate": s}))


def test_offpolicy_figures_first_success_budgets_and_cost(tmp_path):
    from msvf_rl.experiments import offpolicy

    rows = [dict(epoch=e, frames=e * 1000, collect_s=1.0, update_s=3.0, wall_s=4.0 * e) for e in range(1, 301)]
    _fake_run(tmp_path, rows, {25: (0.5, 250.0), 100: (0.9, 120.0), 150: (0.96, 80.0), 300: (1.0, 60.0)})
    f = offpolicy.run_figures(tmp_path, 1000, (100_000, 300_000))
    assert f["first95_frames"] == 150_000 and f["first95_wall_min"] == pytest.approx(600 / 60)
    assert (f[100_000]["success_rate"], f[100_000]["mean_steps"]) == (0.9, 120.0)
    assert (f[300_000]["success_rate"], f[300_000]["mean_steps"]) == (1.0, 60.0)
    assert (f["collect_s_per_1k"], f["update_s_per_1k"], f["wall_s_per_1k"]) == pytest.approx((1.0, 3.0, 4.0))
    # a PPO grid run: 10,000 frames an epoch, no update_s column (update = wall - collect)
    ppo = tmp_path / "ppo"
    ppo.mkdir()
    _fake_run(ppo, [dict(epoch=e, frames=e * 10_000, collect_s=2.0, update_s="", wall_s=5.0 * e) for e in (1, 2)],
              {2: (0.97, 70.0)})
    g = offpolicy.run_figures(ppo, 10_000, (100_000, 300_000))
    assert g["first95_frames"] == 20_000 and 100_000 not in g
    # stopped during its evaluations: a snapshot passes the quick screen but has no result yet
    stopped = tmp_path / "stopped"
    (stopped / "policy").mkdir(parents=True)
    for e in (25, 50):
        (stopped / "policy" / f"epoch_{e}.pt").write_bytes(b"")
    _fake_run(stopped, rows[:50], {25: (0.2, 300.0)}, quick=[(25, 0.1), (50, 0.9)])
    h = offpolicy.run_figures(stopped, 1000, (100_000,))
    assert h["first95_frames"] is None and h["first95_pending"]
    (stopped / "eval" / "epoch_50.json").write_text(json.dumps({"success_rate": 0.9, "mean_steps": 100.0}))
    assert not offpolicy.run_figures(stopped, 1000, (100_000,))["first95_pending"]  # evaluated: not reached


def test_offpolicy_evaluates_budgets_and_screened_snapshots_until_the_first_success(tmp_path, monkeypatch):
    from msvf_rl.experiments import offpolicy

    r = offpolicy.offpolicy_runs(tmp_path)[0]
    (r.dir / "policy").mkdir(parents=True)
    for e in range(25, 301, 25):
        (r.dir / "policy" / f"epoch_{e}.pt").write_bytes(b"")
    _fake_run(r.dir, [], {}, quick=[(25, 0.3), (50, 0.9), (75, 0.95), (100, 0.99), (125, 1.0)])
    success = {50: 0.9, 75: 0.97, 100: 0.99, 300: 1.0}
    asked = []

    def fake(run_dir, epoch, episodes):
        asked.append(epoch)
        return {"success_rate": success.get(epoch, 0.0)}

    monkeypatch.setattr(offpolicy, "ensure_evaluated", fake)
    offpolicy.evaluate_offpolicy(r, 1000)
    assert asked == [100, 300, 50, 75]  # the budgets, then screened snapshots until one reaches 0.95
    # Restored from the archive (no eval/train_epoch_N.json): the screen reads metrics.csv's eval_success.
    for f in (r.dir / "eval").glob("train_epoch_*.json"):
        f.unlink()
    (r.dir / "metrics.csv").write_text("epoch,eval_success\n25,0.3\n50,\n75,0.96\n")
    asked.clear()
    offpolicy.evaluate_offpolicy(r, 1000)
    assert asked == [100, 300, 75]


def test_priors_study_records_demos_fits_the_prior_archives_and_reports_it(tmp_path, monkeypatch):
    # The real commands (python -m msvf_rl.demos, python -m msvf_rl.pretrain), a tiny fit.
    monkeypatch.setattr(priors, "FIT", ("iterations=3",))
    monkeypatch.setattr(priors, "FIT_EVAL_EPISODES", 2)
    root, archive = tmp_path / "root", tmp_path / "archive"
    report = priors.ensure_prior(root, "box2d", 0)
    assert report["task"] == "box2d" and report["iterations"] == 3
    assert report["demos"]["episodes"] == priors.DEMOS and report["nominal_alone"]["episodes"] == 2
    stamp = (root / "fits" / "box2d" / "seed_0" / "nominal.pt").stat().st_mtime_ns
    assert priors.ensure_prior(root, "box2d", 0) == report  # done once, then read back
    assert (root / "fits" / "box2d" / "seed_0" / "nominal.pt").stat().st_mtime_ns == stamp
    priors.archive_priors(root, archive)
    fresh = tmp_path / "fresh"
    priors.restore_priors(fresh, archive)
    assert priors.prior_report(fresh / "fits" / "box2d" / "seed_0") == report
    monkeypatch.setattr(priors, "TASKS", ("box2d",))
    text = priors.markdown([], fresh)
    alone = report["nominal_alone"]
    assert "| box2d | clean | 1 | " in text and f"{alone['success_rate']:.3f} (n=1)" in text


def test_priors_evaluates_report_snapshots_and_the_mean_action_where_the_target_is(tmp_path, monkeypatch):
    r = priors.priors_runs(tmp_path)[0]
    (r.dir / "policy").mkdir(parents=True)
    for e in range(5, 51, 5):
        (r.dir / "policy" / f"epoch_{e}.pt").write_bytes(b"")
    asked = []

    def fake(run_dir, epoch, episodes, deterministic=False, extra=None, tag=""):
        asked.append((epoch, deterministic, tag))
        off = extra == ["residual_command=false"]
        assert off == (tag == priors.NOMINAL_TAG)
        res = {"success_rate": 0.8 if off else 0.5 if epoch == 5 else 0.97, "mean_steps": 100.0, "episodes": episodes}
        (run_dir / "eval").mkdir(exist_ok=True)
        name = f"epoch_{epoch}{'_det' if deterministic else ''}{f'_{tag}' if tag else ''}"
        (run_dir / "eval" / f"{name}.json").write_text(json.dumps(res))
        return res

    monkeypatch.setattr(priors, "ensure_evaluated", fake)
    priors.evaluate_priors(r, 1000)
    assert priors.arm_of(r) == "prior"
    assert asked == [(5, False, ""), (10, False, ""), (10, True, ""), (10, True, "nominal"), (25, False, ""),
                     (50, False, ""), (50, True, ""), (50, True, "nominal")]
    assert priors._first_over(r, det=False) == "10" and priors._first_over(r, det=True) == "10"
    row = next(ln for ln in priors.markdown([r], tmp_path).splitlines() if ln.startswith("| prior |"))
    assert "0.500 (n=1) | 0.970 (n=1)" in row and row.endswith("| 0.800 (n=1), 0.800 (n=1) | s0: 10 | s0: 10 |")
    # The MLP arm has no nominal to switch the residual off for.
    mlp = next(x for x in priors.priors_runs(tmp_path) if priors.arm_of(x) == "bc_mlp")
    (mlp.dir / "policy").mkdir(parents=True)
    (mlp.dir / "policy" / "epoch_10.pt").write_bytes(b"")
    asked.clear()
    priors.evaluate_priors(mlp, 1000)
    assert asked == [(10, False, ""), (10, True, "")]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie (exited, not yet reaped by its parent) counts as ended.
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.is_file() and stat.read_text().split(") ")[-1].startswith("Z"))


@pytest.mark.timeout(300)
def test_a_killed_sitting_stops_the_command_it_was_running(tmp_path):
    # A sitting killed while its training ran used to leave the training running, which then
    # wrote into the run directory beside the next sitting's.
    child_pid = tmp_path / "child.pid"
    child = f"import os, time; open({str(child_pid)!r}, 'w').write(str(os.getpid())); time.sleep(3600)"
    parent = ("import sys; from pathlib import Path; from msvf_rl.experiments.sweep import run_logged; "
              f"run_logged([sys.executable, '-c', {child!r}], Path({str(tmp_path / 'log')!r}))")
    sitting = subprocess.Popen([sys.executable, "-c", parent])
    try:
        deadline = time.monotonic() + 240
        while not (child_pid.is_file() and child_pid.read_text()):
            assert sitting.poll() is None and time.monotonic() < deadline, "the command never started"
            time.sleep(0.1)
        pid = int(child_pid.read_text())
        sitting.terminate()
        assert sitting.wait(240) == 143
        while _alive(pid):
            assert time.monotonic() < deadline, f"the command (pid {pid}) outlived its sitting"
            time.sleep(0.1)
    finally:
        sitting.kill()


def test_ablation_reads_the_grid_settings_arms_from_the_grid_archive_until_it_trains_them(tmp_path):
    grid_archive = tmp_path / "grid_runs"
    for seed, (at50, at200) in enumerate(((0.90, 0.99), (0.97, 1.0))):
        d = grid_archive / "box3d_baseline" / "linear_residual" / f"seed_{seed}" / "eval"
        d.mkdir(parents=True)
        for e, s in ((50, at50), (200, at200)):
            (d / f"epoch_{e}.json").write_text(json.dumps({"success_rate": s, "mean_steps": 100.0 * (1 - s) + 50}))
    specs = ablation.ablation_runs(tmp_path / "root")
    text = ablation.markdown(specs, grid_archive)
    row = next(line for line in text.splitlines() if line.startswith("| linear_today |"))
    # The grid's 200-epoch snapshot lies beyond the ablation's 150 epochs: not a first >= 0.95.
    assert "0.935 " in row and "(n=2)" in row and row.endswith("| s0: >50, s1: 50 |")
    assert "box3d linear_today (2 seeds: 0, 1)" in text
    assert next(line for line in text.splitlines() if line.startswith("| msvf_today |")).count("| - ") == 9  # no grid run of its own
    # The ablation's own evaluated run of a seed replaces the grid's run of that seed; the other
    # seeds still come from the grid (it has seeds 0-1 of the Franka tasks, the ablation trains
    # seed 2: reading all or nothing once dropped the grid's two seeds).
    for seed, rate in ((0, 0.5), (2, 0.8)):
        own = next(r for r in specs if r.entry.name == "box3d_linear_today" and r.seed == seed)
        (own.dir / "eval").mkdir(parents=True)
        (own.dir / "eval" / "epoch_50.json").write_text(json.dumps({"success_rate": rate, "mean_steps": 300.0}))
    text = ablation.markdown(specs, grid_archive)
    row = next(line for line in text.splitlines() if line.startswith("| linear_today |"))
    assert "| 0.757 " in row and "(n=3)" in row, row  # (0.5 + 0.97 + 0.8) / 3
    assert "box3d linear_today (1 seed: 1)" in text and "(2 seeds" not in text


def test_a_study_run_whose_training_fails_still_has_its_snapshots_evaluated(tmp_path, monkeypatch):
    """A prior-arm run that diverged at epoch 48 holds snapshots @5..@45: the sitting reports the
    failure and evaluates those snapshots anyway (before, the failure skipped its evaluation, and
    every later sitting failed the same way)."""
    from msvf_rl.experiments import runner

    r, other = priors.priors_runs(tmp_path)[:2]

    def train(run_dir, overrides, epochs):
        if Path(run_dir) == r.dir:
            raise RuntimeError("command failed (1): ... the update diverged")

    evaluated = []
    monkeypatch.setattr(runner, "ensure_trained", train)
    monkeypatch.setattr(runner, "archive_runs", lambda *a, **k: 0)
    failures = runner.study_sitting([r, other], [r, other], tmp_path, tmp_path / "archive", tmp_path / "out.md",
                                    episodes=7, max_runs=None, evaluate=lambda run, n: evaluated.append((run.id, n)),
                                    markdown=lambda specs: "report")
    assert len(failures) == 1 and failures[0].startswith(f"{r.id}: command failed") and "diverged" in failures[0]
    assert evaluated == [(r.id, 7), (other.id, 7)]
    assert (tmp_path / "out.md").read_text() == "report"


def test_ablation_ranks_the_seeds_beside_the_intervals(tmp_path):
    """3 seeds of rates near the limit: the t-intervals overlap, yet every MSVF seed inserts in
    fewer steps than every linear seed; the report says both, and says which rule decides."""
    specs = ablation.ablation_runs(tmp_path / "root")
    steps = {"msvf_today": (93.6, 250.0, 390.0), "linear_today": (392.0, 395.0, 398.0),
             "linear_limited": (396.0, 398.0, 399.0), "msvf_limited": (398.5, 399.0, 399.5)}
    for r in specs:
        if r.entry.env == "franka_box" and (arm := ablation.arm_of(r)) in steps:
            (r.dir / "eval").mkdir(parents=True)
            (r.dir / "eval" / "epoch_100.json").write_text(json.dumps(
                {"success_rate": 0.5, "mean_steps": steps[arm][r.seed]}))
    text = ablation.markdown(specs, tmp_path / "no_grid")
    franka = text.split("### franka_box")[1]
    line100 = next(ln for ln in franka.splitlines() if ln.startswith("- @100:"))
    assert "no MSVF arm's steps interval is apart" in line100  # 244.5 ± 369.8 overlaps 395.0 ± 7.5
    ranks = next(ln for ln in franka.splitlines() if ln.startswith("- @100 seed ranks"))
    assert "msvf_today fewer steps than linear_today in 9 of 9 seed pairs (p = 0.05)" in ranks
    assert "msvf_limited fewer steps than linear_today in 0 of 9 seed pairs (p = 1.00)" in ranks
    assert "not the decision rule" in ranks and "- @50 seed ranks" not in franka


def test_ablation_conclusion_answers_the_issue_from_the_tables(tmp_path):
    specs = ablation.ablation_runs(tmp_path / "root")

    def write(steps):
        for r in specs:
            if r.entry.env == "box3d" and (arm := ablation.arm_of(r)) in steps:
                (r.dir / "eval").mkdir(parents=True, exist_ok=True)
                (r.dir / "eval" / "epoch_50.json").write_text(json.dumps(
                    {"success_rate": 0.9, "mean_steps": steps[arm][r.seed]}))

    # every seed ahead, intervals overlapping: no separation, and the ranks say so
    write({"msvf_limited": (120.0, 150.0, 240.0), "linear_today": (250.0, 260.0, 330.0)})
    text = ablation.markdown(specs, tmp_path / "no_grid")
    tail = text.split("### Conclusion so far (0 of 42 runs trained)")[1]
    assert "No MSVF arm separates from the best linear arm at @50 or @100 on either task" in tail
    assert "box3d @50: msvf_limited fewer steps than linear_today in 9 of 9 seed pairs (p = 0.05)" in tail
    # tight intervals apart: the verdict names the arm and says it becomes the default
    write({"msvf_limited": (120.0, 121.0, 122.0), "linear_today": (250.0, 251.0, 252.0)})
    tail = ablation.markdown(specs, tmp_path / "no_grid").split("### Conclusion so far")[1]
    assert "An MSVF arm separates from the best linear arm (intervals apart): box3d @50: msvf_limited 121.0" in tail
    assert "By the issue's rule a separating arm becomes the default. conf/policy" in tail  # one arm: no "which"
    # and the report says whether the shipped policy config already carries it out
    assert ("conf/policy/msvf_residual.yaml does not set `msvf_limited`'s options yet (policy.nominal_limit, "
            "policy.msvf.speed, policy.msvf.center, policy.msvf.lipschitz)." in tail)


def test_ablation_says_whether_the_latent_speed_collapsed_exploded_or_stayed(tmp_path):
    """The issue asks of the thesis-faithful arm whether its latent speed collapses, explodes or
    stays: the report reads the course from metrics.csv, per seed, and names which."""
    specs = ablation.ablation_runs(tmp_path / "root")
    courses = {("msvf_thesis", 0): {1: 0.7, 25: 3.0, 50: 5.0, 100: 8.0, 150: 10.0},
               ("msvf_thesis", 1): {1: 0.8, 25: 3.0, 50: 6.0, 100: 9.0, 150: 9.05},
               ("msvf_thesis_limited", 0): {1: 0.7, 25: 0.1, 50: 1e-4, 100: 1e-9, 150: 1e-11},
               ("msvf_limited_uncapped", 0): {1: 1.0, 25: 50.0, 50: 900.0, 100: 5e3, 150: float("inf")}}
    for r in specs:
        if r.entry.env == "box3d" and (c := courses.get((ablation.arm_of(r), r.seed))):
            r.dir.mkdir(parents=True)
            (r.dir / "metrics.csv").write_text("epoch,msvf_speed\n" + "".join(f"{e},{v}\n" for e, v in c.items()))
    box3d = ablation.markdown(specs, tmp_path / "no_grid").split("### box3d")[1].split("### franka_box")[0]
    line = next(ln for ln in box3d.splitlines() if ln.startswith("- `msvf_thesis` latent speed"))
    assert "0.75 -> 9.53 (mean of 2 seeds); it neither collapsed nor exploded (12.7x its start" in line
    assert "in 1 of 2 seeds" in line  # seed 1 levelled off (9.0 -> 9.05)
    assert "s0: 0.70 -> 3.00 -> 5.00 -> 8.00 -> 10.00" in line
    limited = next(ln for ln in box3d.splitlines() if ln.startswith("- `msvf_thesis_limited` latent speed"))
    assert "it collapsed (below 0.01)" in limited
    uncapped = next(ln for ln in box3d.splitlines() if ln.startswith("- `msvf_limited_uncapped` latent speed"))
    assert "it exploded (above 1000 or non-finite)" in uncapped
    assert "- `msvf_limited` latent speed" not in box3d  # no metrics: no line


# ----------------------------------------------------------------------------- the MSVF default (#23)
def test_every_grid_cell_is_labelled_with_the_msvf_its_runs_train():
    """The grid's entries pin the MSVF their archived msvf_residual runs were trained with (before
    the thesis-faithful one became the default), and label their block with it: a cell whose
    composed config has MSVF options other than the default's carries the label, every other
    cell is its plain block, so old and new default runs are never one cell."""
    from omegaconf import OmegaConf

    from msvf_rl.api import compose_config
    from msvf_rl.experiments.grid import PRE23_MSVF
    from msvf_rl.training.report import block_of, variant_of

    pre23 = ", ".join(sorted(PRE23_MSVF))
    runs = expand(GRID, Path("/nonexistent"))
    for r in runs:
        cfg = compose_config(r.overrides)
        variant = variant_of(cfg)  # the grid's own overrides are no variant: only the MSVF pin is
        assert r.block == block_of(cfg) + (" [MSVF before #23]" if variant else ""), r.id
        assert variant in ("", pre23), (r.id, variant)
    labels = {(r.entry.env, r.block) for r in runs if r.method == "msvf_residual"}
    for env in ("box2d", "box3d", "franka_box"):
        assert {(env, "baseline [MSVF before #23]"), (env, "baseline")} <= labels
    # the archived runs of the pinned cells hold what the label says: msvf: {} is MSVFNominal's defaults
    old = OmegaConf.load(Path(__file__).parents[1] / "docs/results/runs/box3d_baseline/msvf_residual/seed_0/config.yaml")
    assert OmegaConf.to_container(old.policy.msvf) == {} and variant_of(old) == pre23


def test_the_default_msvf_is_the_thesis_one_and_old_runs_load_with_their_own():
    """conf/policy/msvf_residual.yaml builds the thesis-faithful MSVF; a run trained before it
    (config ``policy.msvf: {}``) loads with MSVFNominal's defaults, as it was trained."""
    import msvf_rl
    from msvf_rl.modules.nominal import msvf_defaults
    from msvf_rl.modules.policy import find_msvf

    loaded = msvf_rl.load_policy(Path(__file__).parents[1] / "docs/results/runs/box3d_baseline/msvf_residual/seed_0")
    old = find_msvf(loaded.actor)
    assert (old.speed, old.center, old.lipschitz) == ("exp_tanh", "construction", True)
    new = find_msvf(msvf_rl.build_actor(msvf_rl.compose_config(["env=box3d"]), info=loaded.info).actor)
    assert (new.speed, new.center, new.lipschitz) == ("softplus", "penalty", False)
    # policy=msvf was not ablated: it lists MSVFNominal's defaults, the MSVF of its runs that recorded msvf: {}
    alone = msvf_rl.compose_config(["policy=msvf"]).policy.msvf
    assert dict(alone) == {"speed": "exp_tanh", "center": "construction", "lipschitz": True}
    assert all(msvf_defaults()[k] == v for k, v in alone.items())
    assert ablation.default_status(["msvf_thesis"]) == "conf/policy/msvf_residual.yaml sets `msvf_thesis`'s options."
