"""Episodes of a trained policy, one after the other, feeding every recording consumer.

``load_run_in_env`` builds a run's env and actor from its ``config.yaml`` and a policy snapshot
(through :mod:`msvf_rl.build`, as training does); ``record_episodes`` runs episodes one after
the other in a single env and feeds every consumer from that one loop: the MCAP file
(``mcap_writer``), the video (``video``) and the returned ``EpisodeTrace`` arrays the plots
(``plots``) read.

Rendering needs ``msvf_rl.recording.video.configure_headless_gl()`` before mujoco is imported,
and ``torchrl.envs`` imports mujoco: so this module imports torchrl and mujoco only inside
its functions.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

__all__ = ["EpisodeTrace", "RunInEnv", "composer_env", "load_run_in_env", "record_episodes"]

_OBS_KEYS = ("pose", "x_hat", "force", "force_normalised")
_POLICY_KEYS = ("action", "loc", "scale", "nominal", "residual")


@dataclass
class EpisodeTrace:
    """One episode: ``pose`` has T + 1 rows (start state included), the per-step keys T."""

    dt: float
    command_dim: int
    pose: np.ndarray
    action: np.ndarray
    loc: np.ndarray
    nominal: np.ndarray | None
    residual: np.ndarray | None
    reward: np.ndarray
    success: bool

    @property
    def steps(self) -> int:
        return len(self.action)

    @property
    def gains_tanh(self) -> np.ndarray:
        """Gain part of the action mean, tanh values in [-1, 1] (T, G); G = 0 without VIC."""
        return self.loc[:, self.command_dim:]


@dataclass
class RunInEnv:
    """A run's snapshot with a seeded env to run it in (``msvf_rl.load_policy`` gives the policy
    alone, without an env)."""

    cfg: object
    env: object
    actor: torch.nn.Module
    info: dict
    epoch: int
    run_dir: Path

    def close(self) -> None:
        self.env.close()


def load_run_in_env(run_dir: str | Path, epoch: int | str | None = None, seed: int = 0, num_envs: int = 1) -> RunInEnv:
    """The env (``num_envs`` copies, seeded) and actor of a run's snapshot (default: the latest)."""
    from msvf_rl.build import build_env, env_info, load_actor
    from msvf_rl.training.run_files import load_run_snapshot

    run_dir = Path(run_dir)
    cfg, epoch, state = load_run_snapshot(run_dir, epoch)
    env = build_env(cfg, num_envs=num_envs, seed=seed)
    info = env_info(env)
    actor = load_actor(cfg, info, state["actor"])
    return RunInEnv(cfg, env, actor, info, epoch, run_dir)


def composer_env(env, index: int = 0):
    """The dm_control composer environment number ``index`` inside a (transformed) InsertionEnv."""
    base = env
    while not hasattr(base, "manifold"):
        base = base.base_env
    return base.composer_envs[index]


def _row(td, keys) -> dict[str, np.ndarray]:
    return {k: td.get(k)[0].detach().cpu().numpy() for k in keys if k in td.keys()}


def record_episodes(env, actor, episodes: int, *, deterministic: bool = True,
                    mcap_path: str | Path | None = None, video_path: str | Path | None = None,
                    camera: str | int | None = None, frame_every: int = 2, size=(240, 320),
                    metadata: dict | None = None) -> list[EpisodeTrace]:
    """Run ``episodes`` episodes of ``actor`` in env 0 of ``env``, one after the other.

    MCAP log time is simulation time: episode k starts one control step after episode k - 1
    ended. ``metadata`` goes into the MCAP as its ``msvf_rl.run`` record. The video gets every
    ``frame_every``-th control step (real-time playback), from ``camera`` (None: the task's own,
    ``InsertionTask.camera``). On SIGINT/SIGTERM the loop stops after
    the current step, the files are finalised, and then ``KeyboardInterrupt`` is raised.
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

    from msvf_rl.recording.mcap_writer import RUN_METADATA, McapRecorder, SceneLogger
    from msvf_rl.training.interrupts import deferred_interrupt
    from msvf_rl.recording.video import FrameRenderer, VideoWriter

    cenv = composer_env(env)
    camera = getattr(cenv.task, "camera", -1) if camera is None else camera
    dt = float(cenv.task.control_timestep)
    step_ns = round(dt * 1e9)
    command_dim = int(cenv.task.command_dim)
    traces: list[EpisodeTrace] = []
    explore = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with contextlib.ExitStack() as stack:
        stop = stack.enter_context(deferred_interrupt())
        log = None
        if mcap_path is not None:
            recorder = stack.enter_context(McapRecorder(mcap_path))
            if metadata:
                recorder.write_metadata(RUN_METADATA, metadata)
            log = SceneLogger(recorder, cenv)
        video = stack.enter_context(VideoWriter(video_path, fps=1.0 / (dt * frame_every))) if video_path else None
        renderer = None
        stack.enter_context(torch.no_grad())
        stack.enter_context(set_exploration_type(explore))

        t0 = 0
        for ep in range(episodes):
            td = env.reset()
            if ep == 0:
                # After the first reset: composer builds a new Physics there.
                if log is not None:
                    log.static_scene(t0)
                if video is not None:
                    renderer = stack.enter_context(FrameRenderer(cenv.physics.model.ptr, camera, *size))
            obs = [_row(td, _OBS_KEYS)]
            policy_rows, rewards = [], []
            k, done, success = 0, False, False
            while not done and not stop.requested:
                t = t0 + k * step_ns
                if log is not None:
                    log.state(t, obs[-1])
                if video is not None and k % frame_every == 0:
                    video.append(renderer.render(cenv.physics.data.ptr))
                td = actor(td)
                policy_rows.append(_row(td, _POLICY_KEYS))
                td = env.step(td)
                nxt = td.get("next")
                reward = float(nxt.get("reward")[0])
                done = bool(nxt.get("done")[0])
                success = bool(nxt.get("success")[0])
                rewards.append(reward)
                obs.append(_row(nxt, _OBS_KEYS))
                if log is not None:
                    log.action(t, policy_rows[-1], command_dim)
                    log.gains(t)
                    log.episode_step(t + step_ns, ep, k + 1, reward, success, done)
                td = step_mdp(td)
                k += 1
            if stop.requested and not policy_rows:
                break
            # The final state of the episode (the env resets only on the next reset call).
            if log is not None:
                log.state(t0 + k * step_ns, obs[-1])
            if video is not None:
                video.append(renderer.render(cenv.physics.data.ptr))
            stacked = {key: np.stack([r[key] for r in policy_rows]) for key in policy_rows[0]}
            traces.append(EpisodeTrace(
                dt=dt, command_dim=command_dim, pose=np.stack([o["pose"] for o in obs]),
                action=stacked["action"], loc=stacked["loc"], nominal=stacked.get("nominal"),
                residual=stacked.get("residual"), reward=np.array(rewards), success=success))
            t0 += (k + 1) * step_ns
            if stop.requested:
                break
    stop.check()
    return traces
