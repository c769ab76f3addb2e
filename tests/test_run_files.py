"""Run files: metrics.csv's fixed header, file permissions, a full disk."""

from __future__ import annotations

import csv
import errno
import os
import stat
from pathlib import Path

import pytest
import torch

from msvf_rl.training import run_files
from msvf_rl.training.run_files import CSVLog, DiskFullError, atomic_torch_save, atomic_write_text

FIELDS = ["epoch", "success", "loss_critic", "eval_success", "eval_steps"]


def _read(path):
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        return reader.fieldnames, list(reader)


def test_metrics_header_is_fixed_and_unevaluated_cells_are_empty(tmp_path):
    log = CSVLog(tmp_path / "metrics.csv", FIELDS)
    log.write({"epoch": 1, "success": 0.5, "loss_critic": 1.0})
    log.write({"epoch": 2, "success": 0.6, "loss_critic": 0.9, "eval_success": 0.75, "eval_steps": 80.0})
    header, rows = _read(tmp_path / "metrics.csv")
    assert header == FIELDS  # from the configuration, not from the first row (which had no eval)
    assert rows[0]["eval_success"] == "" and rows[0]["eval_steps"] == ""
    assert rows[1]["eval_success"] == "0.75" and rows[1]["eval_steps"] == "80.0"
    with pytest.raises(ValueError, match=r"\['surprise'\] that are not columns"):
        log.write({"epoch": 3, "surprise": 1.0})


def test_resume_of_an_old_header_keeps_every_row_and_column(tmp_path):
    # A file written before the header was fixed: no eval columns, one column no longer logged,
    # and a row of an epoch after the checkpoint (lost with the kill).
    path = tmp_path / "metrics.csv"
    path.write_text("epoch,success,old_metric\n1,0.5,7\n2,0.6,8\n3,0.7,9\n")
    log = CSVLog(path, FIELDS, resume_epoch=2)
    log.write({"epoch": 3, "success": 0.8, "loss_critic": 0.1, "eval_success": 1.0, "eval_steps": 50.0})
    header, rows = _read(path)
    assert header == FIELDS + ["old_metric"]
    assert [r["epoch"] for r in rows] == ["1", "2", "3"]
    assert [r["old_metric"] for r in rows] == ["7", "8", ""]
    assert rows[0]["eval_success"] == "" and rows[2]["eval_success"] == "1.0"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp file left


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o027, 0o640), (0o002, 0o664)])
def test_run_files_follow_the_umask(umask, mode, tmp_path):
    old = os.umask(umask)
    try:
        atomic_write_text(tmp_path / "config.yaml", "a: 1\n")
        atomic_torch_save({"x": torch.zeros(2)}, tmp_path / "checkpoint.pt")
    finally:
        os.umask(old)
    for name in ("config.yaml", "checkpoint.pt"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == mode, name


def _full_disk(monkeypatch):
    """Every file the atomic writer opens behaves like a full disk (/dev/full: ENOSPC)."""
    real_fdopen = os.fdopen

    def fdopen(fd, mode="r", *args, **kwargs):
        os.close(fd)
        return real_fdopen(os.open("/dev/full", os.O_WRONLY), mode, *args, **kwargs)

    monkeypatch.setattr(run_files.os, "fdopen", fdopen)


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_disk_full_names_the_file_and_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    atomic_torch_save({"epoch": 1}, path)
    before = path.read_bytes()
    _full_disk(monkeypatch)
    # torch.save reports it as "RuntimeError: [enforce fail at inline_container.cc]".
    with pytest.raises(DiskFullError, match=f"disk full while writing {path}") as exc:
        atomic_torch_save({"epoch": 2, "w": torch.zeros(10_000)}, path)
    assert exc.value.errno == errno.ENOSPC
    with pytest.raises(DiskFullError, match="disk full while writing .*metrics.json"):
        atomic_write_text(tmp_path / "metrics.json", "x" * 100_000)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]  # no temp file left


def test_other_write_errors_are_not_called_disk_full(tmp_path):
    def fails(f):
        raise OSError(errno.EIO, "Input/output error")

    with pytest.raises(OSError, match="Input/output error") as exc:
        run_files.atomic_write_bytes(tmp_path / "x", fails)
    assert not isinstance(exc.value, DiskFullError)


# A checkpoint.pt (and config.yaml) of an ablation run trained at 8a1780b, before the critic became
# torchrl's MLP; env state and carrier stripped to keep it small. Kept under tests/ because the
# archive drops a run's checkpoint once the run is complete.
ARCHIVED_CHECKPOINT_RUN = Path(__file__).resolve().parent / "data/old_critic_run"


def test_archived_checkpoint_resumes_into_todays_models():
    """checkpoint.pt written while the critic was msvf_rl's MLPResidual (parameters
    ``module.net.net.<i>``) loads into today's torchrl MLP critic, which then computes the same
    values as the archived network."""
    from omegaconf import OmegaConf
    from tensordict import TensorDict
    from torchrl.modules import ValueOperator
    from torchrl.modules.value_norm import RunningValueNorm

    from msvf_rl.build import DenormalisedValue, build_models, policy_keys
    from msvf_rl.modules import MLPResidual
    from msvf_rl.training.checkpoint import load_resume_state, restore_weights
    from msvf_rl.training.config import TrainConfig
    from msvf_rl.training.ppo import make_update

    state = load_resume_state(ARCHIVED_CHECKPOINT_RUN)
    assert any(k.startswith("module.net.net.") for k in state["critic"])  # the old layout
    cfg = OmegaConf.merge(OmegaConf.structured(TrainConfig), run_files.load_run_config(ARCHIVED_CHECKPOINT_RUN))
    info = state["info"]
    actor, critic, value_norm = build_models(cfg, info)
    optim = make_update(cfg, info, actor, critic, value_norm).optim
    assert restore_weights(state, actor, critic, optim) == (state["epoch"], state["frames"], state["elapsed"])

    keys = policy_keys(cfg)
    old = ValueOperator(DenormalisedValue(MLPResidual(info["pose_dim"], 1, zero_init=False), RunningValueNorm(shape=1)),
                        in_keys=list(keys))
    old.load_state_dict(state["critic"])
    pose = torch.cat([torch.randn(64, 3) * 0.2, torch.nn.functional.normalize(torch.randn(64, 4), dim=-1)], -1)
    td = TensorDict({"pose": pose}, [64])
    assert torch.equal(critic(td.clone())["state_value"], old(td.clone())["state_value"])
