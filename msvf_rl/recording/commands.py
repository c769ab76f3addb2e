"""What ``python -m msvf_rl.record``, ``plot_fields`` and ``plot_gains`` do to a training run,
as library functions ``f(run_dir, rcfg, prog) -> written path(s)`` (``rcfg``: a
``RecordConfig``); the command lines are msvf_rl/record.py, plot_fields.py and plot_gains.py."""

from __future__ import annotations

import sys
from pathlib import Path

from msvf_rl.training.config import ConfigError

VIDEO_SUFFIXES = (".mp4", ".gif")


def output_paths(run_dir: Path, epoch: int, out: str | None, video: bool) -> tuple[Path, Path | None]:
    """(MCAP path, video path or None) following the rules of the module docstring."""
    if out is None:
        mcap = Path(run_dir) / "recordings" / f"epoch_{epoch}.mcap"
        vid = mcap.with_suffix(".mp4")
    elif Path(out).suffix.lower() in VIDEO_SUFFIXES:
        vid = Path(out)
        mcap = vid.with_suffix(".mcap")
    elif Path(out).suffix.lower() == ".mcap":
        mcap = Path(out)
        vid = mcap.with_suffix(".mp4")
    else:
        raise ConfigError(f"out={out} is not valid; give a recording (.mcap) or a video "
                          f"({', '.join(VIDEO_SUFFIXES)}) path, the other file goes next to it")
    return mcap, (vid if video else None)


def refuse_to_overwrite(paths, overwrite: bool) -> None:
    """A recording at an output path may be the only copy (an MCAP brought from elsewhere as
    demonstrations, another run's episodes): it is replaced only with ``overwrite=true``."""
    held = [str(p) for p in paths if p is not None and Path(p).exists()]
    if held and not overwrite:
        raise ConfigError(f"{' and '.join(held)} already exist{'s' if len(held) == 1 else ''}; give another out= "
                          "or overwrite=true to replace (nothing was written)")


def record_run(run_dir: Path, rcfg, prog: str = "msvf_rl.record") -> tuple[Path, Path | None]:
    from msvf_rl.recording import load_run_in_env, record_episodes

    pol = load_run_in_env(run_dir, rcfg.epoch, seed=rcfg.seed)
    try:
        mcap, vid = output_paths(run_dir, pol.epoch, rcfg.out, rcfg.video)
        refuse_to_overwrite((mcap, vid), rcfg.overwrite)
    except ConfigError:
        pol.close()
        raise
    print(f"{prog}: recording {rcfg.episodes} episode(s) of epoch {pol.epoch} to {mcap}", flush=True)
    try:
        traces = record_episodes(pol.env, pol.actor, rcfg.episodes, deterministic=rcfg.deterministic,
                                 mcap_path=mcap, video_path=vid,
                                 metadata=dict(task=pol.cfg.env.name, learn_rotation=pol.cfg.learn_rotation,
                                               vic=pol.cfg.vic, run=Path(run_dir).resolve(), epoch=pol.epoch))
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
