"""See what a trained policy does: MCAP recordings for Foxglove, videos, field and gain plots.

``python -m msvf_rl.record run=<run_dir> [episodes=3] [epoch=N] [deterministic=true] [seed=0]
[out=<path>] [video=true]`` runs ``episodes`` episodes one after the other and writes
``<run_dir>/recordings/epoch_<N>.mcap`` plus a video next to it (``epoch_<N>.mp4``).
``out=<file>.mcap`` names the MCAP (the video goes next to it as .mp4); ``out=<file>.gif`` or
``out=<file>.mp4`` names the video (the MCAP goes next to it as .mcap). Topics and schemas:
``msvf_rl/recording/mcap_writer.py``. Ctrl-C stops after the current step and still leaves a
complete, readable MCAP file (exit status 130).

Same options, other outputs (``video`` is ignored):

- ``python -m msvf_rl.plot_fields run=<box2d run>``: linear nominal, learned MSVF nominal and
  nominal + residual over the workspace at theta = 0 with ``episodes`` evaluation
  trajectories (thesis fig. 4.3) -> ``<run_dir>/plots/vector_field_epoch_<N>.png``;
- ``python -m msvf_rl.plot_gains run=<vic=true run>``: the gain actions (tanh of the gain part
  of the action mean) over one episode (thesis fig. 5.8) -> ``<run_dir>/plots/gains_epoch_<N>.png``.

Rendering is offscreen: ``MUJOCO_GL`` is set to egl (else osmesa) unless already set, see
``msvf_rl/recording/video.py``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
import torch  # before mujoco and dm_control: STACK_NOTES

from msvf_rl.recording.video import configure_headless_gl
from msvf_rl.training.cli import CONF_DIR, check_composition, check_overrides, check_run_target, fail
from msvf_rl.training.config import ConfigError, RecordConfig, register_configs
from msvf_rl.training.run_files import CheckpointError

PROG = "msvf_rl.record"
VIDEO_SUFFIXES = (".mp4", ".gif")
register_configs()


def output_paths(run_dir: Path, epoch: int, out: str | None, video: bool) -> tuple[Path, Path | None]:
    """(MCAP path, video path or None) following the rules of the module docstring."""
    if out is None:
        mcap = Path(run_dir) / "recordings" / f"epoch_{epoch}.mcap"
        vid = mcap.with_suffix(".mp4")
    elif Path(out).suffix.lower() in VIDEO_SUFFIXES:
        vid = Path(out)
        mcap = vid.with_suffix(".mcap")
    else:
        mcap = Path(out)
        vid = mcap.with_suffix(".mp4")
    return mcap, (vid if video else None)


def record_run(run_dir: Path, rcfg, prog: str = PROG) -> tuple[Path, Path | None]:
    from msvf_rl.recording import load_run_in_env, record_episodes
    from msvf_rl.recording.video import TASK_CAMERAS

    pol = load_run_in_env(run_dir, rcfg.epoch, seed=rcfg.seed)
    mcap, vid = output_paths(run_dir, pol.epoch, rcfg.out, rcfg.video)
    print(f"{prog}: recording {rcfg.episodes} episode(s) of epoch {pol.epoch} to {mcap}", flush=True)
    try:
        traces = record_episodes(pol.env, pol.actor, rcfg.episodes, deterministic=rcfg.deterministic,
                                 mcap_path=mcap, video_path=vid, camera=TASK_CAMERAS[pol.cfg.env.name])
    except KeyboardInterrupt as exc:
        print(f"{prog}: interrupted ({exc}); {mcap} holds the episodes so far", file=sys.stderr)
        raise SystemExit(130) from None
    finally:
        pol.close()
    wins = sum(t.success for t in traces)
    print(f"{prog}: {wins}/{len(traces)} inserted; wrote {mcap}" + (f" and {vid}" if vid else ""))
    return mcap, vid


def plot_fields_run(run_dir: Path, rcfg, prog: str = "msvf_rl.plot_fields") -> Path:
    from msvf_rl.recording import composer_env, load_run_in_env, record_episodes
    from msvf_rl.recording.mcap_writer import geom_boxes, static_box_geoms
    from msvf_rl.recording.plots import plot_vector_fields, policy_fields

    pol = load_run_in_env(run_dir, rcfg.epoch, seed=rcfg.seed)
    try:
        if pol.info["pose_dim"] != 3:
            raise ConfigError(f"plot_fields needs a 2-D task (env=box2d); {run_dir} is env={pol.cfg.env.name}")
        traces = record_episodes(pol.env, pol.actor, rcfg.episodes, deterministic=rcfg.deterministic)
        physics = composer_env(pol.env).physics
        m, d = physics.model.ptr, physics.data.ptr
        # The 2-D fixture's boxes are axis-aligned: their x-y footprint is a rectangle.
        rects = [(pos[:2], size[:2], rgba) for pos, _, size, rgba in geom_boxes(m, d, static_box_geoms(m))]
        extra = {"force_normalised": pol.info["force_dim"]} if pol.cfg.force_obs else {}
        fields = policy_fields(pol.actor, pol.cfg.policy.method, pol.info["manifold"], pol.info["pose_dim"], extra)
    finally:
        pol.close()
    path = Path(rcfg.out) if rcfg.out else Path(run_dir) / "plots" / f"vector_field_epoch_{pol.epoch}.png"
    plot_vector_fields(fields, [t.pose[:, :2] for t in traces], rects=rects, path=path)
    print(f"{prog}: wrote {path} ({len(traces)} trajectories, {sum(t.success for t in traces)} inserted)")
    return path


def plot_gains_run(run_dir: Path, rcfg, prog: str = "msvf_rl.plot_gains") -> Path:
    from msvf_rl.recording import load_run_in_env, record_episodes
    from msvf_rl.recording.plots import plot_gains

    pol = load_run_in_env(run_dir, rcfg.epoch, seed=rcfg.seed)
    try:
        if pol.info["gain_dim"] == 0:
            raise ConfigError(f"plot_gains needs a run trained with vic=true; {run_dir} has vic=false")
        (trace,) = record_episodes(pol.env, pol.actor, 1, deterministic=rcfg.deterministic)
    finally:
        pol.close()
    path = Path(rcfg.out) if rcfg.out else Path(run_dir) / "plots" / f"gains_epoch_{pol.epoch}.png"
    outcome = f"inserted after {trace.steps} steps" if trace.success else f"not inserted in {trace.steps} steps"
    plot_gains(trace.gains_tanh, trace.dt, title=f"{pol.cfg.env.name} {pol.cfg.policy.method}, "
               f"epoch {pol.epoch}: {outcome}", path=path)
    print(f"{prog}: wrote {path}")
    return path


def run_command(prog: str, action, rcfg) -> None:
    """Shared body of the record / plot entry points: checks, then one error line on failure."""
    check_run_target(prog, rcfg)
    if rcfg.threads > 0:  # 0: torch's default (TrainConfig.threads)
        torch.set_num_threads(rcfg.threads)
    try:
        action(Path(rcfg.run), rcfg, prog)
    except (ConfigError, CheckpointError) as exc:
        fail(prog, str(exc))


def entry_point(prog: str, action):
    """``python -m`` entry of one command: override checks, then Hydra on conf/record.yaml."""
    @hydra.main(config_path=CONF_DIR, config_name="record", version_base="1.3")
    def main(rcfg) -> None:
        run_command(prog, action, rcfg)

    # First: the GL backend is fixed when mujoco is imported (torchrl.envs imports it too).
    configure_headless_gl()
    check_overrides(prog, sys.argv[1:], RecordConfig)
    check_run_target(prog, check_composition(prog, sys.argv[1:], "record"))
    main()


if __name__ == "__main__":
    entry_point(PROG, record_run)
