"""Command-line behaviour of training/evaluation: bad input gives one clear error line and
never touches what is already on disk; a killed run resumes to the same result."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

pytestmark = pytest.mark.slow  # every test runs python -m msvf_rl.<command> subprocesses (5-30 s each)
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
]
# Checks that end before any env or directory exists take seconds (~4 s quiet); this bound only
# catches a check that waits for the envs to be built (42-59 s once), with room for a loaded machine.
HEAVY_MODULES = ("torchrl", "mujoco", "msvf_rl.envs.torchrl_env", "msvf_rl.training.ppo")


def cli_env() -> dict:
    # PYTHONPATH: the commands run this checkout's code, also from another working directory.
    path = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "0", "PYTHONPATH": path}


def run_cli(module: str, *args: str, timeout: float = 900, check_rc: int | None = None, cwd=REPO):
    env = cli_env()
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
        ("vic=maybe", ["vic=maybe is not valid; it must be true or false"]),
        ("epochs=abc", ["epochs=abc is not valid; it must be an integer"]),
        ("algo=sac sac.target_entropy=auto", ["sac.target_entropy=auto is not valid; it must be a number or null"]),
        ("algo=sac sac.q_hidden=256", ["sac.q_hidden=256 is not valid; it must be a list"]),
        ("env=box9", ["env/box9", "box2d", "box3d", "franka_box", "franka_ubongo"]),
        ("policy=foo", ["policy/foo", "mlp", "msvf_residual"]),
        ("vicc=true", ["'vicc'", "did you mean 'vic'", "learn_rotation"]),
        ("epochs=-1", ["epochs=-1", "> 0"]),
        ("policy.residual_output=velocity", ["residual_output='velocity'", "both, gains"]),
        ("env.full_osc=true", ["env.full_osc=true", "env='box2d'", "franka_box"]),
        ("algo=td3", ["algo/td3", "ppo", "sac"]),
        ("sac.utd=1", ["'sac.utd'", "did you mean 'sac.utd_ratio'"]),
        ("sac.batch_size=x", ["sac.batch_size=x is not valid; it must be an integer"]),
        # the share of demonstrations in a minibatch, where the run has none, was silently ignored
        ("algo=sac sac.demo_ratio=0.5", ["sac.demo_ratio=0.5", "this run has none", "sac.demos=<dir>"]),
        ("algo=sac sac.demos=demos/box2d sac.demo_ratio=1.5", ["sac.demo_ratio=1.5 is not valid; it must be in (0, 1)"]),
        ("ppo.max_importance_ratio=0.5", ["ppo.max_importance_ratio=0.5", "must be > 1", "null for none"]),
        ("ppo.target_kl=-0.1", ["ppo.target_kl=-0.1", "must be > 0", "null for none"]),
        ("ppo.critic_warmup_epochs=-1", ["ppo.critic_warmup_epochs=-1", ">= 0"]),
        ("policy.nominal_init=no_nominal.pt", ["policy.nominal_init=no_nominal.pt", "does not exist"]),
        # Hydra accepts any "+key"; one outside an open dict would be carried along and never read
        ("+ppo.entropy_coeff=0", ["'ppo.entropy_coeff'", "did you mean 'ppo.entropy_coef'"]),
        ("+env.push.step=3", ["'env.push.step'", "valid options"]),
        # MSVF options and env options once failed with a traceback after the run dir existed
        ("+policy.msvf.stepz=4", ["policy.msvf.stepz is not an MSVF option", "did you mean 'steps'", "kappa"]),
        ("+policy.msvf.steps=0", ["policy.msvf (", "steps=0)", "steps must be >= 1"]),
        # conf/policy/msvf_residual.yaml sets speed, center and lipschitz: no + for those
        ("policy.msvf.speed=fast", ["unknown speed 'fast'", "min_softplus"]),
        ("policy=mlp +policy.msvf.steps=4", ["policy.msvf.steps", "policy='mlp' has none", "msvf_residual"]),
        ("+env.start_region.q=[0,1]", ["env=box2d: unknown start_region key 'q'", "['theta', 'x', 'y']"]),
        # clip 0 pins PPO's clipped ratio at 1; a minibatch over the batch was silently the whole batch
        ("ppo.clip_epsilon=0", ["ppo.clip_epsilon=0.0 is not valid; it must be > 0"]),
        ("ppo.entropy_coef=-0.01", ["ppo.entropy_coef=-0.01 is not valid; it must be >= 0"]),
        ("num_envs=10 ppo.minibatch_size=1001", ["ppo.minibatch_size=1001 is larger than a PPO batch",
                                                 "num_envs=10 x ppo.horizon=100 = 1000 frames"]),
        ("env=box3d num_envs=10 ppo.minibatch_size=2001", ["ppo.minibatch_size=2001",
                                                           "x 2 (quaternion duplication) = 2000 frames"]),
    ],
)
def test_bad_configuration_is_one_clear_line(override, must_contain, tmp_path):
    proc = run_cli("msvf_rl.train", *override.split(), f"hydra.run.dir={tmp_path / 'run'}", timeout=300)
    line = error_line(proc)
    for s in must_contain:
        assert s in line, line
    assert not (tmp_path / "run").exists()  # checked before Hydra creates the run dir


@pytest.mark.parametrize(
    "override, must_contain",
    [
        ("num_envs=0", "num_envs=0 is not valid; it must be > 0"),
        ("epochs=-1", "epochs=-1 is not valid; it must be > 0"),
        ("clearance=1", "clearance=1.0 is not valid; it must be in (0, 0.05) metres"),
        ("threads=-2", "threads=-2 is not valid; it must be >= 0"),
        # numpy's SeedSequence once refused it with a traceback, after the run dir was made
        ("seed=-1", "seed=-1 is not valid; it must be an integer in [0, 2**63)"),
        # box2d/box3d once read 0 as "the task's default" and trained with 300 steps
        ("env.max_steps=0", "env.max_steps=0 is not valid; it must be > 0"),
        ("wandb=true", "wandb=true needs the wandb package: pip install 'msvf_rl[wandb]'"),
        # a sweep checks every job before the first trains (its seed=0 job once trained, then -1 failed)
        ("-m seed=0,-1", "seed=-1 is not valid; it must be an integer in [0, 2**63)"),
        ("-m env=box2d,box9 seed=0", "Could not find 'env/box9'"),
        ("-m seed=0,1 --cfg job", "--cfg and --multirun cannot be combined"),  # was Hydra's ValueError traceback
        ("-m policy=mlp,msvf_residual +policy.msvf.steps=4", "policy='mlp' has none"),
        ("device=cuda", "device=cuda but torch.cuda.is_available() is False"),
        # NaN was a traceback from inside the env, after the run dir was made; no option takes one
        ("policy.log_std_init=nan", "policy.log_std_init=nan is not valid; it must be a finite number"),
        ("+env.start_region.x=[-0.9,inf]", "env.start_region.x[1]=inf is not valid; it must be a finite number"),
        ("policy.lam=-1", "policy.lam=-1.0 is not valid; it must be >= 0"),
        ("resume=missing_run", "resume=missing_run does not exist"),
        ("sac.batch_size=64", "sac.batch_size: sac settings, but algo=ppo trains with the ppo.* settings"),
        # demonstration sets are opened before the run directory exists (they once failed after it)
        ("policy=mlp policy.bc_init=no_demos", "policy.bc_init=no_demos: 'no_demos' is not a demonstration set"),
        ("algo=sac sac.demos=no_demos", "sac.demos=no_demos: 'no_demos' is not a demonstration set"),
    ],
)
def test_bad_value_fails_fast_and_creates_no_directory(override, must_contain, tmp_path):
    """Fast means: refused before the training stack (torchrl, MuJoCo, the envs, the PPO loop)
    is imported, which once took 42-59 s; a property that holds however loaded the machine is."""
    if override == "device=cuda" and torch.cuda.is_available():
        pytest.skip("a CUDA device is available")
    if override == "wandb=true" and importlib.util.find_spec("wandb") is not None:
        pytest.skip("wandb is installed")
    child = f"""
import atexit, json, runpy, sys
atexit.register(lambda: print("LOADED " + json.dumps(sorted(m for m in {HEAVY_MODULES!r} if m in sys.modules))))
sys.argv = ["msvf_rl.train", *{override.split()!r}]
runpy.run_module("msvf_rl.train", run_name="__main__", alter_sys=True)
"""
    proc = subprocess.run([sys.executable, "-c", child], cwd=tmp_path, capture_output=True, text=True,
                          timeout=300, env=cli_env())  # default outputs/<time>_... run dir in the cwd
    assert must_contain in error_line(proc)
    assert list(tmp_path.iterdir()) == []
    loaded = json.loads(proc.stdout.split("LOADED ", 1)[1])
    assert loaded == [], f"{override} failed only after importing {loaded}"


def _digest(d: Path) -> dict[str, str]:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("module", ["msvf_rl.evaluate", "msvf_rl.record", "msvf_rl.plot_gains"])
def test_command_without_run_dir_fails_and_writes_nothing(module, tmp_path):
    # Their Hydra log dir is <run>/...: a missing run= once left a `None/` dir in the cwd.
    line = error_line(run_cli(module, "episodes=2", cwd=tmp_path))
    assert "run=<run_dir> is required" in line
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("module", ["msvf_rl.evaluate", "msvf_rl.record"])
def test_command_on_a_missing_run_creates_nothing(module, tmp_path):
    # It once printed the right error after creating <run>/eval/.hydra_logs/...
    cwd, run = tmp_path / "cwd", tmp_path / "nonexistent" / "run"
    cwd.mkdir()
    line = error_line(run_cli(module, f"run={run}", cwd=cwd, timeout=120))
    assert f"run={run} does not exist" in line
    assert [p.name for p in tmp_path.iterdir()] == ["cwd"] and list(cwd.iterdir()) == []


@pytest.mark.parametrize("module", ["msvf_rl.evaluate", "msvf_rl.record", "msvf_rl.demos", "msvf_rl.pretrain"])
def test_negative_seed_of_every_seeded_command_is_one_clear_line(module, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text("env: {name: box2d}\n")  # enough for evaluate/record's run= check
    args = [f"run={run}"] if module in ("msvf_rl.evaluate", "msvf_rl.record") else ["env=box2d"]
    line = error_line(run_cli(module, *args, "seed=-3", cwd=tmp_path, timeout=120))
    assert "seed=-3 is not valid; it must be an integer in [0, 2**63)" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"] and [p.name for p in run.iterdir()] == ["config.yaml"]


@pytest.mark.parametrize(
    "module, override, must_contain",
    [
        # Hydra's own message suggested "+env=box3d", which fails too: evaluate takes the run's task
        ("msvf_rl.evaluate", "env=box3d", ["env=box3d is not valid", "env.start_region, env.max_steps, env.push",
                                           "+env.<key>=<value>"]),
        ("msvf_rl.evaluate", "+env=box3d", ["env=box3d is not valid", "env.start_region"]),
        ("msvf_rl.train", "policy.msvf=3", ["policy.msvf=3 is not valid", "+policy.msvf.<key>=<value>"]),
    ],
)
def test_open_dict_given_a_value_is_one_clear_line(module, override, must_contain, tmp_path):
    line = error_line(run_cli(module, override, cwd=tmp_path, timeout=120))
    for s in must_contain:
        assert s in line, line
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("module", ["msvf_rl.evaluate", "msvf_rl.record", "msvf_rl.plot_fields"])
def test_help_of_a_run_reading_command_lists_its_keys_not_the_training_groups(module, tmp_path):
    proc = run_cli(module, "--help", cwd=tmp_path, timeout=120, check_rc=0)
    assert "run=<run_dir>" in proc.stdout and "episodes:" in proc.stdout and "threads:" in proc.stdout
    # the training groups (env=, policy=, algo=) are not these commands' options
    assert "Configuration groups" not in proc.stdout and "policy:" not in proc.stdout, proc.stdout
    assert list(tmp_path.iterdir()) == []


def test_train_help_gives_usage_and_examples_before_the_groups(tmp_path):
    # Hydra's default header was only "train is powered by Hydra."
    out = run_cli("msvf_rl.train", "--help", cwd=tmp_path, timeout=120, check_rc=0).stdout
    assert out.startswith("python -m msvf_rl.train [group=option ...] [key=value ...]")
    assert "policy.msvf.speed=min_softplus +policy.msvf.steps=4" in out and "+experiment=vic" in out and "resume=<run_dir>" in out
    groups = out.index("== Configuration groups ==")
    assert out.index("env: box2d, box3d, franka_box, franka_ubongo") > groups and "lr_actor: 0.0003" in out
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("module, flag, default", [("msvf_rl.demos", "--help", "episodes: 10"),
                                                   ("msvf_rl.pretrain", "-h", "iterations: 2000"),
                                                   ("msvf_rl.export", "--help", "format: both")])
def test_key_value_commands_answer_help_with_their_keys(module, flag, default, tmp_path):
    # they once answered --help with "argument '--help' is not key=value"
    proc = run_cli(module, flag, cwd=tmp_path, timeout=120, check_rc=0)
    assert proc.stdout.startswith(f"{module}: ") and f"python -m {module}" in proc.stdout  # its docstring
    assert "Options (key=value; defaults)" in proc.stdout
    assert default in proc.stdout, proc.stdout
    assert "``" not in proc.stdout and ":func:`" not in proc.stdout  # the docstring's reST, shown as text
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
@pytest.mark.parametrize("command", [["msvf_rl.train", "--help"], ["msvf_rl.evaluate", "--help"],
                                     ["msvf_rl.export", "--help"], ["msvf_rl"]])
def test_help_into_a_closed_pipe_ends_quietly(command, tmp_path):
    # `python -m msvf_rl.train --help | head -3` printed a BrokenPipeError traceback: Python ignores
    # SIGPIPE. The pipe's read end is closed before the command starts, so its first write fails.
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        proc = subprocess.run([sys.executable, "-m", *command], stdout=write_end, stderr=subprocess.PIPE,
                              text=True, cwd=tmp_path, env=cli_env(), timeout=120)
    finally:
        os.close(write_end)
    assert "Traceback" not in proc.stderr and "BrokenPipeError" not in proc.stderr, proc.stderr
    assert proc.returncode == -signal.SIGPIPE, (proc.returncode, proc.stderr)  # as `cat` ends
    assert list(tmp_path.iterdir()) == []


def test_resume_from_missing_or_corrupt_checkpoint_fails_and_keeps_files(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    proc = run_cli("msvf_rl.train", f"resume={run}", f"hydra.run.dir={tmp_path / 'other'}", timeout=120)
    assert "not a run directory" in error_line(proc)

    (run / "config.yaml").write_text((REPO / "conf" / "env" / "box2d.yaml").read_text())
    (run / "checkpoint.pt").write_bytes(b"\x00garbage, not a torch file")
    (run / "metrics.csv").write_text("epoch,success\n1,0.5\n")
    (run / "policy").mkdir()
    (run / "policy" / "epoch_1.pt").write_bytes(b"a snapshot")
    before = _digest(run)
    proc = run_cli("msvf_rl.train", f"resume={run}", f"hydra.run.dir={tmp_path / 'other'}", timeout=120)
    line = error_line(proc)
    assert "checkpoint.pt" in line and "corrupt" in line
    assert "1 policy snapshots" in line and f"msvf_rl.evaluate run={run}" in line
    assert _digest(run) == before


def wait_for_checkpoint(proc, run_dir: Path, epoch: int, timeout: float = 600) -> None:
    """Until ``run_dir``'s checkpoint holds ``epoch`` (an event, however loaded the machine;
    the timeout only stops a run that hangs)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if (run_dir / "checkpoint.pt").exists() and torch.load(run_dir / "checkpoint.pt", weights_only=False)["epoch"] >= epoch:
            return
        if proc.poll() is not None:
            pytest.fail(f"training ended before its checkpoint of epoch {epoch}: {proc.stderr.read()[-2000:]}")
        time.sleep(0.05)
    proc.kill()
    pytest.fail(f"no checkpoint of epoch {epoch} within {timeout} s")


_KILLED_AFTER_CHECKPOINT = """
import os, runpy, signal, sys
import msvf_rl.training.checkpoint as checkpoint
epoch, save = int(sys.argv.pop(1)), checkpoint.atomic_torch_save
def save_then_die(obj, path):
    save(obj, path)
    if os.path.basename(str(path)) == "checkpoint.pt" and obj.get("epoch") == epoch:
        os.kill(os.getpid(), signal.SIGKILL)
checkpoint.atomic_torch_save = save_then_die
sys.argv = ["msvf_rl.train", *sys.argv[1:]]
runpy.run_module("msvf_rl.train", run_name="__main__", alter_sys=True)
"""


def train_killed_after_checkpoint(epoch: int, *args: str) -> None:
    """``python -m msvf_rl.train <args>``, SIGKILLed by itself the moment its checkpoint of
    ``epoch`` is on disk, in the middle of its run: an event, so a fast machine cannot finish
    the run first and a slow one cannot be killed early."""
    proc = subprocess.run([sys.executable, "-c", _KILLED_AFTER_CHECKPOINT, str(epoch), *args], cwd=REPO,
                          env=cli_env(), capture_output=True, text=True, timeout=1800)
    assert proc.returncode == -signal.SIGKILL, f"rc {proc.returncode}: {proc.stderr[-2000:]}"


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

    # Killed as the third epoch begins: right after the checkpoint of epoch 2 is on disk.
    train_killed_after_checkpoint(2, *small, f"epochs={epochs}", f"hydra.run.dir={cut}")
    assert _final_state(cut)["epoch"] == 2

    resumed = run_cli("msvf_rl.train", f"resume={cut}", f"hydra.run.dir={tmp_path / 'resume_log'}", check_rc=0)
    assert "restarts the episodes" not in resumed.stderr  # the episodes in flight were restored
    _assert_same_state(_final_state(ref), _final_state(cut))
    rows = (cut / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + epochs  # header + one row per epoch, none duplicated by the resume


def test_sweep_jobs_expand_as_hydras_basic_sweeper_does():
    from msvf_rl.train import sweep_jobs

    assert sweep_jobs(["seed=range(2)", "env=box2d,box3d", "epochs=1"]) == [
        ["seed=0", "env=box2d", "epochs=1"], ["seed=0", "env=box3d", "epochs=1"],
        ["seed=1", "env=box2d", "epochs=1"], ["seed=1", "env=box3d", "epochs=1"]]
    # an experiment's hydra.sweeper.params are jobs too: 4 tasks x 3 methods x 3 seeds
    jobs = sweep_jobs(["+experiment=vic"])
    assert len(jobs) == 36 and jobs[0] == ["env=box2d", "policy=mlp", "seed=0", "+experiment=vic"]
    assert {j[0] for j in jobs} == {"env=box2d", "env=box3d", "env=franka_box", "env=franka_ubongo"}


@pytest.mark.slow
@pytest.mark.parametrize("launcher", ["local", "slurm_local"])  # joblib; submitit (SLURM's local twin)
def test_seed_sweep_runs_every_job(launcher, tmp_path):
    from omegaconf import OmegaConf

    tiny = ["epochs=1", "num_envs=2", "ppo.horizon=10", "ppo.minibatch_size=20", "eval_episodes=0",
            "progress=false", "tensorboard=false"]
    run_cli("msvf_rl.train", "-m", f"hydra/launcher={launcher}", "seed=0,1", *tiny,
            f"hydra.sweep.dir={tmp_path}", check_rc=0)
    for seed in (0, 1):
        run = tmp_path / f"box2d_ppo_msvf_residual_vicFalse_s{seed}"
        assert OmegaConf.load(run / "config.yaml").seed == seed
        assert torch.load(run / "checkpoint.pt", weights_only=False)["epoch"] == 1
    if launcher == "local":  # the same sweep again: each job finds its run and leaves it as it is
        before = {s: _digest(tmp_path / f"box2d_ppo_msvf_residual_vicFalse_s{s}") for s in (0, 1)}
        again = run_cli("msvf_rl.train", "-m", f"hydra/launcher={launcher}", "seed=0,1", *tiny,
                        f"hydra.sweep.dir={tmp_path}")
        assert again.returncode != 0
        assert "already holds a run trained to epoch 1; a new run would overwrite it" in again.stdout + again.stderr
        for s in (0, 1):  # Hydra rewrites its own .hydra/ record; the run's files are untouched
            after = _digest(tmp_path / f"box2d_ppo_msvf_residual_vicFalse_s{s}")
            kept = {k: v for k, v in before[s].items() if not k.startswith(".hydra")}
            assert {k: after[k] for k in kept} == kept


def _csv(path: Path):
    import csv

    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        return reader.fieldnames, list(reader)


def test_resume_writes_into_its_run_and_metrics_keep_one_header(tmp_path):
    """A run and its resume from the same working directory: one run dir, nothing else (no
    outputs/<time>_... of the resume), the start banner names it, metrics.csv has one complete
    header with the evaluation columns, empty outside snapshot epochs."""
    from msvf_rl.training.logs import EVAL_COLUMNS

    run = tmp_path / "run"
    first = run_cli("msvf_rl.train", *SMALL, "epochs=1", f"hydra.run.dir={run}", cwd=tmp_path, check_rc=0)
    banner = first.stdout.splitlines()[0]
    assert banner.startswith("msvf_rl.train: training box2d/msvf_residual seed 0 with ppo, epochs=1, threads=1, in ")
    assert banner.endswith(str(run))
    for noise in ("OpenGL.acceleratesupport", "[absl]", "MUJOCO_GL="):
        assert noise not in first.stdout + first.stderr
    hydra_before = _digest(run / ".hydra")
    run_before = _digest(run)
    restarted = run_cli("msvf_rl.train", *SMALL, "epochs=1", f"hydra.run.dir={run}", cwd=tmp_path, timeout=300)
    assert error_line(restarted) == (
        f"msvf_rl.train: error: hydra.run.dir={run} already holds a run trained to epoch 1; a new run would "
        f"overwrite it: continue it with python -m msvf_rl.train resume={run}, or give another hydra.run.dir "
        "(nothing was written)")
    quoted = run_cli("msvf_rl.train", *SMALL, "epochs=1", f"hydra.run.dir='{run}'", cwd=tmp_path, timeout=300)
    assert error_line(quoted) == error_line(restarted)  # Hydra's quoting, as quote_override writes it
    assert _digest(run) == run_before
    refused = run_cli("msvf_rl.train", f"resume={run}", "env=box3d", "ppo.lr_actor=1e-3", cwd=tmp_path, timeout=300)
    assert (f"resume= continues {run} with its own configuration: env, ppo.lr_actor cannot change "
            "(only epochs, threads, progress may be given)") in error_line(refused)

    resumed = run_cli("msvf_rl.train", f"resume={run}", "epochs=4", cwd=tmp_path, check_rc=0)
    assert f"msvf_rl.train: resuming box2d/msvf_residual seed 0 with ppo, epochs=4, threads=1, in {run}" in resumed.stdout
    assert [p.name for p in tmp_path.iterdir()] == ["run"]
    assert _digest(run / ".hydra") == hydra_before  # the original run's Hydra record is kept
    header, rows = _csv(run / "metrics.csv")
    assert list(header[-2:]) == list(EVAL_COLUMNS)
    assert [r["epoch"] for r in rows] == ["1", "2", "3", "4"]
    # Evaluated: the last epoch of each call (1, 4) and every eval_every=2; the others empty.
    assert [r["eval_success"] != "" for r in rows] == [True, True, False, True]
    # progress=false still reports each snapshot epoch, on the console and in <run>/train.log
    assert "epoch 1/1: " in first.stdout and "evaluation (4 episodes) success " in first.stdout
    logged = re.findall(r"epoch (\d+/\d+): .*evaluation \(4 episodes\)", (run / "train.log").read_text())
    assert logged == ["1/1", "2/4", "4/4"]
    assert [r["eval_steps"] != "" for r in rows] == [True, True, False, True]
    assert float(rows[1]["eval_success"]) == json.loads((run / "eval" / "train_epoch_2.json").read_text())["success_rate"]
    after = _digest(run)
    again = run_cli("msvf_rl.train", f"resume={run}", "epochs=4", cwd=tmp_path, check_rc=0)
    assert (f"{run} already finished its epochs=4; nothing to train (resume={run} epochs=<more than 4> "
            "trains on)") in again.stderr
    assert _digest(run) == after


def test_ctrl_c_ends_with_one_line_and_an_intact_checkpoint(tmp_path):
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "msvf_rl.train", *SMALL, "epochs=1000", "eval_episodes=0", f"hydra.run.dir={run}"],
        cwd=tmp_path, env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        wait_for_checkpoint(proc, run, epoch=1)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err  # not a traceback
    epoch = _final_state(run)["epoch"]
    assert lines[0] == (f"msvf_rl.train: interrupted; {run / 'checkpoint.pt'} holds epoch {epoch}: "
                        f"continue with python -m msvf_rl.train resume={run}")
    _, rows = _csv(run / "metrics.csv")
    assert int(rows[-1]["epoch"]) >= epoch  # the checkpoint matches (or trails) the metrics


def test_evaluate_epoch_last_and_n(tmp_path):
    from msvf_rl.training.config import ConfigError
    from msvf_rl.training.run_files import CheckpointError, select_epoch

    snaps = {50: tmp_path / "epoch_50.pt", 100: tmp_path / "epoch_100.pt"}
    assert select_epoch("last", snaps, tmp_path) == 100
    assert select_epoch("50", snaps, tmp_path) == 50
    with pytest.raises(CheckpointError, match=r"epoch=300 has no snapshot .* available: \[50, 100\] \(or epoch=last\)"):
        select_epoch("300", snaps, tmp_path)
    with pytest.raises(ConfigError, match="epoch=latest is not valid; give a snapshot epoch .* or epoch=last"):
        select_epoch("latest", snaps, tmp_path)


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_disk_full_is_one_line_and_the_last_checkpoint_survives(tmp_path):
    """The second checkpoint write lands on a full disk (/dev/full), through the real writer."""
    run = tmp_path / "run"
    child = """
import os, runpy, sys, tempfile
real, writes = tempfile.mkstemp, []
def mkstemp(prefix="", dir=None, **kw):
    fd, path = real(prefix=prefix, dir=dir, **kw)
    if prefix == ".checkpoint.pt.":
        writes.append(path)
        if len(writes) >= 2:
            os.close(fd)
            fd = os.open("/dev/full", os.O_WRONLY)
    return fd, path
tempfile.mkstemp = mkstemp
sys.argv = ["msvf_rl.train", *sys.argv[1:]]
runpy.run_module("msvf_rl.train", run_name="__main__", alter_sys=True)
"""
    proc = subprocess.run([sys.executable, "-c", child, *SMALL, "epochs=3", "eval_episodes=0", f"hydra.run.dir={run}"],
                          cwd=tmp_path, env=cli_env(), capture_output=True, text=True, timeout=900)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 1 and len(lines) == 1, proc.stderr
    assert lines[0] == (f"msvf_rl.train: error: disk full while writing {run / 'checkpoint.pt'} (its previous "
                        f"version, if any, is intact); free some space, then continue with "
                        f"python -m msvf_rl.train resume={run}")
    assert _final_state(run)["epoch"] == 1
    assert not [p for p in run.iterdir() if p.name.startswith(".checkpoint.pt.")]  # no temp file left


def test_python_dash_m_msvf_rl_lists_the_commands_and_runs_one(tmp_path):
    """``python -m msvf_rl`` was "No module named msvf_rl.__main__". It lists every command
    (each one a module that exists), refuses an unknown one naming the commands, and
    ``python -m msvf_rl <command> args`` is ``python -m msvf_rl.<command> args``."""
    from msvf_rl.__main__ import COMMANDS

    listing = run_cli("msvf_rl", check_rc=0).stdout
    for name, (module, _) in COMMANDS.items():
        assert importlib.util.find_spec(module) is not None, module
        assert re.search(rf"^  {name} ", listing, re.M), listing
    assert error_line(run_cli("msvf_rl", "trian")) == (
        f"msvf_rl: error: unknown command 'trian' (did you mean 'train'?); the commands are: {', '.join(COMMANDS)}")
    # The command's own check answers, with the command's own name, and nothing is written.
    line = error_line(run_cli("msvf_rl", "train", "seed=-2", f"hydra.run.dir={tmp_path / 'run'}", timeout=300))
    assert line == "msvf_rl.train: error: seed=-2 is not valid; it must be an integer in [0, 2**63)", line
    assert not (tmp_path / "run").exists()
    assert "python -m msvf_rl.train [group=option ...]" in run_cli("msvf_rl", "train", "--help", check_rc=0).stdout


@pytest.mark.parametrize("module, args, expected", [
    ("msvf_rl.evaluate", ["noise_scale=nan"], "noise_scale=nan is not valid; it must be a finite number"),
    ("msvf_rl.demos", ["env=box2d", "noise=inf"], "noise=inf is not valid; it must be a finite number"),
    ("msvf_rl.evaluate", ["num_envs=0"], "num_envs=0 is not valid; it must be > 0"),  # was the env's ValueError
])
def test_a_bad_number_of_the_other_commands_is_one_line(module, args, expected, tmp_path):
    run = REPO / "docs/results/runs/box2d_baseline/msvf_residual/seed_0"
    args = [f"run={run}", *args] if module == "msvf_rl.evaluate" else [*args, f"out={tmp_path / 'demos'}"]
    line = error_line(run_cli(module, *args, timeout=300))
    assert line == f"{module}: error: {expected}", line
    assert not any(tmp_path.iterdir())


def test_an_experiment_without_multirun_says_it_trains_one_run(tmp_path):
    """``+experiment=vic`` without -m trains one run with the config's own env and policy, which
    is easily taken for the 12-run sweep: a note says so before the run starts (here the task
    check refuses a bad start region right after it, so nothing trains)."""
    proc = run_cli("msvf_rl.train", "+experiment=vic", "seed=3", "+env.start_region.q=[0,1]",
                   f"hydra.run.dir={tmp_path / 'run'}", timeout=300)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2 and len(lines) == 2, proc.stderr
    assert lines[0] == ("msvf_rl.train: note: +experiment=vic is a sweep of 12 runs (over env and policy); without -m "
                        "this trains one run with the config's own env and policy. Add -m to run the sweep.")
    assert "unknown start_region key 'q'" in lines[1]
    assert not (tmp_path / "run").exists()


def test_a_sac_run_shorter_than_its_warm_up_says_it_will_not_update(tmp_path, capsys):
    """SAC takes no update before sac.warmup_frames: ``algo=sac epochs=2`` (2,000 of 5,000
    frames) evaluated the initial policy and read like training. The precheck says so (after
    its refusals: a run that does not start gets its error line alone); a run past the warm-up
    gets no note."""
    from msvf_rl.train import precheck

    assert precheck(["algo=sac", "epochs=2", f"hydra.run.dir={tmp_path / 'run'}"]) == []
    assert capsys.readouterr().err.startswith(
        "msvf_rl.train: note: algo=sac takes no update before sac.warmup_frames=5000 frames; this run collects "
        "2000 (epochs=2 x num_envs=50 x sac.horizon=20)")
    assert precheck(["algo=sac", "epochs=2", "sac.warmup_frames=2000", f"hydra.run.dir={tmp_path / 'run'}"]) == []
    assert "note:" not in capsys.readouterr().err
    refused = run_cli("msvf_rl.train", "algo=sac", "epochs=2", "+env.start_region.q=[0,1]",
                      f"hydra.run.dir={tmp_path / 'run'}", timeout=300)
    assert error_line(refused).startswith("msvf_rl.train: error: env=box2d: unknown start_region key 'q'")
    assert not (tmp_path / "run").exists()
