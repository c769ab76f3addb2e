"""The one list of tasks and policy methods: the config schema's choices, the error messages,
the metrics columns and the tests all read it.

Importing this module imports neither torch nor mujoco, so that ``validate_config`` can check
``env=`` and ``policy=`` within seconds, before anything heavy is loaded.

A task is a name and its composer-task factory (a callable or a lazy ``"module:function"``
string, see :func:`msvf_rl.envs.registry.make_task`) plus ``has_arm`` (the task drives a
Franka arm: the arm-only option ``env.full_osc`` is allowed). :func:`register_task` adds one
(``msvf_rl.register_task`` / ``msvf_rl.envs.register_task`` are this function); it is then a
valid ``env.name`` for ``compose_config``, ``validate_config``, ``build_env`` and training in
the same process (a ``ParallelEnv`` worker, started by spawn, registers nothing: train a
registered task with ``env.workers=1``, or install it as an entry point, ``ENTRY_POINT_GROUP``).

A method is a name and which parts its actor has: a nominal field (linear or MSVF) and a
residual MLP. Every rule about what a method can do (gains need a residual; a nominal limit
needs a nominal; ``residual_output=gains`` needs both) is decided from these two facts, in
:func:`check_policy_options`, once for the config and the actor factory.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

__all__ = ["BUILTIN_TASKS", "METHODS", "NOISE_KINDS", "RESIDUAL_OUTPUTS", "Method", "Task", "check_noise_floor", "check_policy_options", "method",
           "did_you_mean", "has_arm", "method_names", "register_task", "task", "task_factory", "task_names", "unknown_name_message", "unregister_task"]


@dataclass(frozen=True)
class Task:
    name: str
    factory: Callable | str
    has_arm: bool | None = False  # None: the factory's has_arm attribute says (has_arm())


@dataclass(frozen=True)
class Method:
    name: str
    nominal: str | None  # "linear", "msvf" or None
    residual: bool

    @property
    def has_msvf(self) -> bool:
        return self.nominal == "msvf"


_TASKS: dict[str, Task] = {}
for _t in (Task("box2d", "msvf_rl.envs.box_tasks:make_box2d"),
           Task("box3d", "msvf_rl.envs.box_tasks:make_box3d"),
           Task("franka_box", "msvf_rl.envs.franka_tasks:franka_box", has_arm=True),
           Task("franka_ubongo", "msvf_rl.envs.franka_tasks:franka_ubongo", has_arm=True)):
    _TASKS[_t.name] = _t
# The tasks the package ships (grid tables and reports list them in this order).
BUILTIN_TASKS: tuple[str, ...] = tuple(_TASKS)

_METHODS: dict[str, Method] = {m.name: m for m in (
    Method("mlp", nominal=None, residual=True),
    Method("msvf", nominal="msvf", residual=False),
    Method("linear_residual", nominal="linear", residual=True),
    Method("msvf_residual", nominal="msvf", residual=True),
)}
METHODS: tuple[str, ...] = tuple(_METHODS)
# "both": the residual outputs the velocity correction (+ gains with vic); "gains": gains only.
RESIDUAL_OUTPUTS: tuple[str, ...] = ("both", "gains")
# policy.noise=: the exploration std is the learned one everywhere ("constant"), or scaled per
# command part by the nominal command's size against its limit ("nominal_relative",
# msvf_rl.modules.policy.NominalRelativeScale).
NOISE_KINDS: tuple[str, ...] = ("constant", "nominal_relative")
# python -m msvf_rl.pretrain loss=: "scaled" squared error of the limited commands, or "relative"
# to each target's size (msvf_rl.training.pretrain).
FIT_LOSSES: tuple[str, ...] = ("scaled", "relative")


def did_you_mean(value, allowed) -> str:
    """``" (did you mean 'x'?)"`` for the closest spelling in ``allowed``, or ``""``: the one
    hint every unknown-name error carries (config keys, task and method names, keywords)."""
    import difflib

    hint = difflib.get_close_matches(str(value), [str(a) for a in allowed], n=1)
    return f" (did you mean {hint[0]!r}?)" if hint else ""


def unknown_name_message(kind: str, value, allowed) -> str:
    """``"<kind>=<value> is not valid (did you mean ...?); choose one of: ..."``, the one
    wording of every unknown-name error (config keys, task and method names)."""
    return f"{kind}={value!r} is not valid{did_you_mean(value, allowed)}; choose one of: {', '.join(str(a) for a in allowed)}"


# Installed packages add tasks under this entry-point group (pyproject.toml:
# [project.entry-points."msvf_rl.tasks"] my_task = "my_pkg.tasks:make_my_task"), so that the
# command line, sweeps and ParallelEnv workers (spawned: they register nothing themselves) all
# see them. The factory is imported only when its task is built (or its has_arm is asked).
ENTRY_POINT_GROUP = "msvf_rl.tasks"
_discovered = False


def _discover() -> None:
    """Register the entry-point tasks of the installed packages, once per process. A bad entry
    (a name that is built in or not an identifier) is skipped with a warning: one broken
    package must not stop every run."""
    global _discovered
    if _discovered:
        return
    _discovered = True
    import warnings
    from importlib.metadata import entry_points

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        where = f"entry point {ep.name} = {ep.value!r} (group {ENTRY_POINT_GROUP!r}"
        where += f", package {ep.dist.name})" if getattr(ep, "dist", None) is not None else ")"
        if ep.name in _TASKS:
            if _TASKS[ep.name].factory != ep.value:
                warnings.warn(f"{where} is skipped: task {ep.name!r} is already registered", stacklevel=2)
            continue
        try:
            register_task(ep.name, ep.value, has_arm=None)
        except ValueError as exc:
            warnings.warn(f"{where} is skipped: {exc}", stacklevel=2)


def task_names() -> tuple[str, ...]:
    """Every task that can be built now: the built-in ones, those installed packages declare
    (``ENTRY_POINT_GROUP``), then those registered in this process."""
    _discover()
    return tuple(_TASKS)


def task(name: str) -> Task:
    _discover()
    if name not in _TASKS:
        raise ValueError(unknown_name_message("env", name, task_names()))
    return _TASKS[name]


def task_factory(name: str) -> Callable:
    """The task's factory; a lazy ``"module:function"`` entry is imported here, once, and an
    unknown ``has_arm`` is read from the factory's attribute then (the one place either is
    resolved)."""
    import importlib

    entry = task(name)  # ValueError naming the valid tasks
    f = entry.factory
    if isinstance(f, str):
        module, _, attr = f.partition(":")
        try:
            f = importlib.import_module(module)
            for part in attr.split("."):
                f = getattr(f, part)
        except (ImportError, AttributeError) as e:
            raise ValueError(f"task {name!r}: cannot load its factory {entry.factory!r}: {e}") from e
        if not callable(f):
            raise ValueError(f"task {name!r}: its factory {entry.factory!r} is {type(f).__name__}, not a callable")
    if f is not entry.factory or entry.has_arm is None:
        arm = bool(getattr(f, "has_arm", False)) if entry.has_arm is None else entry.has_arm
        _TASKS[name] = Task(name, f, has_arm=arm)
    return f


def has_arm(name: str) -> bool:
    """Whether the task drives a Franka arm (``env.full_osc`` is allowed). An entry-point task
    says so with a ``has_arm = True`` attribute on its factory, read when first asked."""
    if task(name).has_arm is None:
        task_factory(name)
    return task(name).has_arm


def register_task(name: str, factory: Callable | str, *, has_arm: bool | None = False, overwrite: bool = False) -> None:
    """Add a task: ``factory(**options) -> InsertionTask`` (a callable, or a lazy
    ``"module:function"`` string), taking the keyword options ``clearance``, ``start_region``,
    ``max_steps``, ``vic``, ``learn_rotation`` (and any task option it forwards; a factory
    taking ``**kwargs`` can name the class whose keyword-only options it forwards as its
    ``task_class`` attribute, so that ``make_env`` rejects unknown options by name).
    ``has_arm=None`` reads the factory's ``has_arm`` attribute when it is first needed."""
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"task name {name!r} is not valid; use letters, digits and '_' (e.g. 'box2d_wide')")
    _discover()  # an installed task of the same name is already there: overwrite=True replaces it
    if name in _TASKS and not overwrite:
        raise ValueError(f"task {name!r} is already registered (overwrite=True replaces it)")
    if not (callable(factory) or (isinstance(factory, str) and ":" in factory)):
        raise ValueError(f"factory {factory!r} of task {name!r} is not valid; give a callable or "
                         "a 'module:function' string")
    _TASKS[name] = Task(name, factory, has_arm=has_arm)


def unregister_task(name: str) -> None:
    """Remove a task added with :func:`register_task` (the built-in tasks stay)."""
    if name in BUILTIN_TASKS:
        raise ValueError(f"task {name!r} is built in and cannot be removed")
    task(name)  # ValueError naming the registered tasks
    del _TASKS[name]


def method_names() -> tuple[str, ...]:
    return METHODS


def method(name: str, key: str = "policy") -> Method:
    """The method registered under ``name``; ``key`` is what the caller calls it in the error
    (``policy`` on the command line, ``method`` in :func:`msvf_rl.modules.make_actor`)."""
    if name not in _METHODS:
        raise ValueError(unknown_name_message(key, name, METHODS))
    return _METHODS[name]


def _names_where(predicate) -> str:
    """``"a, b or c"``: the methods for which ``predicate`` holds."""
    names = [m.name for m in _METHODS.values() if predicate(m)]
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"


def check_noise_floor(floor: float) -> None:
    """``policy.noise_floor`` must be in (0, 1]: the smallest std scale of ``noise=nominal_relative``."""
    if not 0.0 < float(floor) <= 1.0:
        raise ValueError(f"policy.noise_floor={floor!r} is not valid; it must be in (0, 1]")


def check_policy_options(method_name: str, *, residual_output: str = "both", gains: bool = False,
                         nominal_limit: bool = False, noise: str = "constant",
                         noise_floor: float | None = None) -> None:
    """Raise ``ValueError`` naming the option and the methods that allow it when ``method_name``
    cannot have these options: ``gains`` (VIC: the residual outputs gains), ``nominal_limit``
    (the nominal is scaled into the command limits), ``residual_output="gains"`` (the nominal
    gives the velocity, the residual only gains, which needs ``gains``), ``noise`` (one of
    ``NOISE_KINDS``; "nominal_relative" needs a nominal), ``noise_floor`` (when given:
    :func:`check_noise_floor`)."""
    m = method(method_name)
    if residual_output not in RESIDUAL_OUTPUTS:
        raise ValueError(unknown_name_message("policy.residual_output", residual_output, RESIDUAL_OUTPUTS))
    if gains and not m.residual:
        raise ValueError(f"vic=true needs a policy with a learned network to output the gains (gain_dim > 0); "
                         f"policy={m.name!r} has none: use {_names_where(lambda k: k.residual)}")
    if nominal_limit and m.nominal is None:
        raise ValueError(f"policy.nominal_limit=true limits the nominal command; policy={m.name!r} has no "
                         f"nominal: use {_names_where(lambda k: k.nominal is not None)}")
    if noise not in NOISE_KINDS:
        raise ValueError(unknown_name_message("policy.noise", noise, NOISE_KINDS))
    if noise == "nominal_relative" and m.nominal is None:
        raise ValueError(f"policy.noise=nominal_relative scales the noise by the nominal command; policy={m.name!r} "
                         f"has no nominal: use {_names_where(lambda k: k.nominal is not None)}")
    if noise_floor is not None:
        check_noise_floor(noise_floor)
    if residual_output == "gains":
        if m.nominal is None or not m.residual:
            raise ValueError("policy.residual_output=gains needs a nominal policy plus a residual; "
                             f"policy={m.name!r}: use {_names_where(lambda k: k.nominal and k.residual)}")
        if not gains:
            raise ValueError("policy.residual_output=gains needs vic=true (the residual outputs only gains; "
                             "with gain_dim=0 it has nothing to output)")
