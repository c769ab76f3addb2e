"""TorchRL transforms of the insertion envs (docs/ARCHITECTURE.md, envs).

- ``GoalFrameLogMap``: pose -> goal-frame tangent ``x_hat`` (the nominal policies' input).
- ``ForceNormalisation``: contact wrench -> [0, 1] per component (the residual's force input).
- ``QuaternionSignDuplication``: q -> -q batch duplication for collected data (not an env
  transform: it doubles the batch).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Unbounded
from torchrl.envs.transforms import Transform

from msvf_rl.geometry import POSE_DIM, TANGENT_DIM, goal_frame_log


class GoalFrameLogMap(Transform):
    """Writes ``out_key`` = ``goal_frame_log(pose, manifold, goal_pose)`` next to the pose.

    The env's pose always holds the full pose (2D: x, y, theta; 3D: position + quaternion);
    on "R2"/"R3" (``learn_rotation=False``) only its position part is used.
    """

    def __init__(self, manifold: str, in_key="pose", out_key="x_hat", goal_pose=None):
        if manifold not in TANGENT_DIM:
            raise ValueError(f"unknown manifold {manifold!r}; expected one of "
                             f"{sorted(TANGENT_DIM)}")
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.manifold = manifold
        self._pose_dim = POSE_DIM[manifold]
        if goal_pose is not None:
            goal_pose = torch.as_tensor(goal_pose, dtype=torch.float32)
            if goal_pose.shape[-1] != self._pose_dim:
                raise ValueError(f"goal_pose must end in {self._pose_dim} entries on "
                                 f"{manifold}, got shape {tuple(goal_pose.shape)}")
        self.register_buffer("goal_pose", goal_pose)

    def _apply_transform(self, pose: torch.Tensor) -> torch.Tensor:
        goal = None if self.goal_pose is None else self.goal_pose.to(pose)
        x_hat = goal_frame_log(pose[..., :self._pose_dim], self.manifold, goal)
        # On R^n without a goal, goal_frame_log returns its input: never alias the pose.
        return x_hat.clone() if x_hat.data_ptr() == pose.data_ptr() else x_hat

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        pose_spec = observation_spec[self.in_keys[0]]
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*pose_spec.shape[:-1], TANGENT_DIM[self.manifold]),
            dtype=pose_spec.dtype, device=pose_spec.device)
        return observation_spec


class ForceNormalisation(Transform):
    """``out = (clip(f, -fmax, fmax) + fmax) / (2 fmax)`` per component, in [0, 1].

    ``max_force`` (scalar or one value per component) is the task's documented maximum
    (``InsertionEnv.max_force``: box_tasks.BOX2D_DEFAULTS / BOX3D_DEFAULTS, the Franka
    tasks' own); a zero wrench maps to 0.5, larger magnitudes saturate.
    """

    def __init__(self, in_key="force", out_key="force_normalised",
                 max_force: float | Sequence[float] = 1.0):
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        fmax = torch.as_tensor(max_force, dtype=torch.float32)
        if not bool((fmax > 0).all()) or not bool(torch.isfinite(fmax).all()):
            raise ValueError(f"max_force must be finite and > 0, got {max_force!r}")
        self.register_buffer("max_force", fmax)

    def _apply_transform(self, f: torch.Tensor) -> torch.Tensor:
        fmax = self.max_force.to(f)
        return (torch.clamp(f, -fmax, fmax) + fmax) / (2 * fmax)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        spec = observation_spec[self.in_keys[0]]
        observation_spec[self.out_keys[0]] = Bounded(
            low=0.0, high=1.0, shape=spec.shape, dtype=spec.dtype, device=spec.device)
        return observation_spec


class QuaternionSignDuplication(Transform):
    """Returns ``cat([td, td with q -> -q], dim=0)`` for a collected batch ([B] or [N, T]).

    The quaternion slice of ``pose_key`` is negated in the root and in ("next", pose_key).
    Apply it to collected data (e.g. before the PPO update, or as a replay-buffer
    transform), never as an env transform: it doubles the batch. The copied half keeps the
    original ``action_log_prob``, ``state_value``, advantages, etc.: the trainer must
    recompute log-probs and values of the flipped half with the current policy/critic (the
    policy sees a different input there). Keys derived from the pose through sign-invariant
    maps (``x_hat``: so3_log of R(q) = R(-q)) need no change.
    """

    def __init__(self, pose_key="pose", quat_slice: slice = slice(3, 7)):
        super().__init__(in_keys=[pose_key], out_keys=[pose_key])
        self.pose_key = pose_key
        self.quat_slice = quat_slice

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        flipped = tensordict.clone()
        for key in (self.pose_key, ("next", self.pose_key)):
            pose = flipped.get(key, default=None)
            if pose is not None:
                pose[..., self.quat_slice] = -pose[..., self.quat_slice]
        return torch.cat([tensordict, flipped], dim=0)

    def _call(self, next_tensordict):
        raise RuntimeError("QuaternionSignDuplication changes the batch size: apply it to "
                           "collected batches (call it on a TensorDict), not inside an env")
