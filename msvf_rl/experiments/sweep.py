"""Resumable grids of training runs for benchmarks and reproduction scripts.

Each run lives in a fixed directory; invoking a grid again skips finished runs, resumes
interrupted ones (from their last epoch checkpoint) and starts missing ones, so a grid can be
spread over several sittings. Training and evaluation run as subprocesses of the public
commands, so every number has the exact command that produced it.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

import torch
from omegaconf import OmegaConf

from msvf_rl.training.run_files import checkpoint_epoch, missing_replay, replay_chunks, result_path

TRAIN_COMMANDS = "train_commands.json"  # a run's training commands, kept with it in the archive


def finished_epochs(run_dir: Path) -> int:
    return checkpoint_epoch(run_dir) or 0


def run_logged(cmd: list[str], log: Path) -> None:
    """Run ``cmd`` with its output appended to ``log``; a non-zero exit raises ``RuntimeError``."""
    log.parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    with open(log, "a") as f:
        f.write(f"\n$ {shlex.join(cmd)}\n")
        f.flush()
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env)
        with _ends_with_parent(proc):
            returncode = proc.wait()
    if returncode != 0:
        raise RuntimeError(f"command failed ({returncode}): {shlex.join(cmd)}; see {log}")


@contextmanager
def _ends_with_parent(proc: subprocess.Popen, grace_s: float = 60.0):
    """Stop ``proc`` when the sitting that started it stops (``kill <pid>``, Ctrl-C, an error):
    left running, a killed sitting's training would go on writing its run directory beside the
    next sitting's. A SIGTERM becomes ``SystemExit(143)`` for as long as ``proc`` runs, so this
    ``finally`` runs; the child gets SIGTERM, then SIGKILL after ``grace_s``. The run resumes from
    its last epoch checkpoint."""
    main = threading.current_thread() is threading.main_thread()
    previous = signal.getsignal(signal.SIGTERM) if main else None

    def _exit(signum, frame):
        raise SystemExit(128 + signum)

    if main:
        signal.signal(signal.SIGTERM, _exit)
    try:
        yield
    finally:
        if main:
            signal.signal(signal.SIGTERM, previous)
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def train_command(run_dir: Path, overrides: list[str]) -> list[str]:
    return [sys.executable, "-m", "msvf_rl.train", *overrides, f"hydra.run.dir={run_dir}", "progress=false"]


def unresumable_restored(run_dir: Path, epoch: int) -> list[int]:
    """The replay epochs an off-policy run restored from an archive (it holds the archive's
    ``train_commands.json``) lacks to resume at ``epoch``; [] for any other run (a run trained
    here with missing chunks is not removed: its resume fails and names them)."""
    if not (run_dir / TRAIN_COMMANDS).is_file() or not (run_dir / "config.yaml").is_file():
        return []
    algo = (OmegaConf.load(run_dir / "config.yaml").get("algo") or {}).get("name", "ppo")
    return missing_replay(replay_chunks(run_dir), epoch) if algo == "sac" else []


class TrainingStep(NamedTuple):
    """What a sitting does to bring a run to its epochs: ``action`` is 'done', 'resume',
    'start' or 'anew' (restored without its replay buffer: removed and trained from epoch 0);
    ``command`` the training command ([] when done); ``have`` the epochs its checkpoint holds;
    ``missing`` the replay epochs an 'anew' run lacks."""
    action: str
    command: list[str]
    have: int
    missing: list[int]


def next_training(run_dir: Path, overrides: list[str], epochs: int, stamp: str) -> TrainingStep:
    """The training step ``ensure_trained`` takes for ``run_dir`` (and ``--dry-run`` lists),
    touching nothing; ``stamp`` names a resume's hydra dir."""
    have = finished_epochs(run_dir)
    if have >= epochs:
        return TrainingStep("done", [], have, [])
    missing = unresumable_restored(run_dir, have) if have > 0 else []
    if have > 0 and not missing:
        return TrainingStep("resume", [sys.executable, "-m", "msvf_rl.train", f"resume={run_dir}",
                                       f"epochs={epochs}", f"hydra.run.dir={run_dir}/.resume/{stamp}",
                                       "progress=false"], have, [])
    return TrainingStep("anew" if missing else "start", train_command(run_dir, [*overrides, f"epochs={epochs}"]),
                        have, missing)


def ensure_trained(run_dir: Path, overrides: list[str], epochs: int) -> str:
    """Train ``run_dir`` to ``epochs`` epochs; returns 'done', 'resumed' or 'started'."""
    run_dir = Path(run_dir)
    step = next_training(run_dir, overrides, epochs, str(int(time.time())))
    if step.action == "done":
        return "done"
    if step.action == "anew":
        # The archive keeps a SAC run's checkpoint but not its replay chunks (tens of MB), so a
        # working copy restored from it cannot resume; the archive keeps this copy's files.
        print(f"[{run_dir}] restored from the archive at epoch {step.have} without its replay "
              f"buffer (epochs {step.missing[0]}-{step.missing[-1]}): training it again from epoch 0", flush=True)
        shutil.rmtree(run_dir)
    run_logged(step.command, run_dir.parent / f"{run_dir.name}.log")
    return "resumed" if step.action == "resume" else "started"


def evaluate_args(run_dir: Path, epoch: int | str, episodes: int, deterministic: bool = False,
                  extra: list[str] | None = None, tag: str = "", noise_scale: float = 1.0) -> list[str]:
    """``python`` arguments of the ``msvf_rl.evaluate`` call behind ``ensure_evaluated``."""
    return ["-m", "msvf_rl.evaluate", f"run={run_dir}", f"epoch={epoch}", f"episodes={episodes}",
            f"deterministic={str(deterministic).lower()}",
            *([f"noise_scale={noise_scale:g}"] if noise_scale != 1.0 else []),
            *(extra or []), *([f"tag={tag}"] if tag else [])]


def ensure_evaluated(run_dir: Path, epoch: int, episodes: int, deterministic: bool = False,
                     extra: list[str] | None = None, tag: str = "", noise_scale: float = 1.0) -> dict:
    """Evaluation result of one snapshot (computed once, then read from its JSON file)."""
    path = result_path(run_dir, epoch, deterministic, tag, noise_scale)
    if path.is_file():
        res = json.loads(path.read_text())
        if res.get("episodes") == episodes:
            return res
    run_logged([sys.executable, *evaluate_args(run_dir, epoch, episodes, deterministic, extra, tag, noise_scale)],
         Path(run_dir).parent / f"{Path(run_dir).name}.eval.log")
    return json.loads(path.read_text())


def wall_minutes(run_dir: Path) -> float:
    state = torch.load(Path(run_dir) / "checkpoint.pt", map_location="cpu", weights_only=False)
    return state["elapsed"] / 60.0
