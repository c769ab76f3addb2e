"""Shared command-line plumbing of the Hydra entry points: one clear error line, no traceback,
for bad overrides and bad configurations."""

from __future__ import annotations

import re
import signal
import sys
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import get_type_hints

from msvf_rl.registry import did_you_mean

# A wheel ships conf/ as the package msvf_rl.conf (pyproject.toml); a source checkout (and an
# editable install) has it at the repository root.
_PACKAGED_CONF = Path(__file__).resolve().parents[1] / "conf"
CONF_DIR = str(_PACKAGED_CONF if (_PACKAGED_CONF / "config.yaml").is_file()
               else Path(__file__).resolve().parents[2] / "conf")


def default_sigpipe() -> None:
    """Let a closed pipe (``python -m msvf_rl.train --help | head``) end the command quietly, as
    it ends ``cat``: Python ignores SIGPIPE, so the next write raises BrokenPipeError and prints a
    traceback instead. Called first by every ``python -m msvf_rl...`` entry point, never on import."""
    if hasattr(signal, "SIGPIPE"):  # not on Windows
        signal.signal(signal.SIGPIPE, signal.SIG_DFL)


def fail(prog: str, message: str, code: int = 2):
    print(f"{prog}: error: {message}", file=sys.stderr)
    raise SystemExit(code)


def _schema_keys(schema, prefix: str = "") -> dict[str, object]:
    """Dotted keys of a dataclass schema (nested dataclasses expanded; dict fields open)."""
    out = {}
    hints = get_type_hints(schema)
    for f in fields(schema):
        key = prefix + f.name
        tp = hints[f.name]
        out[key] = tp
        if is_dataclass(tp):
            out.update(_schema_keys(tp, key + "."))
    return out


def _is_open_dict(tp) -> bool:
    return getattr(tp, "__origin__", None) is dict


def check_overrides(prog: str, argv: list[str], schema, groups: tuple[str, ...] = (),
                    open_keys: dict[str, tuple[str, ...]] | None = None) -> None:
    """The command-line end of :func:`override_problem`: its message as one error line."""
    problem = override_problem(argv, schema, groups, open_keys)
    if problem:
        fail(prog, problem)


def override_problem(argv, schema, groups: tuple[str, ...] = (),
                     open_keys: dict[str, tuple[str, ...]] | None = None) -> str | None:
    """What is wrong with the override keys (a misspelt key, with the valid keys), or None;
    checked before Hydra runs (and by ``msvf_rl.compose_config``).

    Hydra itself rejects unknown keys of a structured config, but its message does not say
    what the valid keys are, and it accepts any ``+key`` silently (``+ppo.entropy_coeff=0``
    would be ignored): a ``+`` key is checked like any other. Group choices (``env=``, ``policy=``) and values are left to
    Hydra and ``validate_config``, which list their valid options. An open dict field given a
    plain value (evaluate's ``env=box3d``) is refused, naming its keys (``open_keys``) where
    the command knows them: Hydra's own message would suggest ``+env=box3d``, which is wrong too.
    """
    keys = _schema_keys(schema)
    for arg in argv:
        if arg.startswith("-") or "=" not in arg:
            continue
        # "+key" adds a key the config does not hold: only inside an open dict (policy.msvf.*,
        # env.start_region.*) or a group (+experiment=vic) is that meaningful; anywhere else
        # the value would be carried along and never read.
        key, value = arg.split("=", 1)
        key = key.lstrip("+~")
        if key.split("/")[0].split(".")[0] == "hydra":
            continue
        if key in keys and _is_open_dict(keys[key]) and not value.strip().startswith("{"):
            sub = (open_keys or {}).get(key)
            valid = f" ({', '.join(f'{key}.{k}' for k in sub)})" if sub else ""
            return (f"{key}={value} is not valid: {key} holds keys{valid}, given as +{key}.<key>=<value>, "
                    "not a value")
        if key in groups or key in keys:
            continue
        # keys inside an open dict field (e.g. policy.msvf.steps, env.start_region.x)
        if any(key.startswith(k + ".") for k, tp in keys.items() if _is_open_dict(tp)):
            continue
        valid = sorted(set(groups) | {k for k in keys if "." not in k})
        # a truncated key (sac.utd) means the key it begins; otherwise the closest spelling
        prefix = [k for k in keys if k.startswith(key)][:1]
        maybe = f" (did you mean {prefix[0]!r}?)" if prefix else did_you_mean(key, list(keys) + list(groups))
        return f"unknown option {key!r}{maybe}; valid options: {', '.join(valid)}{_sub_keys_hint(keys)}"
    return None


def _sub_keys_hint(keys: dict[str, object]) -> str:
    """How the schema's nested keys are spelt, from the schema itself (train: ``ppo.lr_actor``;
    evaluate has only the open ``env`` dict)."""
    nested = [k for k in keys if k.startswith("ppo.")] or [k for k in keys if "." in k]
    if nested:
        return f" (and their sub-keys, e.g. {nested[0]})"
    open_dicts = [k for k, tp in keys.items() if _is_open_dict(tp)]
    return f" (and keys under {', '.join(open_dicts)})" if open_dicts else ""


def check_composition(prog: str, argv: list[str], config_name: str):
    """Compose the config once before Hydra's own run, so a bad value (``vic=maybe``) or a
    missing group option (``env=box9``) ends with one error line instead of Hydra's report.
    Returns the composed config (None for sweeps (-m), which each job checks itself)."""
    if any(a.startswith("-") for a in argv):
        return None
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    overrides = [a for a in argv if not a.lstrip("+~").startswith("hydra")]
    check_task_group(prog, overrides)
    try:
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3", job_name=prog):
            return compose(config_name=config_name, overrides=overrides)
    except (HydraException, OmegaConfBaseException, ValueError) as exc:
        fail(prog, composition_problem(exc, overrides))


def composition_problem(exc: Exception, overrides: list[str]) -> str:
    """One line for an error of Hydra's compose (``check_composition`` on the command line,
    ``msvf_rl.compose_config`` in Python): a wrong type in the range checks' wording, anything
    else as Hydra's message without its config-search-path report."""
    typed = _wrong_type_line(exc.__cause__, overrides)
    if typed:
        return typed
    text = str(exc).split("Config search path")[0]
    if exc.__cause__ is not None:
        text += "\n" + str(exc.__cause__)
    skip = ("full_key", "object_type", "reference_type", "Set the environment variable")
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith(skip)]
    return " ".join(lines)


# OmegaConf's type-conversion messages, and what the key takes, in this project's wording
_WRONG_TYPE = ((re.compile(r"^Value '(.*)' of type '\w+' could not be converted to Integer"), "an integer"),
               (re.compile(r"^Value '(.*)' of type '\w+' could not be converted to Float"), "a number"),
               (re.compile(r"^Value '(.*)' is not a valid bool"), "true or false"),
               (re.compile(r"^Invalid value assigned: (\w+) is not a ListConfig"), "a list in brackets ([...])"))


def _wrong_type_line(cause, overrides: list[str]) -> str | None:
    """``epochs=abc``: "epochs=abc is not valid; it must be an integer", as the range checks
    word theirs, instead of OmegaConf's "Error merging override ... could not be converted to
    Integer"; an optional key adds "or null". None for any other error."""
    from omegaconf.errors import ValidationError

    if not isinstance(cause, ValidationError) or not cause.full_key:
        return None
    first = str(cause.msg).splitlines()[0]
    for pattern, wanted in _WRONG_TYPE:
        m = pattern.match(first)
        if m is None:
            continue
        given = [a.split("=", 1)[1] for a in overrides if "=" in a and a.split("=", 1)[0].lstrip("+~") == cause.full_key]
        # the key given twice (epochs=abc epochs=5): Hydra stops at the bad one, not the last
        bad = [g for g in given if g.strip("'\"") == m.group(1)]
        # a list item (key[0]) is not on the command line
        value = bad[0] if bad else given[-1] if given else repr(m.group(1))
        try:
            optional = cause.parent_node._get_node(cause.key)._is_optional()
        except Exception:  # a list item, or a node OmegaConf did not attach: no "or null"
            optional = False
        return f"{cause.full_key}={value} is not valid; it must be {wanted}{' or null' if optional else ''}"
    return None


def quote_override(key: str, value: str) -> str:
    """``key='value'`` in Hydra's override grammar: a path may hold characters (spaces, =, ,)
    that Hydra would otherwise parse; inside quotes only the quote itself needs escaping."""
    return f"{key}='" + str(value).replace("'", "\\'") + "'"


def check_task_group(prog: str, overrides: list[str]) -> None:
    """``env=<task>`` picks a file of conf/env/; a task a package installs (entry point) or a
    script registers has none, and Hydra's "Could not find 'env/<task>'" would not say how it
    is chosen: ``env.name=<task>``."""
    from msvf_rl import registry

    for arg in overrides:
        if arg.startswith("env="):
            name = arg.split("=", 1)[1]
            if name in registry.task_names() and not (Path(CONF_DIR) / "env" / f"{name}.yaml").is_file():
                fail(prog, f"env={name}: task {name!r} is registered but has no config file in conf/env/; "
                           f"choose it with env.name={name} (the default env options apply)")


def check_run_target(prog: str, cfg) -> None:
    """``run=`` and ``episodes=`` of the commands that read a training run (evaluate, record,
    plots). Called before Hydra starts, so a missing or wrong ``run=`` ends with one line
    before anything is created."""
    if cfg is None:
        return
    if not cfg.run:
        fail(prog, "run=<run_dir> is required (a directory written by python -m msvf_rl.train)")
    if not (Path(cfg.run) / "config.yaml").is_file():
        what = "does not exist" if not Path(cfg.run).exists() else "is not a run directory (no config.yaml)"
        fail(prog, f"run={cfg.run} {what}; give a directory written by python -m msvf_rl.train")
    check_counts(prog, cfg, ("episodes", "num_envs"))
    if cfg.threads < 0:
        fail(prog, f"threads={cfg.threads} is not valid; it must be >= 0 (0 = torch's default)")
    check_numbers(prog, cfg)


def check_counts(prog: str, cfg, keys: tuple[str, ...]) -> None:
    """Each of ``keys`` that ``cfg`` sets must be > 0 (episode and env counts)."""
    for key in keys:
        if cfg.get(key) is not None and cfg[key] <= 0:
            fail(prog, f"{key}={cfg[key]} is not valid; it must be > 0")


def check_numbers(prog: str, cfg) -> None:
    """The checks every command's options share: the seed, and no NaN or infinite number."""
    from msvf_rl.seeding import seed_problem
    from msvf_rl.training.config import nonfinite_problem

    if "seed" in cfg and (problem := seed_problem(cfg.seed)):
        fail(prog, problem)
    if problem := nonfinite_problem(cfg):
        fail(prog, problem)


HELP_FLAGS = ("-h", "--help")


def print_help_if_asked(prog: str, argv: list[str], doc: str | None, defaults: dict) -> None:
    """``--help`` of the key=value commands (demos, pretrain, export): the module docstring,
    then every key with its default; exits 0. Without it ``--help`` was "not key=value"."""
    if not any(a in HELP_FLAGS for a in argv):
        return
    import re

    from omegaconf import OmegaConf

    # the docstring is reST for the API docs; a terminal shows its text (``x`` and :func:`x` as x)
    text = re.sub(r":(?:class|func|meth|mod|attr):`~?([^`]+)`", r"\1", (doc or "").strip()).replace("``", "")
    print(f"{prog}: {text}\n\nOptions (key=value; defaults):\n\n"
          f"{OmegaConf.to_yaml(OmegaConf.create(defaults)).rstrip()}")
    raise SystemExit(0)


def parse_dotlist(prog: str, argv: list[str], schema, doc: str | None = None):
    """``key=value`` arguments typed by a dataclass ``schema``, for the commands that need no Hydra
    run directory (demos, pretrain): unknown keys and wrong types end with one error line. A
    leading ``+`` is accepted (and ignored) as in Hydra overrides; ``--help`` prints ``doc`` and
    the schema's defaults."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    print_help_if_asked(prog, argv, doc, OmegaConf.to_container(OmegaConf.structured(schema)))
    for arg in argv:
        if "=" not in arg or arg.startswith("-"):
            fail(prog, f"argument {arg!r} is not key=value")
    argv = [a.lstrip("+") for a in argv]
    check_overrides(prog, argv, schema)
    try:
        cfg = OmegaConf.merge(OmegaConf.structured(schema), OmegaConf.from_dotlist(argv))
    except (OmegaConfBaseException, ValueError) as exc:
        fail(prog, _wrong_type_line(exc, argv) or str(exc).splitlines()[0])
    check_numbers(prog, cfg)
    return cfg
