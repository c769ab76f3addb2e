"""Insertion environments: composer entities and tasks, the TorchRL wrapper, transforms.

``make_env(task, num_envs, seed, ...)`` is the entry point (docs/ARCHITECTURE.md, envs).
"""

from msvf_rl.envs.registry import (available_tasks, make_composer_env, make_env, make_task,
                                   register_task, task_options)
from msvf_rl.envs.torchrl_env import InsertionEnv
from msvf_rl.envs.transforms import (ForceNormalisation, GoalFrameLogMap,
                                     QuaternionSignDuplication)

__all__ = [
    "ForceNormalisation", "GoalFrameLogMap", "InsertionEnv", "QuaternionSignDuplication",
    "available_tasks", "make_composer_env", "make_env", "make_task", "register_task", "task_options",
]
