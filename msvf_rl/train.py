"""Train a policy: ``python -m msvf_rl.train env=box2d policy=msvf_residual vic=false``.

Sweeps: ``python -m msvf_rl.train -m seed='range(3)' policy=mlp,msvf_residual``
(``hydra/launcher=joblib`` for parallel local runs, ``hydra/launcher=slurm`` on a cluster).
Resume: ``python -m msvf_rl.train resume=<run_dir>`` (writes into that run directory).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import sys
import warnings
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from msvf_rl.training.cli import (CONF_DIR, check_composition, check_overrides, check_task_group, default_sigpipe,
                                 fail, quote_override)
from msvf_rl.training.config import (CONFIG_GROUPS, ConfigError, TrainConfig, check_algo_overrides, check_minibatch,
                                     register_configs, validate_config)
from msvf_rl.training.divergence import TrainingDiverged
from msvf_rl.training.run_files import CheckpointError, DiskFullError, checkpoint_epoch, load_checkpoint, load_run_config

PROG = "msvf_rl.train"
register_configs()


# What a resumed run may change on the command line: its epoch budget (it may grow) and how it
# runs on this machine; everything else is the run's own configuration.
RESUME_OVERRIDES = ("epochs", "threads", "progress")


def resumed_config(cfg, overridden: set[str], load_checkpoint_too: bool = False):
    """The configuration a ``resume=<run_dir>`` run continues with: the run's own, except the
    RESUME_OVERRIDES given on the command line. ``load_checkpoint_too``: also load the
    checkpoint (the training loads it again), so that a corrupt one fails before Hydra creates
    anything."""
    run_dir = Path(cfg.resume)
    if not run_dir.is_dir():
        raise CheckpointError(f"resume={run_dir} does not exist; give a run directory written by python -m {PROG}")
    saved = load_run_config(run_dir)
    if not (run_dir / "checkpoint.pt").is_file():
        raise CheckpointError(f"{str(run_dir)!r} holds no checkpoint.pt to resume from "
                              "(the run ended before its first epoch finished)")
    if load_checkpoint_too:
        try:
            load_checkpoint(run_dir / "checkpoint.pt", required=("format", "epoch", "actor"))
        except CheckpointError as exc:
            snapshots = sorted((run_dir / "policy").glob("epoch_*.pt"))
            if not snapshots:
                raise
            raise CheckpointError(f"{exc}; nothing was changed, and the run's {len(snapshots)} policy snapshots "
                                  f"(policy/epoch_N.pt) still evaluate: python -m msvf_rl.evaluate run={run_dir}") from None
    try:
        out = OmegaConf.merge(OmegaConf.structured(TrainConfig), saved)
    except OmegaConfBaseException as exc:
        raise CheckpointError(f"{run_dir / 'config.yaml'} is not a msvf_rl training configuration "
                              f"({str(exc).splitlines()[0]})") from None
    for key in RESUME_OVERRIDES:
        if key in overridden:
            out[key] = cfg[key]
    out.resume = str(run_dir)
    return out


def _override_keys(argv: list[str]) -> set[str]:
    return {a.split("=", 1)[0].lstrip("+~") for a in argv if "=" in a and not a.startswith("-")}


def refuse_to_overwrite(run_dir: Path) -> None:
    """A new run into a directory that holds one (a checkpoint) would write its metrics and
    checkpoint over the old run's; the old run is continued with ``resume=``, not restarted."""
    if (Path(run_dir) / "checkpoint.pt").is_file():
        epoch = checkpoint_epoch(run_dir)
        held = "a run (its checkpoint.pt does not load)" if epoch is None else f"a run trained to epoch {epoch}"
        raise ConfigError(f"hydra.run.dir={run_dir} already holds {held}; a new run would overwrite it: continue "
                          f"it with python -m {PROG} resume={run_dir}, or give another hydra.run.dir (nothing was written)")


def check_loggers(cfg) -> None:
    """The optional loggers a training run opens are installed (evaluating a run needs none of
    them, so this is not a ``validate_config`` check)."""
    import importlib.util

    if cfg.get("wandb") and importlib.util.find_spec("wandb") is None:  # once a torchrl traceback in the run
        raise ConfigError("wandb=true needs the wandb package: pip install 'msvf_rl[wandb]' (WANDB_MODE=offline "
                          "logs without a network), or wandb=false; metrics.csv and tensorboard/ log every run")


def check_demo_sets(cfg) -> None:
    """The demonstration sets a new run reads (``policy.bc_init``, SAC's ``sac.demos``) exist,
    load and are of the run's task; their manifold and action size are checked again once the
    env is built. Raises ``ConfigError`` naming the option."""
    from msvf_rl.demos import load_demo_option  # tensordict: only where a run names a set

    if cfg.policy.get("bc_init"):
        load_demo_option("policy.bc_init", cfg.policy.bc_init, cfg.env.name)
    if cfg.algo.name == "sac" and cfg.sac.demos:
        load_demo_option("sac.demos", cfg.sac.demos, cfg.env.name)


def check_env_options(cfg) -> None:
    """Build the run's composer task once (its MJCF only: no physics step, no batched env), so a
    bad env option (a ``start_region`` key the task has not, a start range it cannot place the
    object in, a clearance) is a ``ConfigError`` naming it, before the run directory exists.
    The task's pose then bounds PPO's minibatch (``check_minibatch``)."""
    from msvf_rl.build import env_kwargs
    from msvf_rl.geometry import POSE_DIM

    with warnings.catch_warnings():
        # The first torchrl import, here in __main__ before Hydra's job: Python's default filter
        # would show torchrl's import-time DeprecationWarnings about its own classes.
        warnings.simplefilter("ignore", DeprecationWarning)
        from msvf_rl.envs.registry import make_task

    kw = env_kwargs(cfg)
    kw.pop("force_obs")  # an option of the TorchRL env, not of the task
    key = f"{cfg.env.name} {kw!r}"
    manifold = _CHECKED_ENV_OPTIONS.get(key)  # a seed sweep's jobs share their task
    if manifold is None:
        try:
            manifold = make_task(cfg.env.name, **kw).manifold_full
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"env={cfg.env.name}: {exc}") from None
        _CHECKED_ENV_OPTIONS[key] = manifold
    check_minibatch(cfg, has_quaternion=POSE_DIM[manifold] == 7)


_CHECKED_ENV_OPTIONS: dict[str, str] = {}  # task and options -> the task's pose manifold


def sweep_jobs(argv: list[str]) -> list[list[str]]:
    """The override lists of a sweep's jobs, as Hydra's basic sweeper (which the joblib and
    submitit launchers run under) expands them: ``seed=0,1 env=box2d,box3d`` is four jobs, and
    ``+experiment=vic`` adds its ``hydra.sweeper.params`` before the command line's."""
    from hydra import compose, initialize_config_dir
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    parser = OverridesParser.create()
    try:
        fixed = [o.input_line for o in parser.parse_overrides(argv) if not o.is_sweep_override()]
        check_task_group(PROG, fixed)
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3", job_name=PROG):
            hydra_cfg = compose(config_name="config", overrides=fixed, return_hydra_config=True).hydra
        params = [f"{k}={v}" for k, v in (hydra_cfg.sweeper.get("params") or {}).items()]
        parsed = parser.parse_overrides(params + argv)
    except (HydraException, OmegaConfBaseException) as exc:
        fail(PROG, str(exc).splitlines()[0])
    return [job for batch in BasicSweeper.split_arguments(parsed, None) for job in batch]


# Hydra's mutually exclusive modes, by flag
HYDRA_MODES = {"-m": "--multirun", "--multirun": "--multirun", "-r": "--run", "--run": "--run", "-c": "--cfg",
               "--cfg": "--cfg", "-i": "--info", "--info": "--info", "-sc": "--shell-completion",
               "--shell-completion": "--shell-completion"}


def precheck(argv: list[str]) -> list[str]:
    """Everything that can be checked before Hydra creates the run directory, in seconds: a bad
    value ends here with one line and leaves no folder behind. The config checks come first,
    before torchrl is imported; the task's checks last, by building the composer task. A sweep
    (-m) checks each of its jobs. Returns extra overrides: a resume writes into the run it
    resumes (its Hydra log appended to <run>/train.log, its .hydra/ left as the original run
    wrote it) instead of a new, empty outputs/<time>_... folder."""
    flags = [a for a in argv if a.startswith("-")]
    modes = sorted({HYDRA_MODES[f] for f in flags if f in HYDRA_MODES})
    if len(modes) > 1:  # Hydra's answer was a ValueError traceback
        fail(PROG, f"{' and '.join(modes)} cannot be combined: Hydra runs one of them at a time (--cfg job "
                   "prints one run's configuration; -m runs a sweep)")
    if flags and set(flags) <= {"-m", "--multirun"}:
        # Every job of the sweep is checked as its own run would be, before the first starts: a bad
        # value in one job (seed=0,-1) once ended the sweep after the jobs before it had trained.
        # The configuration checks of all jobs first (seconds, no torchrl), then the heavier ones.
        check_overrides(PROG, argv, TrainConfig, groups=CONFIG_GROUPS)
        cfgs = [_checked_config(job) for job in sweep_jobs([a for a in argv if a not in flags])]
        for cfg in cfgs:
            if cfg is not None:
                _check_task(cfg)
        if cfgs and cfgs[0] is not None:
            _note_no_sac_update(cfgs[0])
        return []
    cfg = _checked_config(argv)
    if cfg is None:  # other Hydra flags (--cfg, --info, ...): Hydra answers them
        return []
    _note_experiment_without_multirun(argv)
    _check_task(cfg)  # a refusal first: a note about a run that does not start would only confuse
    _note_no_sac_update(cfg)
    if cfg.resume and "hydra.run.dir" not in _override_keys(argv):
        return [quote_override("hydra.run.dir", cfg.resume), "hydra.output_subdir=null"]
    return []


def _note_experiment_without_multirun(argv: list[str]) -> None:
    """``+experiment=vic`` is a sweep (its ``hydra.sweeper.params``); without -m Hydra trains
    one run with the config's own values of the swept keys, which a user easily takes for the
    experiment. Say so, and go on: it is a valid run."""
    experiments = [a.lstrip("+") for a in argv if a.lstrip("+").startswith("experiment=")]
    if not experiments:
        return
    jobs = sweep_jobs(argv)
    if len(jobs) > 1:
        swept = sorted({o.split("=", 1)[0] for job in jobs for o in job} - {o.split("=", 1)[0] for o in argv})
        keys = ", ".join(swept[:-1]) + f" and {swept[-1]}" if len(swept) > 1 else swept[0]
        print(f"{PROG}: note: +{experiments[0]} is a sweep of {len(jobs)} runs (over {keys}); without -m this trains "
              f"one run with the config's own {keys}. Add -m to run the sweep.",
              file=sys.stderr, flush=True)


def _note_no_sac_update(cfg) -> None:
    """SAC takes no gradient step before ``sac.warmup_frames`` frames are in the buffer: a short
    run (``epochs=2`` to try it out) collects, evaluates and snapshots the initial policy and
    reads like training. Say so, and go on (a warm-up-only run is valid, e.g. to fill a buffer)."""
    if cfg.algo.name != "sac":
        return
    frames = cfg.epochs * cfg.num_envs * cfg.sac.horizon
    if frames < cfg.sac.warmup_frames:
        print(f"{PROG}: note: algo=sac takes no update before sac.warmup_frames={cfg.sac.warmup_frames} frames; "
              f"this run collects {frames} (epochs={cfg.epochs} x num_envs={cfg.num_envs} x "
              f"sac.horizon={cfg.sac.horizon}), so its policy stays the initial one. Lower sac.warmup_frames "
              f"or raise epochs to train.", file=sys.stderr, flush=True)


def _checked_config(argv: list[str]):
    """One run's composed and validated configuration (a resume's: the run's own), or None
    where Hydra flags other than -m ask Hydra itself. No torchrl import, no task built."""
    check_overrides(PROG, argv, TrainConfig, groups=CONFIG_GROUPS)
    cfg = check_composition(PROG, argv, "config")
    if cfg is None:
        return None
    try:
        if cfg.resume:
            cfg = resumed_config(cfg, _override_keys(argv), load_checkpoint_too=True)
            fixed = sorted(k for k in _override_keys(argv) - {"resume", *RESUME_OVERRIDES} if k.split(".")[0] != "hydra")
            if fixed:  # once ignored without a word
                raise ConfigError(f"resume= continues {cfg.resume} with its own configuration: {', '.join(fixed)} "
                                  f"cannot change (only {', '.join(RESUME_OVERRIDES)} may be given)")
        else:
            check_algo_overrides(cfg, _override_keys(argv))
            from hydra.core.override_parser.overrides_parser import OverridesParser

            # Hydra's parser: the value may be quoted (hydra.run.dir='a b'), as quote_override writes it
            for o in OverridesParser.create().parse_overrides([a for a in argv if a.startswith("hydra.run.dir=")]):
                refuse_to_overwrite(Path(str(o.value())))
        validate_config(cfg)
        check_loggers(cfg)
    except (ConfigError, CheckpointError) as exc:
        fail(PROG, str(exc))
    return cfg


def _check_task(cfg) -> None:
    """The checks that build things: the demonstration sets, the composer task and a prior's
    checkpoint. A resume's were checked when the run started."""
    if cfg.resume:
        return
    try:
        check_demo_sets(cfg)
        check_env_options(cfg)
        if any(cfg.policy.get(k) for k in ("nominal_init", "freeze_nominal", "bc_init")):
            from msvf_rl.training.pretrain import prior_config  # imports the training stack

            prior_config(cfg)  # a wrong or mismatched prior checkpoint ends here too
    except (ConfigError, CheckpointError) as exc:
        fail(PROG, str(exc))


def _interrupted(run_dir: Path):
    """Ctrl-C: one line saying what is on disk and how to continue, instead of a traceback."""
    ckpt = run_dir / "checkpoint.pt"
    if ckpt.is_file():
        epoch = checkpoint_epoch(run_dir)
        held = "the last finished epoch" if epoch is None else f"epoch {epoch}"
        msg = f"interrupted; {ckpt} holds {held}: continue with python -m {PROG} resume={run_dir}"
    else:
        msg = f"interrupted before the first epoch finished; {run_dir} holds no checkpoint to resume"
    print(f"\n{PROG}: {msg}", file=sys.stderr, flush=True)
    raise SystemExit(130)


@hydra.main(config_path=CONF_DIR, config_name="config", version_base="1.3")
def main(cfg) -> float | None:
    # ParallelEnv workers and joblib (loky) workers must not fork a process holding torch threads.
    multiprocessing.set_start_method("spawn", force=True)
    try:
        resume_state = None
        if cfg.resume:
            overridden = {o.split("=", 1)[0] for o in HydraConfig.get().overrides.task}
            cfg = resumed_config(cfg, overridden)
            run_dir = Path(cfg.resume)
        else:
            run_dir = Path(HydraConfig.get().runtime.output_dir)
            refuse_to_overwrite(run_dir)  # a sweep's job dir, which the precheck does not see
            check_algo_overrides(cfg, {o.split("=", 1)[0] for o in HydraConfig.get().overrides.task})
        validate_config(cfg)
        if not cfg.resume:  # a resumed run's config already holds its prior's MSVF options
            from msvf_rl.training.pretrain import prior_config

            prior_config(cfg)  # the MSVF options of policy.nominal_init's checkpoint
            check_demo_sets(cfg)  # a sweep's job, which the precheck does not see
            check_env_options(cfg)
    except (ConfigError, CheckpointError) as exc:
        fail(PROG, str(exc))
    tb = f"; tensorboard --logdir {run_dir / 'tensorboard'}" if cfg.tensorboard else ""
    print(f"{PROG}: {'resuming' if cfg.resume else 'training'} {cfg.env.name}/{cfg.policy.method} seed {cfg.seed} "
          f"with {cfg.algo.name}, "
          f"epochs={cfg.epochs}, threads={cfg.threads}, in {run_dir}{tb}", flush=True)
    try:
        from msvf_rl.training.checkpoint import load_resume_state  # heavy imports after the checks

        if cfg.algo.name == "sac":
            from msvf_rl.training.sac import train
        else:
            from msvf_rl.training.ppo import train
        if "RL_LOGGING_LEVEL" not in os.environ:
            # torchrl's own INFO lines ("Initialized LazyTensorStorage ..."), in colour codes, went
            # between the run's log lines; its level variable still shows them
            logging.getLogger("torchrl").setLevel(logging.WARNING)

        if cfg.resume:
            resume_state = load_resume_state(run_dir)
            if resume_state["epoch"] >= cfg.epochs:
                done = resume_state["epoch"]
                print(f"{PROG}: {run_dir} already finished its epochs={done}; nothing to train (resume={run_dir} "
                      f"epochs=<more than {done}> trains on)", file=sys.stderr)
                return None
        row = train(cfg, run_dir, resume_state=resume_state)
    except KeyboardInterrupt:
        _interrupted(run_dir)
    except (ConfigError, CheckpointError) as exc:
        fail(PROG, str(exc))
    except DiskFullError as exc:
        fail(PROG, f"{exc.strerror}; free some space, then continue with python -m {PROG} resume={run_dir}", code=1)
    except TrainingDiverged as exc:
        fail(PROG, str(exc), code=1)
    print(f"{PROG}: run directory {run_dir}")
    return row.get("eval_success") if row else None


if __name__ == "__main__":
    default_sigpipe()
    sys.argv += precheck(sys.argv[1:])
    main()
