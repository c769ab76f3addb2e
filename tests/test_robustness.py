"""Robustness tests and the reproduction pipeline: the mid-episode push task option, evaluation
under start-region/push overrides, and the reproduction grid (msvf_rl.experiments, run as
benchmarks/reproduce.py) end to end on a tiny grid."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import torch
import pytest
from omegaconf import OmegaConf
from torchrl.envs.utils import step_mdp

from msvf_rl import experiments
from msvf_rl.envs import make_env
from msvf_rl.envs.registry import make_composer_env
from msvf_rl.training.config import ConfigError, EvaluateConfig

REPO = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- the push option
def _velocity_jumps(task_name, push, steps=5, **kw):
    """Per control step: the object's task velocity after before_step minus before it (zero
    command, so only the push can change it there)."""
    env = make_composer_env(task_name, seed=0, push=push, **kw)
    env.reset()
    t, ph = env.task, env.physics
    m, d = ph.model.ptr, ph.data.ptr
    a = np.zeros(t.action_dim)
    jumps = []
    for _ in range(steps):
        t.controller.update_dynamics()  # the Franka twist uses the control step's Jacobian
        v0 = t.controller.task_velocity().copy()
        t.before_step(ph, a, env.random_state)
        jumps.append(t.controller.task_velocity() - v0)
        for _ in range(t._n_sub):
            t.before_substep(ph, a, env.random_state)
            mujoco.mj_step(m, d)
            t.after_substep(ph, env.random_state)
        mujoco.mj_forward(m, d)
        t.after_step(ph, env.random_state)
    return np.array(jumps)


@pytest.mark.parametrize("task_name, dv, kw", [
    ("box2d", [0.1, 0.5, 0.3], {}),
    # a tilted start: the ball joint's qvel is in the box frame, the push in the world frame
    ("box3d", [0.1, 0.5, -0.2, 0.3, -0.1, 0.2], {"start_region": {"rx": (0.6, 0.6), "rz": (-0.4, -0.4)}}),
    ("franka_box", [0.0, 0.3, 0.0, 0.0, 0.0, 0.2], {}),  # joint space: J dq = dv
])
def test_push_changes_object_velocity_by_the_stated_amount_at_the_stated_step(task_name, dv, kw):
    jumps = _velocity_jumps(task_name, {"step": 3, "impulse": dv}, **kw)
    np.testing.assert_allclose(jumps[3], dv, atol=1e-9)
    np.testing.assert_allclose(np.delete(jumps, 3, axis=0), 0.0, atol=1e-9)


@pytest.mark.parametrize("task_name, region, dv", [
    ("box2d", {"x": (0.8, 0.8), "y": (0.0, 0.0), "theta": (0.0, 0.0)}, [0.0, 0.5, 0.2]),
    ("box3d", {k: (0.0, 0.0) for k in ("x", "y", "rx", "ry", "rz")} | {"z": (0.8, 0.8)},
     [0.5, 0.5, 0.0, 0.2, 0.2, 0.2]),
])
def test_pushed_linear_nominal_box_still_converges_in_free_space(task_name, region, dv):
    # clearance 4 cm: the box never touches the fixture, so the nominal field alone must
    # absorb the push and still reach the goal.
    results = {}
    for name, push in (("free", None), ("pushed", {"step": 5, "impulse": dv})):
        env = make_env(task_name, num_envs=1, seed=0, start_region=region, push=push, clearance=0.04)
        td = env.reset()
        ys, forces, success_at = [], [], None
        for k in range(env.max_steps):
            td["action"] = -td["x_hat"]  # the linear nominal field
            td = env.step(td)
            ys.append(abs(td["next", "pose"][0, 1].item()))
            forces.append(td["next", "force"].abs().max().item())
            if td["next", "success"].item():
                success_at = k + 1
                break
            td = step_mdp(td)
        results[name] = (success_at, max(ys), max(forces))
    free, pushed = results["free"], results["pushed"]
    assert free[0] is not None and pushed[0] is not None, results
    assert free[1] < 1e-6 and pushed[1] > 0.01, results  # the push moved the box sideways ...
    assert pushed[2] == 0.0, results  # ... in free space (no contact at all) ...
    assert pushed[0] <= free[0] + 10, results  # ... and it still converged to the goal


@pytest.mark.parametrize("push, match", [
    ({"step": 3, "impulse": [0.0, 1.0]}, "3 finite numbers"),
    ({"step": -1, "impulse": [0.0, 0.0, 0.0]}, "integer >= 0"),
    ({"impulse": [0.0, 0.0, 0.0]}, "push must be"),
])
def test_bad_push_is_a_clear_value_error(push, match):
    with pytest.raises(ValueError, match=match):
        make_composer_env("box2d", push=push)


# ----------------------------------------------------------------------------- reproduce.py
TINY = ["--only", "box2d", "--epochs", "2", "--num-envs", "4", "--set", "ppo.horizon=25",
        "ppo.mini_epochs=1", "ppo.minibatch_size=50", "eval_episodes=4", "tensorboard=false", "--episodes", "10"]


# Under `pytest -n 2 --dist loadgroup` (README) the module's tests stay on one worker, so the
# tiny grid (minutes) is trained once.
pytestmark = pytest.mark.xdist_group("tiny_grid")


@pytest.fixture(scope="module")
def tiny_grid(tmp_path_factory):
    """One sitting of the tiny grid: trains the first box2d run, evaluates it (+ robustness)."""
    base = tmp_path_factory.mktemp("reproduce")
    root, docs = base / "grid", base / "docs" / "results.md"
    proc = subprocess.run(
        [sys.executable, "benchmarks/reproduce.py", "--root", str(root), "--docs", str(docs), *TINY, "--max-runs", "1",
         "--robustness"],
        cwd=REPO, capture_output=True, text=True, timeout=1800, env={**os.environ, "OMP_NUM_THREADS": "1"})  # ~100 s quiet
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return root, docs


def _main(*argv) -> str:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert experiments.grid_main(list(argv)) == 0
    return buf.getvalue()


@pytest.mark.slow
def test_reproduce_end_to_end_on_a_tiny_grid(tiny_grid):
    root, docs = tiny_grid
    run = root / "runs" / "box2d_baseline" / "mlp" / "seed_0"
    ev = run / "eval"
    for name in ("epoch_2", "epoch_2_behind", "epoch_2_wide_angle", "epoch_2_push"):
        res = json.loads((ev / f"{name}.json").read_text())
        assert res["episodes"] == 10 and res["command"].startswith("python -m msvf_rl.evaluate")
    assert json.loads((ev / "epoch_2_behind.json").read_text())["start_region"] == {"x": [-0.99, -0.8]}
    det = json.loads((ev / "epoch_2_det.json").read_text())
    assert det["deterministic"] is True and "deterministic=true" in det["command"] and det["episodes"] == 10
    assert json.loads((ev / "epoch_2_push.json").read_text())["push"] == {"step": 25, "impulse": [0.0, 0.5, 0.0]}
    grid = json.loads((root / "grid.json").read_text())
    assert grid["runs"]["box2d_baseline/mlp/seed_0"]["state"] == "done"
    assert len(grid["runs"]) == 1 and len(grid["sittings"]) == 1

    md = docs.read_text()
    assert "Grid state: 1 of 54 runs finished, 0 partial, 53 missing" in md
    assert "@2 [thesis 61.92 ± 3.55]" in md  # box2d mlp steps, beside thesis table 5.1
    assert "Brackets: the thesis' mean ± confidence interval over 15 seeds at epoch 300" in md  # what they are
    assert "| msvf | - [thesis 169.41 ± 85.72] |" in md  # a grid cell without a run
    assert "### vic: Success rate" in md  # declared blocks appear even with nothing finished
    # the thesis entries' msvf_residual (pinned to the MSVF before #23) is a row beside the default's
    assert "| msvf_residual | - [thesis 51.82 ± 0.80] |" in md
    assert "| msvf_residual [MSVF before #23] | - [thesis 51.82 ± 0.80] |" in md
    assert (docs.parent / "results" / "learning_curves_baseline.png").stat().st_size > 1000
    assert "](results/learning_curves_baseline.png)" in md
    robust = next(ln for ln in md.splitlines() if ln.startswith("| baseline | mlp |") and "(n=1)" in ln)
    assert robust.count("(n=1)") == 5  # training starts, behind, wide_angle, push, det
    assert "- `det`: the mean action (`deterministic=true`) from the training starts; `deterministic=true`" in md
    assert f"| {run} | box2d | mlp | baseline | 0 | 200 |" in md  # env steps: 2 x 4 envs x 25
    assert "- train: `python -m msvf_rl.train env=box2d policy=mlp seed=0 threads=1 eval_every=50 num_envs=4" in md
    assert "+env.push.step=25 +env.push.impulse=[0.0,0.5,0.0] tag=push`" in md
    assert "## Method ordering" in md and "Fewer than two methods evaluated on any task yet." in md
    assert "- msvf_residual on box2d: no evaluated run yet (target success >= 0.95)." in md
    assert "## Differences from the thesis' setup" in md

    # A sitting running beside this one (disjoint --only) wrote its own entry meanwhile:
    # updates are read-modify-write under a lock, so the next sitting keeps it.
    grid["runs"]["other_sitting/run"] = {"state": "partial"}
    (root / "grid.json").write_text(json.dumps(grid))

    # A second sitting skips what is finished: no new training or evaluation command.
    logs = {p: p.read_text() for p in run.parent.glob("seed_0*.log")}
    _main("--root", str(root), "--docs", str(docs), *TINY, "--max-runs", "0", "--robustness")
    assert {p: p.read_text() for p in logs} == logs
    grid = json.loads((root / "grid.json").read_text())
    assert grid["runs"]["other_sitting/run"] == {"state": "partial"} and len(grid["sittings"]) == 2
    # --dry-run: the state of every run and the commands that would run next.
    out = _main("--dry-run", "--root", str(root), *TINY)
    assert "box2d_baseline/mlp/seed_0" in out.split("\n")[0] and "done" in out.split("\n")[0]
    assert "evaluated 1/1 snapshots" in out
    assert "box2d_baseline/msvf/seed_0" in out and "missing" in out
    assert "18 runs selected: 1 done, 0 partial, 17 missing" in out
    out = _main("--dry-run", "--root", str(root), "--only", "box2d_baseline", "mlp", "seed_0",
                "--epochs", "3")
    assert "partial 2 epochs" in out and f"resume={run} epochs=3" in out


@pytest.mark.slow
def test_evaluate_start_region_override_writes_tagged_json(tiny_grid):
    from msvf_rl.training.evaluation import evaluate_run

    run = tiny_grid[0] / "runs" / "box2d_baseline" / "mlp" / "seed_0"
    ecfg = OmegaConf.merge(OmegaConf.structured(EvaluateConfig), {
        "run": str(run), "episodes": 4, "epoch": 2, "tag": "far", "env": {"start_region": {"x": [-0.99, -0.9]}}})
    (res,) = evaluate_run(run, ecfg)
    saved = json.loads((run / "eval" / "epoch_2_far.json").read_text())
    assert saved == res and saved["tag"] == "far" and saved["start_region"] == {"x": [-0.99, -0.9]}
    assert saved["episodes"] == 4 and saved["push"] is None
    bad = OmegaConf.merge(ecfg, {"tag": "bad", "env": {"push": {"step": 5, "impulse": [1.0]}}})
    with pytest.raises(ConfigError, match="3 finite numbers"):
        evaluate_run(run, bad)
    assert not (run / "eval" / "epoch_2_bad.json").exists()


@pytest.mark.slow
def test_evaluate_noise_scale_writes_its_own_result_and_rejects_bad_values(tiny_grid):
    from msvf_rl.training.evaluation import evaluate_run

    run = tiny_grid[0] / "runs" / "box2d_baseline" / "mlp" / "seed_0"
    plain = json.loads((run / "eval" / "epoch_2.json").read_text())
    ecfg = OmegaConf.merge(OmegaConf.structured(EvaluateConfig),
                           {"run": str(run), "episodes": 4, "epoch": 2, "noise_scale": 0.5})
    (res,) = evaluate_run(run, ecfg)
    assert json.loads((run / "eval" / "epoch_2_noise0.5.json").read_text()) == res
    assert res["noise_scale"] == 0.5 and res["deterministic"] is False
    assert json.loads((run / "eval" / "epoch_2.json").read_text()) == plain  # the plain result is kept
    for bad, match in ((0.0, "noise_scale=0.0 is not valid"), (float("nan"), "noise_scale=nan is not valid")):
        with pytest.raises(ConfigError, match=match):
            evaluate_run(run, OmegaConf.merge(ecfg, {"noise_scale": bad}))
    with pytest.raises(ConfigError, match="noise_scale=0.5 has no effect with deterministic=true"):
        evaluate_run(run, OmegaConf.merge(ecfg, {"deterministic": True}))
    dims = OmegaConf.merge(ecfg, {"noise_scale": 1.0, "noise_dims": [0, 1], "tag": "xy"})
    (res,) = evaluate_run(run, dims)
    assert json.loads((run / "eval" / "epoch_2_xy.json").read_text())["noise_dims"] == [0, 1]
    written = sorted((run / "eval").iterdir())
    for bad, match in (({"tag": ""}, r"noise_dims=\[0, 1\] needs deterministic=false and a tag"),
                       ({"noise_dims": [3]}, r"noise_dims=\[3\] is not valid; give action dimensions in 0..2")):
        with pytest.raises(ConfigError, match=match):
            evaluate_run(run, OmegaConf.merge(dims, bad))
    # A stress test (another step limit, start region or clearance) without a tag once wrote over
    # the policy's own epoch_2.json, which the reports read.
    plain_cfg = OmegaConf.merge(ecfg, {"noise_scale": 1.0})
    for bad, match in (({"env": {"max_steps": 50}}, "env.max_steps changes the task the policy is evaluated on"),
                       ({"clearance": 0.002}, "clearance changes the task .* give a tag=<name>"),
                       ({"env": {"max_steps": 0}, "tag": "short"}, "env.max_steps=0 is not valid; it must be > 0")):
        with pytest.raises(ConfigError, match=match):
            evaluate_run(run, OmegaConf.merge(plain_cfg, bad))
    assert sorted((run / "eval").iterdir()) == written  # rejected calls write nothing
    assert json.loads((run / "eval" / "epoch_2.json").read_text()) == plain


@pytest.mark.slow
def test_evaluate_with_the_residual_command_off_writes_its_own_result(tiny_grid, tmp_path):
    from msvf_rl.training.evaluation import evaluate_run

    # The priors study's box3d scratch run (archived): an MSVF + residual trained 50 epochs.
    src = REPO / "docs" / "results" / "priors" / "box3d_scratch" / "msvf_residual" / "seed_0"
    run = tmp_path / "run"
    (run / "policy").mkdir(parents=True)
    shutil.copy(src / "config.yaml", run / "config.yaml")
    snap = max((src / "policy").glob("epoch_*.pt"), key=lambda p: int(p.stem.split("_")[1]))  # the archive keeps the last
    shutil.copy(snap, run / "policy" / snap.name)
    ecfg = OmegaConf.merge(OmegaConf.structured(EvaluateConfig),
                           {"run": str(run), "episodes": 10, "num_envs": 10, "epoch": "last", "deterministic": True})
    (plain,) = evaluate_run(run, ecfg)
    (off,) = evaluate_run(run, OmegaConf.merge(ecfg, {"residual_command": False, "tag": "nominal"}))
    assert plain["residual_command"] is True and off["residual_command"] is False
    assert json.loads((run / "eval" / f"{snap.stem}_det_nominal.json").read_text()) == off
    assert json.loads((run / "eval" / f"{snap.stem}_det.json").read_text()) == plain  # kept
    # The same starts, another policy: the residual moves this one's mean action.
    assert (off["mean_steps"], off["success_rate"]) != (plain["mean_steps"], plain["success_rate"])
    written = sorted((run / "eval").iterdir())
    with pytest.raises(ConfigError, match="residual_command=false needs a tag=<name>"):
        evaluate_run(run, OmegaConf.merge(ecfg, {"residual_command": False}))
    mlp = tiny_grid[0] / "runs" / "box2d_baseline" / "mlp" / "seed_0"
    mlp_written = sorted((mlp / "eval").iterdir())
    with pytest.raises(ConfigError, match="needs a nominal \\+ residual policy; this one has no nominal"):
        evaluate_run(mlp, OmegaConf.merge(OmegaConf.structured(EvaluateConfig),
                                          {"run": str(mlp), "episodes": 4, "epoch": 2,
                                           "residual_command": False, "tag": "nominal"}))
    assert sorted((run / "eval").iterdir()) == written and sorted((mlp / "eval").iterdir()) == mlp_written


# ----------------------------------------------------------------------------- method ordering
def _run(method, seed, steps_by_epoch, env="box2d"):
    from msvf_rl.training.report import Run
    return Run(Path(f"/runs/{method}/{seed}"), env, method, "baseline", seed,
               evals={e: {"mean_steps": s, "success_rate": 1.0} for e, s in steps_by_epoch.items()})


def test_ordering_ranks_methods_and_compares_with_thesis():
    from msvf_rl.training.report import ordering_markdown
    runs = [_run("msvf_residual", s, {50: 90 + s, 300: 52 + 0.1 * s}) for s in range(3)]
    runs += [_run("mlp", s, {50: 120 + s, 300: 62 + 0.1 * s}) for s in range(3)]
    runs += [_run("linear_residual", 0, {50: 100, 300: 64})]
    rows = [ln for ln in ordering_markdown(runs).splitlines() if ln.startswith("| baseline")]
    assert len(rows) == 2
    at50, at300 = rows
    # Thesis table 5.1, Box2D: msvf_residual 51.82 < mlp 61.92 < linear_residual 63.25.
    assert "msvf_residual 91.0 (n=3) < linear_residual 100.0 (n=1) < mlp 121.0 (n=3)" in at50
    assert at50.endswith("| no |")
    assert "| 300 | msvf_residual 52.1 (n=3) < mlp 62.1 (n=3) < linear_residual 64.0 (n=1)" in at300
    assert at300.endswith("| yes |")


def test_ordering_ranks_methods_at_one_budget():
    from msvf_rl.training.report import ordering_markdown
    # linear_residual reached epoch 300, mlp only 100: the last-epoch row ranks both at 100.
    runs = [_run("linear_residual", 0, {50: 390, 100: 386, 300: 30}, env="franka_ubongo"),
            _run("mlp", 0, {50: 398, 100: 376}, env="franka_ubongo")]
    rows = [ln for ln in ordering_markdown(runs).splitlines() if ln.startswith("| baseline")]
    assert len(rows) == 2 and "| 100 | mlp 376.0 (n=1) < linear_residual 386.0 (n=1)" in rows[1]
    assert "30.0" not in rows[1]
    # Every run stopped at 50: the last common epoch is 50 itself, ranked in one row, not two.
    early = [_run(m, 0, {50: v}, env="franka_ubongo") for m, v in (("mlp", 398), ("linear_residual", 390))]
    rows = [ln for ln in ordering_markdown(early).splitlines() if ln.startswith("| baseline")]
    assert len(rows) == 1 and "| 50 | linear_residual 390.0 (n=1) < mlp 398.0 (n=1)" in rows[0]


def test_ordering_of_a_variant_block_compares_with_its_base_block():
    """A variant block ("baseline [num_envs=4]") stands beside the thesis' baseline figures in
    the ordering as it does in the tables (the ordering looked the full name up and found none)."""
    from dataclasses import replace
    from msvf_rl.training.report import ordering_markdown, tables_markdown
    runs = [replace(_run(m, 0, {300: v}), block="baseline [num_envs=4]")
            for m, v in (("msvf_residual", 52), ("mlp", 62))]
    row = next(ln for ln in ordering_markdown(runs, epochs=(None,)).splitlines() if ln.startswith("| baseline ["))
    assert "msvf_residual 51.8 < mlp 61.9" in row and row.endswith("| yes |")
    assert "[thesis 51.82 ± " in tables_markdown(runs)


def test_ordering_marks_overlapping_intervals():
    from msvf_rl.training.report import ordering_markdown
    runs = [_run("msvf_residual", s, {300: v}) for s, v in enumerate((60, 70, 80))]
    runs += [_run("mlp", s, {300: v}) for s, v in enumerate((62, 72, 82))]
    row = [ln for ln in ordering_markdown(runs, epochs=(None,)).splitlines() if ln.startswith("| baseline")][0]
    assert "msvf_residual 70.0 (n=3) ≈ mlp 72.0 (n=3)" in row
    # A task with one method has no ordering.
    assert ordering_markdown([_run("mlp", 0, {300: 60}, env="box3d")]) == ""


@pytest.mark.slow
def test_report_cli_writes_tables_and_curves(tiny_grid, tmp_path, capsys):
    from msvf_rl import report
    root, _ = tiny_grid
    out = tmp_path / "report"
    assert report.main([str(root / "runs"), "--out", str(out)]) == 0
    md = (out / "tables.md").read_text()
    # the tiny grid's --set options make its runs a setting of their own, beside the thesis' block
    variant = "baseline [num_envs=4, ppo.horizon=25, ppo.mini_epochs=1, ppo.minibatch_size=50]"
    assert f"### {variant}: Steps to insert (thesis table 5.1 form)" in md
    assert "| mlp | " in md and "[thesis 61.92 ± 3.55]" in md
    assert "## Method ordering" not in md  # one method only: nothing to rank
    name = "baseline_num_envs=4_ppo.horizon=25_ppo.mini_epochs=1_ppo.minibatch_size=50"
    assert (out / f"learning_curves_{name}.png").stat().st_size > 1000
    with pytest.raises(SystemExit):
        report.main([str(tmp_path / "nowhere")])
    assert "directory not found" in capsys.readouterr().err
    # evaluate's and record's spelling (run=<dir>, out=<dir>) is named, not just refused
    with pytest.raises(SystemExit):
        report.main([f"run={root / 'runs'}"])
    assert f"(give the directories themselves: python -m msvf_rl.report {root / 'runs'})" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        report.main([str(root / "runs"), f"out={out}"])
    assert f"(options are written --out {out})" in capsys.readouterr().err


@pytest.mark.slow
def test_archive_keeps_the_evidence_of_finished_runs(tiny_grid, tmp_path):
    root, _ = tiny_grid
    out = _main("--root", str(root), *TINY, "--report-only", "--no-docs", "--archive", str(tmp_path / "arch"))
    assert "archived 1 runs" in out
    run = tmp_path / "arch" / "box2d_baseline" / "mlp" / "seed_0"
    # 2 of the declared 300 epochs: the checkpoint is kept, so a sitting elsewhere can go on.
    assert sorted(p.name for p in run.iterdir()) == ["checkpoint.pt", "config.yaml", "eval", "git.json", "metrics.csv",
                                                    "policy", "train_commands.json", "versions.json"]
    assert sorted(p.name for p in (run / "policy").iterdir()) == ["epoch_2.pt"]
    src = root / "runs" / "box2d_baseline" / "mlp" / "seed_0" / "eval"
    assert {p.name for p in (run / "eval").iterdir()} == {p.name for p in src.glob("epoch_*.json")}
    cmds = json.loads((run / "train_commands.json").read_text())["commands"]
    assert len(cmds) == 1 and cmds[0].startswith("python -m msvf_rl.train env=box2d policy=mlp seed=0")

    # A fresh machine (empty --root) continues from the archive: nothing is trained or
    # evaluated again, and the report still gives the training command.
    fresh, docs = tmp_path / "fresh", tmp_path / "fresh_results.md"
    out = _main("--root", str(fresh), "--docs", str(docs), *TINY, "--max-runs", "0", "--robustness",
                "--archive", str(tmp_path / "arch"))
    assert "restored 1 runs" in out
    restored = fresh / "runs" / "box2d_baseline" / "mlp" / "seed_0"
    assert not (restored.parent / "seed_0.log").exists() and not (restored.parent / "seed_0.eval.log").exists()
    md = docs.read_text()
    assert "Grid state: 1 of 54 runs finished" in md and f"- train: `{cmds[0]}`" in md
    out = _main("--dry-run", "--root", str(fresh), "--only", "box2d_baseline", "mlp", "seed_0", "--epochs", "3")
    assert "partial 2 epochs" in out and f"resume={restored} epochs=3" in out


@pytest.mark.slow
def test_archive_of_a_finished_run_drops_its_checkpoint_and_restores_as_done(tiny_grid, tmp_path):
    root, _ = tiny_grid
    entry = experiments.Entry("box2d_baseline", "box2d", ("mlp",), (0,), 2)  # declared as long as the tiny run
    (run,) = experiments.expand([entry], root)
    assert experiments.archive_runs(root, [run], tmp_path / "arch") == 1
    arch = tmp_path / "arch" / "box2d_baseline" / "mlp" / "seed_0"
    assert not (arch / "checkpoint.pt").exists() and (arch / "policy" / "epoch_2.pt").is_file()
    (fresh,) = experiments.expand([entry], tmp_path / "fresh")
    assert experiments.state_of(fresh) == ("missing", 0)
    assert experiments.restore_runs(tmp_path / "fresh", [fresh], tmp_path / "arch") == 1
    assert experiments.state_of(fresh) == ("done", 2)
    assert experiments.restore_runs(tmp_path / "fresh", [fresh], tmp_path / "arch") == 0  # the working copy is kept


@pytest.mark.slow
def test_restoring_brings_a_stale_working_copy_up_to_the_archive(tiny_grid, tmp_path, capsys):
    """A working copy that already holds the run is not simply kept: the same run trained less
    far here is replaced by the archived one, the same run as far gains the archive's evaluation
    results it lacks, and a different run (another resolved config) is left alone."""
    root, _ = tiny_grid
    entry = experiments.Entry("box2d_baseline", "box2d", ("mlp",), (0,), 2)
    (run,) = experiments.expand([entry], root)
    assert experiments.archive_runs(root, [run], tmp_path / "arch") == 1
    (work,) = experiments.expand([entry], tmp_path / "work")

    # Stale: a copy of the same run one epoch in (its checkpoint says so), with a recording beside it.
    shutil.copytree(run.dir, work.dir)
    (work.dir / "policy" / "epoch_2.pt").rename(work.dir / "policy" / "epoch_1.pt")
    ckpt = torch.load(work.dir / "checkpoint.pt", weights_only=False)
    torch.save({**ckpt, "epoch": 1}, work.dir / "checkpoint.pt")
    for res in (work.dir / "eval").glob("epoch_2*.json"):
        res.unlink()
    (work.dir / "recordings").mkdir()
    (work.dir / "recordings" / "a.mcap").write_bytes(b"kept")
    assert experiments.state_of(work) == ("partial", 1)
    assert experiments.restore_runs(tmp_path / "work", [work], tmp_path / "arch") == 1
    assert experiments.state_of(work) == ("done", 2)
    assert sorted(p.name for p in (work.dir / "policy").iterdir()) == ["epoch_2.pt"]
    assert (work.dir / "eval" / "epoch_2.json").is_file() and (work.dir / "recordings" / "a.mcap").read_bytes() == b"kept"

    # As far, lacking one evaluation: it gains that result, and nothing else changes.
    gone = next((work.dir / "eval").glob("epoch_2_*.json"))
    gone.unlink()
    assert experiments.restore_runs(tmp_path / "work", [work], tmp_path / "arch") == 1
    assert gone.is_file()
    assert experiments.restore_runs(tmp_path / "work", [work], tmp_path / "arch") == 0

    # Another run (its resolved config differs): the working copy's own, untouched.
    (work.dir / "config.yaml").write_text((work.dir / "config.yaml").read_text() + "# another run\n")
    gone.unlink()
    capsys.readouterr()
    assert experiments.restore_runs(tmp_path / "work", [work], tmp_path / "arch") == 0
    assert not gone.exists()
    # and says so: a report of this root reads the working copy, not the committed run
    assert (f"[{work.id}] kept the working copy, another run than the archive's (config or commit differ; "
            f"epoch 2 here, 2 in {tmp_path / 'arch'}") in capsys.readouterr().out


@pytest.mark.slow
def test_a_trained_run_stopped_before_its_evaluation_keeps_what_finishing_needs(tiny_grid, tmp_path):
    """A sitting stopped after training but before every snapshot was evaluated: the archive keeps
    the checkpoint, so the next sitting evaluates the run instead of training it again."""
    root, _ = tiny_grid
    entry = experiments.Entry("box2d_baseline", "box2d", ("mlp",), (0,), 2)
    copy = tmp_path / "copy"
    shutil.copytree(root / "runs", copy / "runs")
    (run,) = experiments.expand([entry], copy)
    for res in (run.dir / "eval").glob("epoch_2*.json"):
        res.unlink()
    assert experiments.archive_runs(copy, [run], tmp_path / "arch") == 1
    assert (tmp_path / "arch" / "box2d_baseline" / "mlp" / "seed_0" / "checkpoint.pt").is_file()
    (fresh,) = experiments.expand([entry], tmp_path / "fresh")
    assert experiments.restore_runs(tmp_path / "fresh", [fresh], tmp_path / "arch") == 1
    assert experiments.state_of(fresh) == ("done", 2)
    out = _main("--root", str(tmp_path / "fresh"), "--no-docs", "--only", "box2d_baseline", "mlp", "seed_0",
                *TINY[2:])
    assert "training" not in out and "epoch 2: success" in out
    assert (fresh.dir / "eval" / "epoch_2.json").is_file()


@pytest.mark.slow
def test_the_archive_waits_only_for_the_snapshots_its_study_evaluates(tiny_grid, tmp_path):
    """A study that evaluates some snapshots (the priors study: 5, 10, 25, 50 of every 5): a
    finished run with those evaluated drops its checkpoint and the snapshots nobody evaluates;
    a study that evaluates every snapshot keeps them until each is evaluated."""
    root, _ = tiny_grid
    copy = tmp_path / "copy"
    shutil.copytree(root / "runs", copy / "runs")
    every = experiments.Entry("box2d_baseline", "box2d", ("mlp",), (0,), 2)
    (run,) = experiments.expand([every], copy)
    shutil.copy2(run.dir / "policy" / "epoch_2.pt", run.dir / "policy" / "epoch_1.pt")  # never evaluated
    assert experiments.archive_runs(copy, [run], tmp_path / "every") == 1
    kept = tmp_path / "every" / "box2d_baseline" / "mlp" / "seed_0"
    assert (kept / "checkpoint.pt").is_file()
    assert sorted(p.name for p in (kept / "policy").iterdir()) == ["epoch_1.pt", "epoch_2.pt"]
    some = dataclasses.replace(every, evaluated_epochs=(2,))
    (run,) = experiments.expand([some], copy)
    assert experiments.archive_runs(copy, [run], tmp_path / "some") == 1
    kept = tmp_path / "some" / "box2d_baseline" / "mlp" / "seed_0"
    assert not (kept / "checkpoint.pt").exists()
    assert sorted(p.name for p in (kept / "policy").iterdir()) == ["epoch_2.pt"]
    (fresh,) = experiments.expand([some], tmp_path / "fresh")
    assert experiments.restore_runs(tmp_path / "fresh", [fresh], tmp_path / "some") == 1
    assert experiments.state_of(fresh) == ("done", 2)


@pytest.mark.slow
def test_a_shorter_sitting_counts_at_the_epoch_it_reached(tiny_grid, tmp_path):
    """Without --epochs the tiny run is partial (2 of the declared 300 epochs): its evaluated
    snapshot still fills the tables, marked with the epoch it is at."""
    root, _ = tiny_grid
    docs = tmp_path / "results.md"
    _main("--root", str(root), "--docs", str(docs), "--report-only", "--episodes", "10")
    md = docs.read_text()
    assert "Grid state: 0 of 54 runs finished, 1 partial, 53 missing" in md
    assert "@2 [thesis 61.92 ± 3.55]" in md
    robust = next(ln for ln in md.splitlines() if ln.startswith("| baseline | mlp |") and "(n=1)" in ln)
    assert robust.count("(n=1) @2") == 5  # training starts, behind, wide_angle, push, det


@pytest.mark.slow
def test_a_restored_shorter_run_without_checkpoint_is_retrained_not_mixed(tiny_grid, tmp_path):
    """An archived run that stopped short of the declared epochs and kept no checkpoint cannot be
    extended: the next sitting trains it anew, and no result of the old run survives in the mirror."""
    root, _ = tiny_grid
    short = experiments.Entry("box2d_baseline", "box2d", ("mlp",), (0,), 2)
    assert experiments.archive_runs(root, experiments.expand([short], root), tmp_path / "arch") == 1
    fresh, arch = tmp_path / "fresh", tmp_path / "arch"
    sel = ["--only", "box2d_baseline", "mlp", "seed_0"]
    tiny3 = ["--epochs", "3", *TINY[4:]]  # the tiny settings, 3 epochs instead of 2
    out = _main("--dry-run", "--root", str(fresh), "--archive", str(arch), *sel, *tiny3)
    assert "missing (evaluated @2, no checkpoint: trains anew)" in out
    out = _main("--root", str(fresh), "--no-docs", "--archive", str(arch), *sel, *tiny3)
    assert "no checkpoint to resume from: moved to" in out
    run = fresh / "runs" / "box2d_baseline" / "mlp" / "seed_0"
    assert experiments.finished_epochs(run) == 3 and not (run / "eval" / "epoch_2.json").exists()
    assert len(list(run.parent.glob("seed_0.replaced-*"))) == 1
    mirrored = arch / "box2d_baseline" / "mlp" / "seed_0"
    assert sorted(p.name for p in (mirrored / "eval").glob("epoch_*.json")) == ["epoch_3.json"]
    assert sorted(p.name for p in (mirrored / "policy").iterdir()) == ["epoch_3.pt"]
    # The old run's env steps stay counted: its figures go into the ledger, mirrored with the
    # archive, and a clone restored from it (without the aside directory) still reports them.
    aside = next(run.parent.glob("seed_0.replaced-*"))
    (entry,) = json.loads((arch / "replaced.json").read_text())
    assert entry["path"] == str(aside) and entry["frames"] == 2 * 4 * 25  # 2 epochs x 4 envs x 25 steps
    clone, docs = tmp_path / "clone", tmp_path / "results.md"
    _main("--root", str(clone), "--archive", str(arch), "--docs", str(docs), "--report-only", *sel, *tiny3)
    rows = [ln for ln in docs.read_text().splitlines() if ln.startswith(f"| {aside} |")]
    assert len(rows) == 1 and f"| {entry['frames']} |" in rows[0]


# ----------------------------------------------------------------------------- report grouping
def _report_run(root, name, method, seed, epoch, steps, episodes, mtime):
    """A run directory as the report reads it: config.yaml, one evaluation, metrics.csv."""
    from omegaconf import OmegaConf

    from msvf_rl.api import compose_config

    run = root / name
    (run / "eval").mkdir(parents=True)
    OmegaConf.save(compose_config([f"policy={method}", f"seed={seed}"]), run / "config.yaml")  # as train writes it
    (run / "eval" / f"epoch_{epoch}.json").write_text(json.dumps(
        {"epoch": epoch, "episodes": episodes, "success_rate": 1.0, "mean_steps": steps}))
    (run / "metrics.csv").write_text(f"epoch,frames,wall_s\n{epoch},{epoch * 10_000},60.0\n")
    for p in (run / "config.yaml", run / "metrics.csv"):
        os.utime(p, (mtime, mtime))
    return run


def test_report_counts_a_seed_trained_twice_once(tmp_path):
    from msvf_rl.report import main
    from msvf_rl.training.report import find_runs, tables_markdown

    old = _report_run(tmp_path, "quickstart", "msvf_residual", 0, 300, 90.0, 100, mtime=1_000)
    new = _report_run(tmp_path, "sweep_s0", "msvf_residual", 0, 300, 60.0, 100, mtime=2_000)
    _report_run(tmp_path, "sweep_s1", "msvf_residual", 1, 300, 70.0, 100, mtime=2_000)
    runs = find_runs([tmp_path])
    assert sorted((r.seed, r.path.name) for r in runs) == [(0, "sweep_s0"), (1, "sweep_s1")]
    assert next(r for r in runs if r.seed == 0).duplicates == [old]
    # n = 2 seeds, the mean of the latest seed-0 run (60) and seed 1 (70), not of three runs.
    assert "| msvf_residual | 65.00 ± " in tables_markdown(runs, with_thesis=False)
    assert "(n=2) @300" in tables_markdown(runs, with_thesis=False)
    out = tmp_path / "report"
    assert main([str(tmp_path), "--out", str(out), "--no-thesis"]) == 0
    md = (out / "tables.md").read_text()
    assert "## Runs not counted" in md and f"counted {new}; not counted: {old} (older)" in md


def test_report_at_an_epoch_no_run_has_is_one_clear_line(tmp_path, capsys):
    from msvf_rl.report import main

    _report_run(tmp_path, "s0", "msvf_residual", 0, 300, 60.0, 100, mtime=1_000)
    with pytest.raises(SystemExit) as exc:  # the tables were all "-" without a word
        main([str(tmp_path), "--epoch", "7", "--out", str(tmp_path / "report")])
    assert exc.value.code == 2
    assert "--epoch 7: no run has a result at that epoch; epochs with results: [300]" in capsys.readouterr().err
    assert not (tmp_path / "report").exists()


def test_report_a_run_killed_before_its_first_epoch_does_not_shadow_the_finished_one(tmp_path):
    from omegaconf import OmegaConf

    from msvf_rl.api import compose_config
    from msvf_rl.training.report import duplicates_markdown, find_runs, tables_markdown

    done = _report_run(tmp_path, "done", "msvf_residual", 0, 300, 60.0, 100, mtime=1_000)
    killed = tmp_path / "killed"  # what train leaves when stopped before an epoch ends
    killed.mkdir()
    OmegaConf.save(compose_config(["policy=msvf_residual", "seed=0"]), killed / "config.yaml")
    (killed / "metrics.csv").write_text("epoch,frames,wall_s\n")
    runs = find_runs([tmp_path])
    assert [r.path for r in runs] == [done] and runs[0].duplicates == [killed]
    assert "| msvf_residual | 60.00 (n=1) @300" in tables_markdown(runs, with_thesis=False)
    assert f"not counted: {killed} (no epoch finished)" in duplicates_markdown(runs)


def test_report_does_not_average_mixed_episode_counts(tmp_path):
    from msvf_rl.training.report import find_runs, ordering_markdown, tables_markdown

    _report_run(tmp_path, "s0", "msvf_residual", 0, 300, 60.0, 5, mtime=1_000)
    _report_run(tmp_path, "s1", "msvf_residual", 1, 300, 70.0, 100, mtime=1_000)
    for s in (0, 1, 2):
        _report_run(tmp_path, f"mlp{s}", "mlp", s, 300, 80.0 + s, 100, mtime=1_000)
    _report_run(tmp_path, "lin0", "linear_residual", 0, 300, 90.0, 100, mtime=1_000)
    runs = find_runs([tmp_path])
    md = tables_markdown(runs, with_thesis=False)
    row = next(ln for ln in md.splitlines() if ln.startswith("| msvf_residual"))
    assert "not averaged: mixed episode counts 5/100 (n=2) @300" in row and "65.00" not in row
    assert "| mlp | 81.00 ± " in md  # the others are unaffected
    order = next(ln for ln in ordering_markdown(runs, epochs=(None,)).splitlines() if ln.startswith("| baseline"))
    assert "mlp 81.0 (n=3) < linear_residual 90.0 (n=1)" in order
    assert "msvf_residual: mixed episode counts 5/100, not ranked" in order


def test_report_keeps_a_run_combining_thesis_blocks_apart_from_each(tmp_path):
    """vic=true force_obs=true was block "vic": a seed of it hid the vic run of that seed."""
    from msvf_rl import compose_config
    from msvf_rl.training.report import find_runs

    for name, extra in (("vic", ["vic=true"]), ("vic_force", ["vic=true", "force_obs=true"]),
                        ("force", ["force_obs=true"]), ("force_fixed", ["force_obs=true", "learn_rotation=false"]),
                        ("gains_fixed", ["+experiment=gains_only", "learn_rotation=false"]),
                        ("sac_vic_force", ["vic=true", "force_obs=true", "algo=sac"])):
        (tmp_path / name).mkdir()
        OmegaConf.save(compose_config(["env=box3d", "seed=0", *extra]), tmp_path / name / "config.yaml")
    runs = find_runs([tmp_path])
    assert {r.path.name: r.block for r in runs} == {
        "vic": "vic", "vic_force": "vic_force_obs", "force": "force_obs", "force_fixed": "force_obs_fixed_rotation",
        "gains_fixed": "gains_only_fixed_rotation", "sac_vic_force": "vic_force_obs_sac"}
    assert all(not r.duplicates for r in runs)


def test_report_keeps_runs_of_different_settings_apart(tmp_path):
    """Two runs of one method and seed trained with different options (the ablation's
    nominal_limit arm beside the default) were one key: the report kept one and hid the other."""
    from msvf_rl import compose_config
    from msvf_rl.training.report import find_runs, variant_of

    for name, extra in (("default", []), ("limited", ["policy.nominal_limit=true"]),
                        ("old_msvf", ["policy.msvf.speed=exp_tanh", "policy.msvf.center=construction"])):
        cfg = compose_config(["env=box3d", "seed=0", "epochs=7", "threads=1", *extra])  # epochs/threads: no variant
        (tmp_path / name).mkdir()
        OmegaConf.save(cfg, tmp_path / name / "config.yaml")
    runs = find_runs([tmp_path])
    assert sorted(r.block for r in runs) == [
        "baseline", "baseline [policy.msvf.center=construction, policy.msvf.speed=exp_tanh]",
        "baseline [policy.nominal_limit=true]"]
    assert all(not r.duplicates for r in runs)
    # each seed's own prior file is one setting; the grid (variants=False) keys by its entries
    a = compose_config(["policy.nominal_init=fits/box3d/seed_0/nominal.pt"])
    b = compose_config(["policy.nominal_init=fits/box3d/seed_1/nominal.pt"])
    assert variant_of(a) == variant_of(b) == "policy.nominal_init=fits/box3d/seed_*/nominal.pt"
    assert {r.block for r in find_runs([tmp_path], variants=False)} == {"baseline"}
