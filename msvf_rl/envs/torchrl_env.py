"""``InsertionEnv``: N composer insertion environments as one batched TorchRL env.

One class for every registered task (``msvf_rl.envs.registry``). The N composer envs live in
this process and are stepped one after the other through ``task_base.control_step`` (the
task's hooks without composer's per-step observation/TimeStep machinery); results are
written into preallocated numpy buffers and handed to TorchRL as fresh float32 tensors.
Use ``torchrl.envs.ParallelEnv`` with ``functools.partial(make_env, ...)`` for processes.

Episode ends: success -> ``terminated``; a physics blow-up -> ``truncated`` (``unstable``
marks it). The step limit ``max_steps`` is not the env's: ``make_env`` appends TorchRL's
``StepCounter(max_steps)``, which sets ``truncated`` (and ``done``) at the limit, also when that
last step succeeded (then both flags are set; ``terminated`` decides the bootstrap). A
blown-up env reports its last good pose and reward with zero force (MuJoCo has already reset
its data) and counts in ``instability_count``; it is reset by the next ``reset`` like any
finished env.
"""

from __future__ import annotations

import copy
import numbers

import mujoco
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from msvf_rl.envs.registry import make_composer_env
from msvf_rl.seeding import seed_problem
from msvf_rl.geometry import POSE_DIM, POSITION_DIM, POSITION_MANIFOLD
from msvf_rl.envs.task_base import control_step



class InsertionEnv(EnvBase):
    """Batched insertion env, batch_size [num_envs]; keys and shapes in docs/ARCHITECTURE.md.

    Attributes: ``manifold`` (the policy's tangent manifold: the full one, or "R2"/"R3" with
    ``learn_rotation=False``), ``full_manifold``, ``command_dim``, ``gain_dim``,
    ``max_steps``, ``max_force`` (for ``ForceNormalisation``), ``instability_count``,
    ``command_limits``, ``policy_keys`` (see ``force_obs``), ``per_env_action_spec``.
    ``action_spec`` is ``Bounded`` (see :meth:`action_bounds`); a step or reset after
    ``close()`` raises ``RuntimeError``.
    Seeding: ``set_seed(s)`` gives env i the i-th child of ``numpy.random.SeedSequence(s)``,
    so different seeds never share per-env streams.
    """

    batch_locked = True

    def __init__(self, task: str, num_envs: int, seed: int | None = 0, device="cpu",
                 force_obs: bool = False, **options):
        if isinstance(num_envs, bool) or not isinstance(num_envs, numbers.Integral) or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r} is not valid; it must be an integer > 0")
        N = int(num_envs)
        super().__init__(device=device, batch_size=torch.Size([N]))
        self.task_name = task
        self.options = dict(options)
        # Which observation keys a policy's residual and the critic read (training's force_obs).
        self.force_obs = bool(force_obs)
        self.policy_keys = ("pose", "force_normalised") if self.force_obs else ("pose",)
        self._envs = [make_composer_env(task, **options) for _ in range(N)]
        t0 = self._envs[0].task
        self.full_manifold = t0.manifold_full
        self.manifold = (self.full_manifold if t0.learn_rotation
                         else POSITION_MANIFOLD[self.full_manifold])
        self.command_dim, self.gain_dim = t0.command_dim, t0.gain_dim
        self.action_dim = t0.action_dim
        self.max_steps = t0.max_steps
        # (linear, angular) norm limits of the command, as the task clips it.
        self.command_limits = (t0.lin_limit, t0.ang_limit)
        self.max_force = t0.max_force.copy()
        self.instability_count = 0

        P = POSE_DIM[self.full_manifold]
        F = t0.task_dim
        self._pose = np.zeros((N, P))
        self._force = np.zeros((N, F))
        self._reward = np.zeros((N, 1))
        self._success = np.zeros((N, 1), dtype=bool)
        self._unstable = np.zeros((N, 1), dtype=bool)
        self._terminated = np.zeros((N, 1), dtype=bool)
        self._truncated = np.zeros((N, 1), dtype=bool)

        f32, dev = torch.float32, self.device
        flag = lambda: Categorical(2, shape=(N, 1), dtype=torch.bool, device=dev)  # noqa: E731
        self.observation_spec = Composite(
            pose=Unbounded(shape=(N, P), dtype=f32, device=dev),
            force=Unbounded(shape=(N, F), dtype=f32, device=dev),
            success=flag(), unstable=flag(), shape=(N,), device=dev)
        low, high = self.action_bounds()
        self.action_spec = Bounded(low.expand(N, -1), high.expand(N, -1), shape=(N, self.action_dim),
                                   dtype=f32, device=dev)
        self.reward_spec = Unbounded(shape=(N, 1), dtype=f32, device=dev)
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(),
                                   shape=(N,), device=dev)
        self._set_seed(seed)

    def action_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-env box ``(low, high)`` of the action spec, each (action_dim,) float32.

        What the env does to an action: the command's linear part is scaled into the norm
        ball ``|v| <= command_limits[0]``, its angular part into ``|w| <= command_limits[1]``
        (``clip_by_norm``, direction kept); gains are clipped to [-1, 1]. A norm ball is no
        box, so the spec holds the smallest box containing it (``[-limit, limit]`` per
        coordinate): every action the env executes is inside, but not every action inside
        is executed unchanged (e.g. ``(lin, lin, lin)`` is scaled by 1/sqrt(3)).
        """
        lin, ang = self.command_limits
        n_lin = POSITION_DIM[self.full_manifold]
        n_ang = self.command_dim - n_lin  # 0 with learn_rotation=False
        high = torch.tensor([lin] * n_lin + [ang] * n_ang + [1.0] * self.gain_dim, dtype=torch.float32)
        return -high, high

    @property
    def per_env_action_spec(self) -> Bounded:
        """The action spec of one env, shape (action_dim,): what a loss that derives sizes
        from the spec (SACLoss' target entropy ``-action_dim``, TD3Loss' bounds) needs; the
        env's ``action_spec`` is batch-locked to (num_envs, action_dim)."""
        low, high = self.action_bounds()
        return Bounded(low, high, shape=(self.action_dim,), dtype=torch.float32, device=self.device)

    @property
    def num_envs(self) -> int:
        return len(self._envs)

    @property
    def composer_envs(self):
        """The composer environments (for rendering, inspection and tests)."""
        return self._envs

    # ------------------------------------------------------------------ TorchRL API
    def _set_seed(self, seed: int | None) -> None:
        self._check_open("set_seed")
        if seed is not None and (problem := seed_problem(seed)):
            raise ValueError(f"{problem} (or None)")
        self._seeded_with = seed  # names this env's part of a ParallelEnv's saved state
        children = np.random.SeedSequence(seed).spawn(len(self._envs))
        for env, ss in zip(self._envs, children):
            env.random_state.seed(ss.generate_state(4))

    def _check_open(self, what: str) -> None:
        if not self._envs:
            raise RuntimeError(f"{what} on a closed {type(self).__name__} ({self.task_name!r}): "
                               "close() released its MuJoCo environments; build a new env")

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._check_open("reset")
        mask = None
        if tensordict is not None:
            mask = tensordict.get("_reset", default=None)
        if mask is None:
            idx = range(len(self._envs))
        else:
            idx = np.flatnonzero(mask.reshape(len(self._envs), -1).any(-1).cpu().numpy())
        for i in idx:
            env = self._envs[i]
            env.reset()
            task = env.task
            self._pose[i] = task.pose
            self._force[i] = 0.0
            self._reward[i] = task.reward
            self._success[i] = self._unstable[i] = False
            self._terminated[i] = self._truncated[i] = False
        return self._output(with_reward=False)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._check_open("step")
        actions = self._check_action(tensordict.get("action"))
        for i, env in enumerate(self._envs):
            unstable = control_step(env, actions[i])
            task = env.task
            if unstable:
                self.instability_count += 1
                self._force[i] = 0.0
                self._success[i] = False
            else:
                self._pose[i] = task.pose
                self._force[i] = task.force
                self._reward[i] = task.reward
                self._success[i] = task.success
            self._unstable[i] = unstable
        np.copyto(self._terminated, self._success)
        # The step limit is the StepCounter(max_steps) transform's (make_env); the env itself
        # truncates only on a blow-up (which never succeeds: see the loop above).
        np.copyto(self._truncated, self._unstable)
        return self._output(with_reward=True)

    # ------------------------------------------------------------------ checkpointing
    _BUFFERS = ("_pose", "_force", "_reward", "_success", "_unstable", "_terminated",
                "_truncated")

    def get_runtime_state(self) -> dict:
        """Everything a training checkpoint needs to continue these episodes exactly: per
        env the MuJoCo integration state (incl. warm start), the composer random state and
        the numeric attributes of the task (pose, outcome, step count, ...) and of its
        controller (command, gains, held dynamics), plus the batch buffers. Derived MuJoCo
        quantities are recomputed on restore (see control_step)."""
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        envs = []
        for env in self._envs:
            m, d = env.physics.model.ptr, env.physics.data.ptr
            state = np.empty(mujoco.mj_stateSize(m, spec))
            mujoco.mj_getState(m, d, state, spec)
            envs.append({
                "physics": state,
                "random": env.random_state.get_state(),
                "task": _numeric_attributes(env.task),
                "controller": _numeric_attributes(env.task.controller),
                "reset_next_step": env._reset_next_step,
            })
        return {"task": self.task_name, "seed": self._seeded_with, "envs": envs,
                "buffers": {k: getattr(self, k).copy() for k in self._BUFFERS},
                "instability_count": self.instability_count}

    def set_runtime_state(self, state: dict | list[dict]) -> None:
        """Restore ``get_runtime_state()``. A list holds one state per worker of a ParallelEnv
        (which sends every worker the same arguments): this env takes the one saved under the
        seed it was given, as the workers of a rebuilt ParallelEnv get the same seeds."""
        if isinstance(state, (list, tuple)):
            mine = [s for s in state if s.get("seed") == self._seeded_with]
            if len(mine) != 1:
                raise ValueError(f"{len(mine)} of {len(state)} worker states were saved under this env's seed "
                                 f"{self._seeded_with} (saved seeds: {[s.get('seed') for s in state]}); "
                                 "resume with the seed and env.workers the run was started with")
            state = mine[0]
        if state.get("task") != self.task_name or len(state.get("envs", ())) != len(self._envs):
            raise ValueError(f"runtime state of task {state.get('task')!r} with "
                             f"{len(state.get('envs', ()))} envs does not fit this "
                             f"{self.task_name!r} env with {len(self._envs)} envs")
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        for env, s in zip(self._envs, state["envs"]):
            m, d = env.physics.model.ptr, env.physics.data.ptr
            mujoco.mj_setState(m, d, np.asarray(s["physics"], dtype=np.float64), spec)
            mujoco.mj_forward(m, d)
            env.random_state.set_state(s["random"])
            _restore_attributes(env.task, s["task"])
            _restore_attributes(env.task.controller, s.get("controller", {}))
            env._reset_next_step = s["reset_next_step"]
        for k in self._BUFFERS:  # a state saved before the step limit moved to StepCounter has "_steps" too
            getattr(self, k)[...] = state["buffers"][k]
        self.instability_count = int(state["instability_count"])

    # ------------------------------------------------------------------ helpers
    def _check_action(self, action: torch.Tensor) -> np.ndarray:
        expected = (len(self._envs), self.action_dim)
        if action is None or tuple(action.shape) != expected:
            got = None if action is None else tuple(action.shape)
            raise ValueError(f"action must have shape {expected} ({self.task_name}: "
                             f"command_dim={self.command_dim}, gain_dim={self.gain_dim}), "
                             f"got {got}")
        a = action.detach().to("cpu", torch.float64).numpy()
        finite = np.isfinite(a).all(axis=1)
        if not finite.all():
            raise ValueError(f"non-finite (NaN/inf) action for env index(es) "
                             f"{np.flatnonzero(~finite).tolist()}")
        return a

    def _output(self, with_reward: bool) -> TensorDict:
        t = lambda x: torch.from_numpy(x.astype(np.float32))  # noqa: E731  (a copy)
        b = lambda x: torch.from_numpy(x.copy())  # noqa: E731
        done = self._terminated | self._truncated
        out = {
            "pose": t(self._pose), "force": t(self._force),
            "success": b(self._success), "unstable": b(self._unstable),
            "done": torch.from_numpy(done), "terminated": b(self._terminated),
            "truncated": b(self._truncated),
        }
        if with_reward:
            out["reward"] = t(self._reward)
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def close(self, *, raise_if_closed: bool = True):
        for env in self._envs:
            env.close()
        self._envs = []
        super().close(raise_if_closed=raise_if_closed)


def _numeric_attributes(obj) -> dict:
    """The plain numeric state of a task or controller (arrays it owns and scalars). Left out:
    references to MuJoCo objects, entities and callables, and arrays that are views (``base``
    set), such as a task's windows into ``MjData``: those follow the restored physics by
    themselves."""
    return {k: copy.deepcopy(v) for k, v in vars(obj).items()
            if isinstance(v, (np.generic, bool, int, float))
            or (isinstance(v, np.ndarray) and v.base is None)}


def _restore_attributes(obj, saved: dict) -> None:
    """Set the saved attributes that ``obj`` still has. A state saved before the controller
    moved out of the task (msvf_rl.control) holds task keys that are gone (``_cmd``, ``_kp``,
    ``_Lambda``, ...) or are now read-only layout properties (``n_lin``, ``command_dim``,
    ...): the controller recomputes all of those at the next control step, so they are
    skipped."""
    own = vars(obj)
    for k, v in saved.items():
        if k in own:
            setattr(obj, k, copy.deepcopy(v))
