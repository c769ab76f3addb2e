"""The commands the docs give are commands the CLIs accept: every ``key=value`` a README,
ARCHITECTURE or benchmarks line passes to ``python -m msvf_rl.<cli>`` is a key of that CLI's
schema, and every documented training command composes and validates (a renamed option
would otherwise live on in the docs until a user pasted it)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = ("README.md", "docs/ARCHITECTURE.md", "docs/benchmarks.md", "docs/results/priors_from_demos.md")
COMMAND = re.compile(r"python -m msvf_rl\.(train|evaluate|record|demos|pretrain|export)\b([^\n`#|]*)")


def documented_commands() -> list[tuple[str, str, list[str]]]:
    """(where, cli, arguments) of every documented command line (continuation lines joined;
    ``[key=value]`` optional arguments unwrapped; a trailing comment or table cell cut)."""
    out = []
    for name in DOCS:
        text = (REPO / name).read_text().replace("\\\n", " ")
        for m in COMMAND.finditer(text):
            try:
                words = shlex.split(m.group(2))
            except ValueError:  # an unbalanced quote: prose, not a command
                continue
            words = [w.strip("[]") if w.startswith("[") else w for w in words]
            out.append((f"{name}: python -m msvf_rl.{m.group(1)}{m.group(2).rstrip()}", m.group(1), words))
    return out


COMMANDS = documented_commands()


def _schema(cli: str):
    from msvf_rl.training.config import EvaluateConfig, RecordConfig, TrainConfig

    if cli == "demos":
        from msvf_rl.demos.__main__ import DemosConfig as schema
    elif cli == "pretrain":
        from msvf_rl.pretrain import PretrainConfig as schema
    else:
        schema = {"train": TrainConfig, "evaluate": EvaluateConfig, "record": RecordConfig}[cli]
    return schema


def test_the_docs_give_commands_for_every_cli():
    assert {cli for _, cli, _ in COMMANDS} >= {"train", "evaluate", "record", "demos", "pretrain", "export"}
    assert len(TRAIN_JOBS) >= 10


@pytest.mark.parametrize("where,cli,words", COMMANDS, ids=[w for w, _, _ in COMMANDS])
def test_every_documented_option_is_one_the_cli_takes(where, cli, words, capsys):
    from msvf_rl.training.cli import check_overrides

    pairs = [w for w in words if "=" in w and not w.startswith("-")]
    if cli == "export":
        from msvf_rl.export import _OPTIONS

        unknown = [w for w in pairs if w.split("=", 1)[0] not in _OPTIONS]
        assert not unknown, f"{where}: {unknown} not among {list(_OPTIONS)}"
        return
    from msvf_rl.training.config import CONFIG_GROUPS

    groups = CONFIG_GROUPS if cli == "train" else ()
    try:
        check_overrides(f"msvf_rl.{cli}", pairs, _schema(cli), groups=groups)
    except SystemExit:
        pytest.fail(f"{where}\n{capsys.readouterr().err}")


def _first_job(words: list[str]) -> list[str] | None:
    """A sweep's first job (``a,b`` -> ``a``, ``'range(3)'`` -> ``0``); None for a line that needs
    a run or a file that the docs only name (resume, placeholders)."""
    job = []
    for w in words:
        if w.startswith("-") or "=" not in w:
            continue
        key, _, value = w.partition("=")
        if "<" in value or key == "resume":
            return None
        r = re.fullmatch(r"range\((\d+)(?:,\s*\d+)*\)", value)
        if r:
            value = "0" if "," not in value else r.group(1)
        elif "," in value and not value.startswith("["):
            value = value.split(",")[0]
        job.append(f"{key}={value}")
    return job


TRAIN_JOBS = [(w, job) for w, cli, ws in COMMANDS if cli == "train" and (job := _first_job(ws)) is not None]


@pytest.mark.parametrize("where,job", TRAIN_JOBS, ids=[w for w, _ in TRAIN_JOBS])
def test_every_documented_training_command_composes_and_validates(where, job):
    """Composed as ``msvf_rl.train`` composes it, the ``hydra`` node (launcher) included."""
    import msvf_rl
    from msvf_rl.training.config import check_algo_overrides

    try:
        cfg = msvf_rl.compose_config(job, return_hydra_config=True)
        check_algo_overrides(cfg, {w.split("=", 1)[0] for w in job})
    except Exception as exc:  # noqa: BLE001 - the message is the test's report
        pytest.fail(f"{where}\n{type(exc).__name__}: {exc}")
