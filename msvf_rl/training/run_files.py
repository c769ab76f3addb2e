"""Files of a run directory: metadata, atomic checkpoints, CSV metrics.

Layout of ``<run_dir>``::

    config.yaml        resolved TrainConfig
    versions.json      python and package versions
    git.json           commit and dirty flag of the msvf_rl source tree
    metrics.csv        one row per epoch, columns fixed by the config (training.logs.metrics_columns)
    checkpoint.pt      full training state after the last finished epoch (atomic)
    policy/epoch_N.pt  policy snapshots every eval_every epochs
    eval/epoch_N[_det][_noiseS][_tag].json   evaluation results

Files are written atomically (``atomic_write_bytes``) with the permissions the user's umask
gives, and a full disk is reported as ``DiskFullError`` naming the file.
"""

from __future__ import annotations

import csv
import errno
import io
import json
import os
import platform
import re
import subprocess
import tempfile
from importlib import metadata
from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf

PACKAGES = ("torch", "torchrl", "tensordict", "mujoco", "dm-control", "hydra-core", "numpy", "msvf_rl")


def result_path(run_dir: Path, epoch: int, deterministic: bool, tag: str = "", noise_scale: float = 1.0) -> Path:
    """Where ``msvf_rl.evaluate`` writes one snapshot's result:
    eval/epoch_N[_det][_noise<scale>][_tag].json."""
    name = (f"epoch_{epoch}" + ("_det" if deterministic else "")
            + (f"_noise{noise_scale:g}" if noise_scale != 1.0 else "") + (f"_{tag}" if tag else ""))
    return Path(run_dir) / "eval" / f"{name}.json"


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, truncated or not a msvf_rl training state."""


class DiskFullError(OSError):
    """A run file could not be written for lack of space; the previous version is intact."""


def _current_umask() -> int:
    """The process's umask. Linux shows it in /proc (read-only, so safe beside threads that
    create files); elsewhere os.umask is the only way to read it, and it sets one: put back."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _is_disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` or an exception it was raised from is "no space left" (or "quota
    exceeded"). torch.save reports a failed write as ``RuntimeError: [enforce fail at
    inline_container.cc]`` raised while handling the OSError, so the chain is searched."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def atomic_write_bytes(path: Path, write) -> None:
    """Write through a temporary file in the same directory and rename it into place, so a
    kill at any moment leaves either the old file or the new one, never a torn one. A full
    disk raises DiskFullError naming the file (the old file is left as it was)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        # mkstemp creates its files with mode 0600; a run file should be as readable as any
        # file the user writes (lab mates reading a shared run).
        os.chmod(tmp, 0o666 & ~_current_umask())
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if _is_disk_full(exc):
            raise DiskFullError(errno.ENOSPC, f"disk full while writing {path} (its previous version, if any, "
                                "is intact)") from exc
        raise


def atomic_torch_save(obj: Any, path: Path) -> None:
    atomic_write_bytes(path, lambda f: torch.save(obj, f))


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, lambda f: f.write(text.encode()))


def load_checkpoint(path: Path, required=("format",)) -> dict:
    """Load a checkpoint written by ``atomic_torch_save`` with a clear error when it is
    missing or corrupt."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises several types for truncated/garbage files
        reason = str(exc).split(". ")[0]  # torch's zip reader appends a paragraph of advice
        raise CheckpointError(
            f"checkpoint {str(path)!r} is corrupt or not a torch file ({type(exc).__name__}: {reason})"
        ) from None
    if not isinstance(state, dict) or any(k not in state for k in required):
        raise CheckpointError(f"checkpoint {str(path)!r} is not a msvf_rl checkpoint (missing {required})")
    return state


# SAC's transitions, one file per epoch (msvf_rl.training.sac): a resume refills its buffer from them.
REPLAY_DIR = "replay"


def replay_chunks(run_dir: Path) -> dict[int, Path]:
    """Epoch -> ``replay/epoch_N.pt`` of a run directory."""
    chunks = {}
    for path in (Path(run_dir) / REPLAY_DIR).glob("epoch_*.pt"):
        n = epoch_of(path)
        if n is not None:
            chunks[n] = path
    return chunks


def missing_replay(chunks: dict[int, Path], epoch: int) -> list[int]:
    """The epochs up to ``epoch`` that ``chunks`` (``replay_chunks``) lacks: a resume to
    ``epoch`` needs none missing (the archive of a study does not keep them)."""
    return [n for n in range(1, epoch + 1) if n not in chunks]


def checkpoint_epoch(run_dir: Path) -> int | None:
    """The epoch ``run_dir/checkpoint.pt`` holds; None where there is none or it does not load."""
    try:
        return int(load_checkpoint(Path(run_dir) / "checkpoint.pt", required=("format", "epoch"))["epoch"])
    except CheckpointError:
        return None


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def git_state() -> dict[str, Any]:
    src = Path(__file__).resolve().parents[2]
    def run(*args):
        return subprocess.run(["git", *args], cwd=src, capture_output=True, text=True, timeout=10)
    try:
        head = run("rev-parse", "HEAD")
        if head.returncode != 0:
            return {"commit": None, "dirty": None, "note": "not a git checkout"}
        dirty = run("status", "--porcelain", "--untracked-files=no").stdout.strip() != ""
        return {"commit": head.stdout.strip(), "dirty": dirty}
    except (OSError, subprocess.TimeoutExpired) as exc:
        return {"commit": None, "dirty": None, "note": str(exc)}


def write_run_metadata(run_dir: Path, cfg) -> None:
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    atomic_write_text(run_dir / "versions.json", json.dumps(package_versions(), indent=2))
    atomic_write_text(run_dir / "git.json", json.dumps(git_state(), indent=2))


def load_run_config(run_dir: Path):
    path = Path(run_dir) / "config.yaml"
    if not path.is_file():
        raise CheckpointError(f"{str(run_dir)!r} is not a run directory (no config.yaml)")
    return OmegaConf.load(path)


class CSVLog:
    """Per-epoch metrics under a header fixed before the first row (``training.logs.metrics_columns``):
    a column a row does not fill (the evaluation columns outside snapshot epochs) is an empty
    cell, never a column dropped from the file.

    An existing file (a resumed run) keeps its rows, except those of epochs after
    ``resume_epoch``: written after the checkpoint, then lost with the kill, so the file
    matches the state. Its header becomes ``fields`` plus any old column not in it (a file
    written by an earlier version may lack columns; no old data is dropped), rewritten
    atomically."""

    def __init__(self, path: Path, fields: list[str], resume_epoch: int | None = None):
        self.path = Path(path)
        self.fields = list(fields)
        rows = []
        if self.path.is_file():
            with open(self.path, newline="") as f:
                reader = csv.DictReader(f)
                rows = [r for r in reader if resume_epoch is None or int(r["epoch"]) <= resume_epoch]
                self.fields += [c for c in reader.fieldnames or [] if c not in self.fields]
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=self.fields, restval="")
        w.writeheader()
        w.writerows(rows)
        atomic_write_text(self.path, buf.getvalue())

    def write(self, row: dict[str, Any]) -> None:
        extra = [k for k in row if k not in self.fields]
        if extra:
            raise ValueError(f"metrics row has keys {extra} that are not columns of {self.path} "
                             f"({', '.join(self.fields)}); add them to msvf_rl.training.logs.metrics_columns")
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.fields, restval="").writerow(row)


def read_metrics(run_dir: Path) -> list[dict[str, float]]:
    path = Path(run_dir) / "metrics.csv"
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in r.items() if v not in ("", None)} for r in csv.DictReader(f)]


def epoch_of(path: str | Path, prefix: str = "epoch_") -> int | None:
    """N of an untagged ``<prefix>N.<ext>`` run file (``policy/epoch_N.pt``,
    ``eval/epoch_N.json``, ``eval/train_epoch_N.json`` with ``prefix="train_epoch_"``); None for
    any other name, e.g. a tagged result ``epoch_N_det.json``. The one parser of these names."""
    m = re.fullmatch(rf"{re.escape(prefix)}(\d+)\.[A-Za-z0-9]+", Path(path).name)
    return int(m.group(1)) if m else None


def is_snapshot_epoch(cfg, epoch: int) -> bool:
    """Whether training writes ``policy/epoch_N.pt`` (and evaluates it) after ``epoch``: every
    ``eval_every`` epochs and the last one."""
    return epoch % cfg.eval_every == 0 or epoch == cfg.epochs


def snapshots(run_dir: Path) -> dict[int, Path]:
    """``{epoch: path}`` of a run's policy snapshots (``policy/epoch_N.pt``), in epoch order."""
    found = {epoch_of(p): p for p in (Path(run_dir) / "policy").glob("epoch_*.pt")}
    return dict(sorted((e, p) for e, p in found.items() if e is not None))


def select_epoch(epoch, snaps: dict, run_dir) -> int:
    """The snapshot a command's ``epoch=`` names: N (an int or its string), ``last`` or None
    (the latest snapshot, whatever the run's length). ``snaps``: :func:`snapshots`."""
    from msvf_rl.training.config import ConfigError

    if epoch is None or str(epoch) == "last":
        return max(snaps)
    try:
        n = int(str(epoch))
    except ValueError:
        raise ConfigError(f"epoch={epoch} is not valid; give a snapshot epoch (available: {list(snaps)}) "
                          "or epoch=last") from None
    if n not in snaps:
        raise CheckpointError(f"epoch={n} has no snapshot in {run_dir}; available: {list(snaps)} (or epoch=last)")
    return n


def load_run_snapshot(run_dir: Path, epoch: int | str | None = None):
    """``(cfg, epoch, state)``: a run's resolved, validated training config and its policy
    snapshot ``epoch`` (N, ``last`` or None: the last; :func:`select_epoch`). Raises
    CheckpointError naming what is missing."""
    from msvf_rl.training.config import TrainConfig, validate_config

    run_dir = Path(run_dir)
    cfg = OmegaConf.merge(OmegaConf.structured(TrainConfig), load_run_config(run_dir))
    validate_config(cfg)
    snaps = snapshots(run_dir)
    if not snaps:
        raise CheckpointError(f"{str(run_dir)!r} has no policy snapshots (policy/epoch_N.pt)")
    epoch = select_epoch(epoch, snaps, run_dir)
    return cfg, epoch, load_checkpoint(snaps[epoch], required=("format", "actor"))
