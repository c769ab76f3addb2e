"""Task name -> composer task, and ``make_env`` (docs/ARCHITECTURE.md, envs). The names and
factories are those of :mod:`msvf_rl.registry` (``register_task`` adds one).

A factory is ``factory(**options) -> InsertionTask`` taking at least the keyword options
``clearance``, ``start_region``, ``max_steps``, ``vic``, ``learn_rotation`` (plus any task
kwargs, e.g. ``push``, which the built-in tasks accept: see ``msvf_rl.envs.task_base``).
Entries may be given as ``"module:function"`` strings so that a task module is only imported
when its task is built (the Franka tasks are registered this way).
"""

from __future__ import annotations

import inspect

import numpy as np
from dm_control import composer

from msvf_rl import registry
from msvf_rl.registry import register_task  # noqa: F401 (re-exported: msvf_rl.envs.register_task)


def available_tasks() -> list[str]:
    return sorted(registry.task_names())


def task_options(task: str) -> list[str] | None:
    """The keyword options the task's factory accepts, or None when it cannot tell (a factory
    taking ``**kwargs`` without a ``task_class`` attribute naming the class it builds)."""
    f = registry.task_factory(task)
    target = getattr(f, "task_class", f)
    params = inspect.signature(target).parameters.values()
    if target is f and any(p.kind is p.VAR_KEYWORD for p in params):
        return None
    return sorted(p.name for p in params if p.kind is p.KEYWORD_ONLY
                  or (p.kind is p.POSITIONAL_OR_KEYWORD and p.default is not p.empty and target is f))


def make_task(task: str, **options):
    """Build the composer task (``InsertionTask``) registered under ``task``."""
    return registry.task_factory(task)(**options)


def make_composer_env(task: str, seed=None, **options) -> composer.Environment:
    """A ``composer.Environment`` of one task instance.

    ``time_limit`` is the step limit in seconds (composer has no step count); half a step
    less than ``max_steps * control_timestep`` so float accumulation of ``physics.time()``
    cannot add a step. The MJCF is compiled once (the model never changes between
    episodes), and physics errors end the episode instead of raising.
    """
    t = make_task(task, **options)
    return composer.Environment(
        t, time_limit=(t.max_steps - 0.5) * t.control_timestep, random_state=seed,
        recompile_mjcf_every_episode=False, strip_singleton_obs_buffer_dim=True,
        raise_exception_on_physics_error=False)


_MAKE_ENV_OPTIONS = ("device", "clearance", "start_region", "max_steps", "push", "force_obs", "transforms")


def make_env(task: str, num_envs: int, seed: int, device="cpu", *, clearance=None, start_region=None,
             max_steps=None, push=None, force_obs=False, transforms=True, **task_kwargs):
    """``TransformedEnv(InsertionEnv, Compose(GoalFrameLogMap, ForceNormalisation, StepCounter))``.

    Every option of ``python -m msvf_rl.train`` that concerns the env is a keyword here (None:
    the task's default):
    ``vic``, ``learn_rotation``, ``clearance``, ``start_region`` (``{"x": [lo, hi], ...}``),
    ``max_steps``, ``push``, ``force_obs`` and, for the Franka tasks, ``full_osc``. ``vic`` and
    ``learn_rotation`` (default False / True) are task options like ``full_osc``
    (:func:`task_options`): they pass straight to the task, whose action layout
    (``msvf_rl.control.ActionLayout``) is the one place they take effect. ``force_obs=True``
    does not change the observation (``force_normalised`` is always there) but sets ``env.policy_keys`` to
    ``("pose", "force_normalised")``, the keys the residual and critic then read (as
    training with ``force_obs=true``; :func:`msvf_rl.build_actor` uses it). An unknown keyword
    is a ``ValueError`` naming it and the valid ones.

    ``push={"step": k, "impulse": dv}``: a velocity change dv (m/s, rad/s; world-frame
    (v, omega), task dims) of the object before control step k of every episode
    (``msvf_rl.envs.task_base``); None (default) passes no push option to the task factory.

    Module-level and built from plain arguments, so ``functools.partial(make_env, ...)`` is
    a picklable ``ParallelEnv`` factory. ``transforms=False`` returns the bare InsertionEnv,
    which has no step limit: ``StepCounter(max_steps=env.max_steps)`` ends its episodes.
    """
    from torchrl.envs import Compose, StepCounter, TransformedEnv

    from msvf_rl.envs.torchrl_env import InsertionEnv
    from msvf_rl.envs.transforms import ForceNormalisation, GoalFrameLogMap

    if task_kwargs:
        valid = task_options(task)  # None: the factory cannot tell, it raises itself
        unknown = sorted(set(task_kwargs) - set(valid)) if valid is not None else []
        if unknown:
            allowed = sorted(set(_MAKE_ENV_OPTIONS) | set(valid))
            raise ValueError(f"make_env({task!r}): unknown option {unknown[0]!r}"
                             f"{f' (and {unknown[1:]})' if len(unknown) > 1 else ''}; valid: {allowed}")
    for key, value in (("force_obs", force_obs), ("transforms", transforms),
                       *((k, task_kwargs[k]) for k in ("vic", "learn_rotation", "full_osc") if k in task_kwargs)):
        if not isinstance(value, (bool, np.bool_)):  # vic="no" was truthy: a VIC env, silently
            raise ValueError(f"make_env({task!r}): {key}={value!r} is not valid; it must be True or False")
    # An option left at None is not passed: the task's own default applies (0.005 m clearance
    # and the task's start region and step limit for the built-in tasks).
    given = dict(clearance=clearance, start_region=start_region, max_steps=max_steps, push=push)
    task_kwargs.update({k: v for k, v in given.items() if v is not None})
    env = InsertionEnv(task, num_envs=num_envs, seed=seed, device=device, force_obs=force_obs, **task_kwargs)
    if not transforms:
        return env
    return TransformedEnv(env, Compose(
        GoalFrameLogMap(env.manifold, in_key="pose", out_key="x_hat"),
        ForceNormalisation(in_key="force", out_key="force_normalised",
                           max_force=env.max_force),
        StepCounter(max_steps=env.max_steps),
    ))
