"""Command-line behaviour of training/evaluation: bad input gives one clear error line and
never touches what is already on disk; a killed run resumes to the same result."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SMALL = [
    "env=box2d",
    "num_envs=4",
    "ppo.horizon=25",
    "ppo.mini_epochs=1",
    "ppo.minibatch_size=50",
    "eval_every=2",
    "eval_episodes=4",
    "progress=false",
    "tensorboard=false",
    "threads=1",
]


def run_cli(module: str, *args: str, timeout: float = 300, check_rc: int | None = None, cwd=REPO):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "0"}
    proc = subprocess.run(
        [sys.executable, "-m", module, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env
    )
    if check_rc is not None:
        assert proc.returncode == check_rc, proc.stderr[-3000:]
    return proc


def error_line(proc) -> str:
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1, f"expected one error line, got:\n{proc.stderr}"
    return lines[0]


@pytest.mark.parametrize(
    "override, must_contain",
    [
        ("vic=maybe", ["vic=maybe", "bool"]),
        ("env=box9", ["env/box9", "box2d", "box3d", "franka_box", "franka_ubongo"]),
        ("policy=foo", ["policy/foo", "mlp", "msvf_residual"]),
        ("vicc=true", ["'vicc'", "did you mean 'vic'", "learn_rotation"]),
        ("epochs=-1", ["epochs=-1", "> 0"]),
        ("policy.residual_output=velocity", ["residual_output='velocity'", "both, gains"]),
        ("env.full_osc=true", ["env.full_osc=true", "env='box2d'", "franka_box"]),
    ],
)
def test_bad_configuration_is_one_clear_line(override, must_contain, tmp_path):
    proc = run_cli("msvf_rl.train", override, f"hydra.run.dir={tmp_path / 'run'}", timeout=120)
    line = error_line(proc)
    for s in must_contain:
        assert s in line, line
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def _digest(d: Path) -> dict[str, str]:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("module", ["msvf_rl.evaluate", "msvf_rl.record", "msvf_rl.plot_gains"])
def test_command_without_run_dir_fails_and_writes_nothing(module, tmp_path):
    # Their Hydra log dir is <run>/...: a missing run= once left a `None/` dir in the cwd.
    line = error_line(run_cli(module, "episodes=2", cwd=tmp_path))
    assert "run=<run_dir> is required" in line
    assert list(tmp_path.iterdir()) == []


def test_resume_from_missing_or_corrupt_checkpoint_fails_and_keeps_files(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    proc = run_cli("msvf_rl.train", f"resume={run}", f"hydra.run.dir={tmp_path / 'other'}", timeout=120)
    assert "not a run directory" in error_line(proc)

    (run / "config.yaml").write_text((REPO / "conf" / "env" / "box2d.yaml").read_text())
    (run / "checkpoint.pt").write_bytes(b"\x00garbage, not a torch file")
    (run / "metrics.csv").write_text("epoch,success\n1,0.5\n")
    before = _digest(run)
    proc = run_cli("msvf_rl.train", f"resume={run}", f"hydra.run.dir={tmp_path / 'other'}", timeout=120)
    line = error_line(proc)
    assert "checkpoint.pt" in line and "corrupt" in line
    assert _digest(run) == before


def _final_state(run_dir: Path) -> dict:
    return torch.load(run_dir / "checkpoint.pt", weights_only=False)


def _assert_same_state(a: dict, b: dict):
    assert a["epoch"] == b["epoch"] and a["frames"] == b["frames"]
    for part in ("actor", "critic"):
        assert a[part].keys() == b[part].keys()
        for k in a[part]:
            assert torch.equal(a[part][k], b[part][k]), f"{part}.{k} differs"
    assert torch.equal(a["torch_rng"], b["torch_rng"])


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])  # 2: a ParallelEnv, each worker restores its own episodes
def test_killed_run_resumes_to_the_uninterrupted_result(workers, tmp_path):
    epochs = 4
    ref, cut = tmp_path / "ref", tmp_path / "cut"
    small = [*SMALL, f"env.workers={workers}"]
    run_cli("msvf_rl.train", *small, f"epochs={epochs}", f"hydra.run.dir={ref}", check_rc=0)

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "msvf_rl.train", *small, f"epochs={epochs}", f"hydra.run.dir={cut}"],
        cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    deadline = time.time() + 240
    # Kill in the middle of the third epoch: after the checkpoint of epoch 2 is on disk.
    while time.time() < deadline:
        if (cut / "checkpoint.pt").exists() and torch.load(cut / "checkpoint.pt", weights_only=False)["epoch"] >= 2:
            break
        if proc.poll() is not None:
            pytest.fail(f"training ended before it could be killed: {proc.stderr.read()[-2000:]}")
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = _final_state(cut)["epoch"]
    assert killed_at < epochs, "the run finished before the kill"

    resumed = run_cli("msvf_rl.train", f"resume={cut}", f"hydra.run.dir={tmp_path / 'resume_log'}", check_rc=0)
    assert "restarts the episodes" not in resumed.stderr  # the episodes in flight were restored
    _assert_same_state(_final_state(ref), _final_state(cut))
    rows = (cut / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + epochs  # header + one row per epoch, none duplicated by the resume


@pytest.mark.slow
@pytest.mark.parametrize("launcher", ["local", "slurm_local"])  # joblib; submitit (SLURM's local twin)
def test_seed_sweep_runs_every_job(launcher, tmp_path):
    from omegaconf import OmegaConf

    tiny = ["epochs=1", "num_envs=2", "ppo.horizon=10", "ppo.minibatch_size=20", "eval_episodes=0",
            "progress=false", "tensorboard=false", "threads=1"]
    run_cli("msvf_rl.train", "-m", f"hydra/launcher={launcher}", "seed=0,1", *tiny,
            f"hydra.sweep.dir={tmp_path}", check_rc=0)
    for seed in (0, 1):
        run = tmp_path / f"box2d_msvf_residual_vicFalse_s{seed}"
        assert OmegaConf.load(run / "config.yaml").seed == seed
        assert torch.load(run / "checkpoint.pt", weights_only=False)["epoch"] == 1
