"""Demonstrations on disk: record them with a scripted demonstrator, save, load, import MCAP.

A demonstration set is a directory::

    <dir>/meta.json          format, task, manifold, env options, episodes, success, dt, limits
    <dir>/transitions/       TensorDict memory map (``TensorDict.load_memmap``), batch [N steps]

with TorchRL's transition layout, so ``ReplayBuffer(storage=LazyTensorStorage(N)).extend(td)``
(or ``TensorStorage(td)``) takes it as it is:

============================  ==================================================================
``pose``, ``x_hat``           observation (raw pose; goal-frame tangent vector, as the env writes)
``action``                    action sent to the env (command + zero gains with ``vic``; plus the
                              recording's noise, ``meta["noise"]``, where it has one)
``command``                   the demonstrator's command (world frame, before the env clips it to
                              the task limits ``meta["command_limits"]``): the action's command
                              part without the noise, the label a prior is fitted to
``field``                     the demonstrator's goal-frame velocity (before the adjoint; NaN for
                              imported recordings, which do not hold it)
``velocity``                  goal-frame velocity actually executed, ``(x_hat' - x_hat) / dt``
``episode``, ``step``         episode index and step within it (episode boundaries)
``episode_success``           whether the episode this step belongs to inserted
``("next", ...)``             ``pose``, ``x_hat``, ``reward``, ``done``, ``terminated``,
                              ``truncated``, ``success`` of the state the step led to
============================  ==================================================================
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import torch
from tensordict import TensorDict

from msvf_rl.geometry import POSE_DIM, TANGENT_DIM, wrap_angle

__all__ = ["DEMO_FORMAT", "DemoError", "check_noise", "load_demos", "record_demos", "save_demos", "demos_from_mcap"]

DEMO_FORMAT = "msvf_rl.demos/1"


class DemoError(ValueError):
    """Demonstrations that are missing, corrupt, empty or of another task / manifold."""


def executed_velocity(x_hat: torch.Tensor, x_next: torch.Tensor, manifold: str, dt: float) -> torch.Tensor:
    """Goal-frame tangent velocity between consecutive states (the SO(2) angle difference
    wrapped, so crossing +-pi does not read as a full turn)."""
    d = x_next - x_hat
    if manifold == "R2xSO2":
        d = torch.cat([d[..., :2], wrap_angle(d[..., 2:], validate=False)], dim=-1)
    return d / dt


def check_noise(noise: float) -> None:
    """The recording's command noise: a finite std >= 0 (0: none)."""
    if not (math.isfinite(noise) and noise >= 0.0):
        raise DemoError(f"noise={noise} is not valid; give the std of the command noise, a finite number >= 0 "
                        "(0: none)")


@torch.no_grad()
def record_demos(env, demonstrator, episodes: int, noise: float = 0.0,
                 generator: torch.Generator | None = None) -> tuple[TensorDict, dict]:
    """Run ``episodes`` demonstrations on the batched ``env`` (a ``make_env`` env) and return
    their transitions (module docstring) and a summary (success rate, steps).

    ``noise``: the std of Gaussian noise added to every command dim of the executed action
    (command units), drawn from ``generator``; ``command`` keeps the demonstrator's clean
    command. The demonstrations then visit the states just off the demonstrator's path, where a
    learner's own small errors take it, labelled with the demonstrator's correction (DART,
    Laskey et al. 2017): a prior fitted to clean demonstrations only extrapolates there.

    Episodes are taken back to back per env, as ``msvf_rl.training.evaluation.run_episodes``
    does; each env's quota is filled in env order, and transitions are stored episode by episode.
    """
    if episodes < 1:
        raise DemoError(f"episodes={episodes}: need at least 1")
    check_noise(noise)
    base = env.base_env
    n = math.prod(env.batch_size)
    dt = float(base._envs[0].task.control_timestep)
    quota = [episodes // n + (i < episodes % n) for i in range(n)]
    done_count = [0] * n
    current: list[list[TensorDict]] = [[] for _ in range(n)]
    finished: list[tuple[int, int, list[TensorDict]]] = []  # (round, env, steps)
    td = env.reset()
    for _ in range(max(quota) * (base.max_steps + 1)):
        action, field = demonstrator(td["x_hat"])
        executed = action
        if noise > 0.0:
            executed = action.clone()
            cmd = executed[..., : base.command_dim]
            cmd += noise * torch.randn(cmd.shape, generator=generator, dtype=cmd.dtype)
        td["action"] = executed
        td, td_next = env.step_and_maybe_reset(td)
        nxt = td["next"]
        step = TensorDict({
            "pose": td["pose"], "x_hat": td["x_hat"], "action": executed,
            "command": action[..., : base.command_dim], "field": field,
            "velocity": executed_velocity(td["x_hat"], nxt["x_hat"], base.manifold, dt),
            "next": TensorDict({k: nxt[k] for k in ("pose", "x_hat", "reward", "done", "terminated",
                                                    "truncated", "success")}, [n]),
        }, [n])
        done = nxt["done"].reshape(-1)
        for i in range(n):
            if done_count[i] >= quota[i]:
                continue
            current[i].append(step[i])
            if done[i]:
                finished.append((done_count[i], i, current[i]))
                done_count[i] += 1
                current[i] = []
        if all(c >= q for c, q in zip(done_count, quota)):
            break
        td = td_next
    else:
        raise RuntimeError(f"demonstrations did not finish {episodes} episodes within the step limit")
    finished.sort(key=lambda f: (f[0], f[1]))  # episode order, as run_episodes lists them
    parts, steps_to_insert, successes = [], [], []
    for ep, (_, _, steps) in enumerate(finished):
        traj = torch.stack(steps)
        ok = bool(traj["next", "success"][-1].item())
        traj["episode"] = torch.full((len(steps),), ep, dtype=torch.long)
        traj["step"] = torch.arange(len(steps))
        traj["episode_success"] = torch.full((len(steps),), ok)
        parts.append(traj)
        successes.append(ok)
        steps_to_insert.append(len(steps) if ok else base.max_steps)
    summary = dict(episodes=len(finished), success_rate=sum(successes) / len(successes),
                   mean_steps=sum(steps_to_insert) / len(steps_to_insert), dt=dt, noise=float(noise),
                   command_limits=list(base.command_limits), max_steps=base.max_steps)
    return torch.cat(parts), summary


def save_demos(out: Path, transitions: TensorDict, meta: dict) -> Path:
    """Write ``out/meta.json`` and ``out/transitions`` (through a temporary directory renamed into
    place, so an interrupted write leaves no half demonstration set). ``out`` must not exist or
    be empty: demonstrations are never overwritten."""
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise DemoError(f"out={str(out)!r} exists and is not empty; give a new directory")
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    transitions.memmap(tmp / "transitions")
    (tmp / "meta.json").write_text(json.dumps({"format": DEMO_FORMAT, **meta}, indent=2))
    if out.exists():
        out.rmdir()
    tmp.rename(out)
    return out


_REQUIRED = ("pose", "x_hat", "command", "velocity", "episode", "step", "episode_success")


def load_demos(path, task: str | None = None, manifold: str | None = None) -> tuple[TensorDict, dict]:
    """``(transitions, meta)`` of a demonstration set (a directory written by ``save_demos``, or
    an MCAP recording of ``python -m msvf_rl.record``, which needs ``task``). Raises
    :class:`DemoError` naming the problem: missing, corrupt, empty, or of another task/manifold
    than ``task`` / ``manifold`` when they are given.

    Several sets (a list of paths, or one string of comma-separated paths: demonstrations from
    the training region and from elsewhere) load as one: they must share the task and manifold
    (the first set's, unless given), episode numbers follow on from set to set, and ``meta`` is
    the first set's with every set's under ``"sets"``."""
    if isinstance(path, str) and "," in path:
        path = [p for p in path.split(",") if p]
    if isinstance(path, (list, tuple)):
        if not path:
            raise DemoError("no demonstration set given")
        tds, metas = [], []
        for p in path:
            td, meta = load_demos(p, task, manifold)
            task, manifold = meta["task"], meta["manifold"]
            td = td.to_tensordict()  # out of the memory map: the episode numbers change
            if tds:
                td["episode"] = td["episode"] + int(tds[-1]["episode"].max()) + 1
            tds.append(td)
            metas.append(meta)
        common = set.intersection(*(set(t.keys(True, True)) for t in tds))
        merged = torch.cat([t.select(*common) for t in tds])
        return merged, {**metas[0], "sets": metas}
    path = Path(path)
    if path.is_file() and path.suffix == ".mcap":
        return demos_from_mcap(path, task)
    meta_file = path / "meta.json"
    if not meta_file.is_file():
        raise DemoError(f"{str(path)!r} is not a demonstration set (no meta.json; write one with "
                        "python -m msvf_rl.demos, or give an .mcap recording)")
    try:
        meta = json.loads(meta_file.read_text())
        td = TensorDict.load_memmap(path / "transitions")
    except Exception as exc:  # noqa: BLE001 -- any parse/memmap failure is a corrupt set
        raise DemoError(f"demonstrations in {str(path)!r} are corrupt: {exc}") from exc
    if meta.get("format") != DEMO_FORMAT:
        raise DemoError(f"{str(meta_file)!r} has format {meta.get('format')!r}, expected {DEMO_FORMAT!r}")
    missing = [k for k in _REQUIRED if k not in td.keys()]
    if missing:
        raise DemoError(f"demonstrations in {str(path)!r} are corrupt: keys {missing} missing")
    if td.batch_size.numel() == 0:  # (TensorDict.numel() reads 1 for an empty batch)
        raise DemoError(f"demonstrations in {str(path)!r} hold no transitions")
    _check_match(meta, task, manifold, str(path))
    return td, meta


def load_demo_option(key: str, path, task: str, manifold: str | None = None) -> tuple[TensorDict, dict]:
    """:func:`load_demos` for a run option that names a demonstration set (``policy.bc_init``,
    ``sac.demos``): a bad set is a bad value of that option, a ``ConfigError`` naming it."""
    from msvf_rl.training.config import ConfigError

    try:
        return load_demos(path, task=task, manifold=manifold)
    except DemoError as exc:
        raise ConfigError(f"{key}={path}: {exc}") from None


def _check_match(meta: dict, task: str | None, manifold: str | None, where: str) -> None:
    if task is not None and meta.get("task") != task:
        raise DemoError(f"demonstrations in {where!r} are of task {meta.get('task')!r}, not {task!r}")
    if manifold is not None and meta.get("manifold") != manifold:
        raise DemoError(f"demonstrations in {where!r} are on manifold {meta.get('manifold')!r}, "
                        f"not {manifold!r} (learn_rotation must match too)")


def demos_from_mcap(path: Path, task: str | None = None) -> tuple[TensorDict, dict]:
    """Demonstrations from an MCAP recording in ``python -m msvf_rl.record``'s schema
    (``/object/state`` pose and x_hat, ``/policy/action`` action and command, ``/episode``).
    A recording made elsewhere in that schema works too. The task is ``task`` or the one the
    recording's ``msvf_rl.run`` metadata names (``record`` writes it; both given: they must
    agree); a recording with neither is refused. The manifold is read from the x_hat size;
    ``field`` is NaN (a recording holds no demonstrator field)."""
    from mcap.reader import make_reader

    from msvf_rl.recording.mcap_writer import (RUN_METADATA, TOPIC_ACTION, TOPIC_EPISODE, TOPIC_STATE,
                                               JsonDecoderFactory)

    states, actions, episodes = {}, {}, []
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[JsonDecoderFactory()])
            recorded = next((m.metadata for m in reader.iter_metadata() if m.name == RUN_METADATA), {})
            recorded_task = recorded.get("task")
            if task is None and recorded_task is None:
                raise DemoError(f"{str(path)!r} is an MCAP recording that does not name its task: give env=<task>")
            if task is not None and recorded_task is not None and task != recorded_task:
                raise DemoError(f"{str(path)!r} is a recording of task {recorded_task!r}, not {task!r}")
            task = task or recorded_task
            for _, channel, message, decoded in reader.iter_decoded_messages(
                    topics=[TOPIC_STATE, TOPIC_ACTION, TOPIC_EPISODE]):
                t = message.log_time
                if channel.topic == TOPIC_STATE:
                    states[t] = decoded
                elif channel.topic == TOPIC_ACTION:
                    actions[t] = decoded
                else:
                    episodes.append((t, decoded))
    except DemoError:
        raise
    except Exception as exc:  # noqa: BLE001 -- a truncated or foreign file
        raise DemoError(f"MCAP recording {str(path)!r} cannot be read: {exc}") from exc
    if not actions:
        raise DemoError(f"MCAP recording {str(path)!r} has no {TOPIC_ACTION} messages: nothing to learn from")
    dim = len(next(iter(states.values()))["x_hat"]) if states else 0
    # the object manifolds (with rotation) by their tangent size: 3 -> R2xSO2, 6 -> R3xSO3
    manifold = next((m for m in ("R2xSO2", "R3xSO3") if TANGENT_DIM[m] == dim), None)
    if manifold is None:
        raise DemoError(f"MCAP recording {str(path)!r}: x_hat has {dim} values; expected 3 (R2xSO2) or 6 (R3xSO3)")
    from msvf_rl.demos.demonstrator import DEMONSTRATORS

    if task in DEMONSTRATORS and DEMONSTRATORS[task].manifold != manifold:
        raise DemoError(f"MCAP recording {str(path)!r} is on manifold {manifold!r}; task {task!r} is on "
                        f"{DEMONSTRATORS[task].manifold!r}")
    times = sorted(states)
    dt_ns = min(b - a for a, b in zip(times, times[1:])) if len(times) > 1 else 0
    if dt_ns <= 0:
        raise DemoError(f"MCAP recording {str(path)!r} holds fewer than two states")
    ends = sorted((t, e) for t, e in episodes if e.get("done"))
    rows = []
    for t in sorted(actions):
        nxt = states.get(t + dt_ns)
        if t not in states or nxt is None:
            continue  # the state after an episode's last action is the next episode's start
        rows.append((t, states[t], actions[t], nxt))
    if not rows:
        raise DemoError(f"MCAP recording {str(path)!r}: no action has both its state and the next one")

    def episode_of(t):  # index of the first episode end at or after t's successor state
        return next((k for k, (te, _) in enumerate(ends) if te >= t + dt_ns), len(ends))

    f32 = lambda v: torch.tensor(v, dtype=torch.float32)  # noqa: E731
    ep = torch.tensor([episode_of(t) for t, *_ in rows])
    x = torch.stack([f32(s["x_hat"]) for _, s, _, _ in rows])
    xn = torch.stack([f32(s["x_hat"]) for *_, s in rows])
    pose_dim = POSE_DIM[manifold]
    succ_by_ep = {k: bool(e.get("success")) for k, (_, e) in enumerate(ends)}
    step = torch.zeros_like(ep)
    for k in range(1, len(ep)):
        step[k] = step[k - 1] + 1 if ep[k] == ep[k - 1] else 0
    td = TensorDict({
        "pose": torch.stack([f32(s["pose"])[:pose_dim] for _, s, _, _ in rows]),
        "x_hat": x,
        "action": torch.stack([f32(a["action"]) for _, _, a, _ in rows]),
        "command": torch.stack([f32(a["command"]) for _, _, a, _ in rows]),
        "field": torch.full_like(x, float("nan")),
        "velocity": executed_velocity(x, xn, manifold, dt_ns * 1e-9),
        "episode": ep, "step": step,
        "episode_success": torch.tensor([succ_by_ep.get(int(k), False) for k in ep]),
    }, [len(rows)])
    if td["command"].shape[-1] != TANGENT_DIM[manifold]:
        raise DemoError(f"MCAP recording {str(path)!r}: commands have {td['command'].shape[-1]} values, "
                        f"the manifold {manifold} needs {TANGENT_DIM[manifold]} (a learn_rotation=false "
                        "recording cannot fit a full-pose prior)")
    n_eps = len(set(ep.tolist()))
    meta = dict(task=task, manifold=manifold, source=str(path), episodes=n_eps,
                success_rate=sum(succ_by_ep.get(k, False) for k in set(ep.tolist())) / n_eps,
                dt=dt_ns * 1e-9, **({"recorded": dict(recorded)} if recorded else {}))
    _check_match(meta, task, None, str(path))
    return td, meta
