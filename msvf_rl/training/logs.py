"""Where a training epoch's row goes: ``metrics.csv`` (always), TensorBoard and Weights & Biases
(through ``torchrl.record.loggers``), the progress bar, and at snapshot epochs one log line
(logger ``msvf_rl.train``: the console and Hydra's ``<run>/train.log``), so a run with
``progress=false`` (a cluster job's log) still says how it is doing.

``metrics.csv`` stays msvf_rl's own ``CSVLog`` (one file, one row per epoch, a header fixed by
the config, rows after the checkpoint dropped on resume): torchrl's ``CSVLogger`` writes one
file per scalar and cannot truncate a resumed run's rows.
"""

from __future__ import annotations

import logging
import math
import warnings
from pathlib import Path

from omegaconf import OmegaConf

from msvf_rl import registry
from msvf_rl.training.run_files import CSVLog, is_snapshot_epoch, write_run_metadata

# ClipPPOLoss's outputs averaged over the epoch's updates, in the order it returns them.
PPO_LOSS_COLUMNS = ("loss_objective", "clip_fraction", "kl_approx", "entropy", "loss_entropy", "loss_critic")
# SACLoss' outputs averaged over the epoch's updates (NaN in warm-up epochs).
SAC_LOSS_COLUMNS = ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy")
EVAL_COLUMNS = ("eval_success", "eval_steps")  # filled at snapshot epochs only
log = logging.getLogger("msvf_rl.train")


def progress_bar(total: int, desc: str, unit: str, **kwargs):
    """The one progress bar of training, fitting and evaluation: a terminal's, and a notebook's;
    off where stderr is a file or a pipe (``... > fit.log``, a cluster job's log), where its
    carriage-return updates piled up into one line of megabytes (``disable=None``)."""
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=None, **kwargs)


def metrics_columns(cfg) -> list[str]:
    """The columns of metrics.csv, fixed by the configuration before the first row, so every
    row of a run (evaluated or not, resumed or not) has the same, complete header. A row with
    a key not listed here is an error of this function (CSVLog refuses it), never a lost column."""
    method = registry.method(cfg.policy.method)
    sac = cfg.algo.name == "sac"
    cols = ["epoch", "frames", "success", "steps", "episodes", "unstable", "reward",
            *(SAC_LOSS_COLUMNS if sac else PPO_LOSS_COLUMNS)]
    if method.has_msvf and (cfg.sac if sac else cfg.ppo).fix_center_coef > 0:
        cols.append("loss_fix_center")
    if sac:
        cols += ["log_std", "updates", "buffer", "fps", "collect_s", "update_s", "wall_s"]
    else:  # updates: the minibatch steps taken, where ppo.target_kl may stop an epoch's early
        cols += ["log_std", *(["updates"] if cfg.ppo.get("target_kl") is not None else []),
                 "fps", "collect_s", "wall_s"]
    if method.nominal is not None:  # policies with a nominal (modules.prior_diagnostics)
        cols.append("prior_over_limit")
        if method.has_msvf:
            cols += ["msvf_speed", "msvf_gain", "msvf_angle_deg"]
    if method.has_msvf:
        cols.append("center_error")
    return cols + list(EVAL_COLUMNS)


def snapshot_line(cfg, epoch: int, row: dict, ep: dict) -> str:
    """The log line of a snapshot epoch: the epoch's training episodes, the quick evaluation
    (when ``eval_episodes`` > 0) and the training time so far."""
    train = ("no training episode ended" if ep["episodes"] == 0 else
             f"training episodes success {ep['success']:.2f}, steps {ep['steps']:.1f}")
    evaluation = (f"; evaluation ({cfg.eval_episodes} episodes) success {row['eval_success']:.2f}, "
                  f"steps {row['eval_steps']:.1f}" if "eval_success" in row else "")
    return f"epoch {epoch}/{cfg.epochs}: {train}{evaluation}; {row['wall_s'] / 60:.1f} min"


def progress_postfix(ep: dict, fps: float) -> str:
    """The bar's figures of the epoch's finished episodes; an epoch in which no episode ended
    (the first epochs of a horizon shorter than an episode) has none, and says so."""
    if ep["episodes"] == 0:
        return f"fps={fps:.0f}, success=- (no episode ended this epoch)"
    return f"fps={fps:.0f}, success={ep['success']:.2f}, steps={ep['steps']:.1f}"


def _scalar_loggers(cfg, run_dir: Path) -> list:
    """TensorBoard (``<run_dir>/tensorboard``) and W&B loggers, as the config asks."""
    loggers = []
    if cfg.tensorboard:
        from torchrl.record.loggers import TensorboardLogger

        try:
            loggers.append(TensorboardLogger(exp_name="tensorboard", log_dir=str(run_dir)))
        except ImportError:  # a dependency since issue 28; an older environment may lack it
            warnings.warn("tensorboard is not installed: this run writes no tensorboard/ logs "
                          "(pip install tensorboard, or tensorboard=false to silence this)", stacklevel=3)
    if cfg.wandb:
        from torchrl.record.loggers import WandbLogger  # optional dependency: pip install msvf_rl[wandb]

        loggers.append(WandbLogger(exp_name=run_dir.name, save_dir=str(run_dir),
                                   config=OmegaConf.to_container(cfg, resolve=True)))
    return loggers


class RunLogs:
    """metrics.csv, the scalar loggers and the bar of one training call; ``close()`` ends them
    (also after Ctrl-C: the caller's ``finally``)."""

    def __init__(self, cfg, run_dir: Path, start_epoch: int, resumed: bool):
        run_dir = Path(run_dir)
        self.csv = CSVLog(run_dir / "metrics.csv", metrics_columns(cfg), resume_epoch=start_epoch if resumed else None)
        if not resumed:
            write_run_metadata(run_dir, cfg)
        self.loggers = _scalar_loggers(cfg, run_dir)
        self.cfg = cfg
        self.bar = self._redirect = None
        if cfg.progress:
            from tqdm.contrib.logging import logging_redirect_tqdm

            desc = f"{cfg.env.name}/{cfg.policy.method}/{cfg.algo.name}"
            self.bar = progress_bar(cfg.epochs, desc, "epoch", initial=start_epoch)
            # the console's log lines go above the bar instead of through it
            self._redirect = logging_redirect_tqdm()
            self._redirect.__enter__()

    def scalars(self, row: dict, epoch: int, ep: dict) -> None:
        """The row's finite numbers to TensorBoard/W&B, and one step of the bar."""
        finite = {k: v for k, v in row.items() if isinstance(v, (int, float)) and math.isfinite(v)}
        for logger in self.loggers:
            logger.log_metrics(finite, step=epoch)
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix_str(progress_postfix(ep, row["fps"]))
        if is_snapshot_epoch(self.cfg, epoch):
            log.info(snapshot_line(self.cfg, epoch, row, ep))

    def close(self) -> None:
        if self._redirect is not None:
            self._redirect.__exit__(None, None, None)
        if self.bar is not None:
            self.bar.close()
        for logger in self.loggers:
            logger.close()
