"""Priors from demonstrations: fit the MSVF nominal (or behaviour-clone the MLP) by regression,
and start PPO from the result.

The MSVF is fitted to what the env executes: ``limit(nominal(x_hat))`` against
``limit(command)``, both through :class:`~msvf_rl.modules.CommandLimit` with the task's
velocity limits, each dimension scaled by its limit, each pair's error relative to its
target's size by default (``loss="relative"``: the slow commands that line the object up in
front of the opening decide an insertion, and a plain squared error leaves them to the far
field). Beyond the limit only the direction of the field matters, which is all a clipped
command carries. The fitted field is stable by construction (the MSVF's diffeomorphism and
latent field), so no stability penalty is needed;
the policy that uses it runs with ``policy.nominal_limit=true``, the setting it was fitted in.
"""

from __future__ import annotations

import copy
import math
import time
from pathlib import Path

import torch
from torch import nn

from msvf_rl.modules import CommandLimit, MSVFNominal, find_msvf, reset_noise_reference
from msvf_rl.registry import FIT_LOSSES
from msvf_rl.training.config import ConfigError, shipped_msvf
from msvf_rl.training.run_files import CheckpointError, atomic_torch_save, load_checkpoint

__all__ = ["NOMINAL_FORMAT", "behaviour_clone", "fit_msvf", "init_from_prior", "load_nominal", "noise_row_text",
           "prior_config", "regress", "starting_noise_scan"]

NOMINAL_FORMAT = "msvf_rl.nominal/1"


# loss=relative: a sample's error over its target's (scaled) squared norm plus this squared floor,
# so the slow, precise commands near the fixture weigh as much as the fast approach.
RELATIVE_FLOOR = 0.02


def _scaled_error(pred: torch.Tensor, target: torch.Tensor, limit: CommandLimit) -> torch.Tensor:
    scale = torch.ones(pred.shape[-1], dtype=pred.dtype)
    scale[: limit.n_lin] = limit.limits[0]
    scale[limit.n_lin :] = limit.limits[1]
    return ((pred - target) / scale).square().sum(-1)


def _target_weights(target: torch.Tensor, limit: CommandLimit, loss: str) -> torch.Tensor:
    """Per-sample weights of the fit's squared error: 1 (``scaled``) or the inverse squared
    scaled norm of the target plus ``RELATIVE_FLOOR**2`` (``relative``), normalised to mean 1."""
    if loss not in FIT_LOSSES:
        raise ValueError(f"loss={loss!r} is not valid; choose one of {list(FIT_LOSSES)}")
    if loss == "scaled":
        return torch.ones(target.shape[0], dtype=target.dtype)
    w = 1.0 / (_scaled_error(target, torch.zeros_like(target), limit) + RELATIVE_FLOOR ** 2)
    return w / w.mean()


def regress(params, loss_of, n: int, *, iterations: int, lr: float, batch_size: int = 1024, seed: int = 0,
            clip_grad: float | None = None, cosine_lr: bool = False, desc: str | None = None) -> None:
    """Adam on ``loss_of(idx)`` over random minibatches of ``n`` samples, in place: the one
    regression loop behind fitting the MSVF and behaviour cloning. ``desc`` shows a progress bar.
    A non-finite loss raises ``FloatingPointError`` (the parameters are then unusable)."""
    params = list(params)
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(params, lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, iterations) if cosine_lr else None
    bar = None
    if desc is not None:
        from msvf_rl.training.logs import progress_bar

        bar = progress_bar(iterations, desc, "it")
    for it in range(iterations):
        loss = loss_of(torch.randint(0, n, (min(batch_size, n),), generator=gen))
        if not torch.isfinite(loss):
            if bar is not None:
                bar.close()
            raise FloatingPointError(f"the regression diverged: non-finite loss at iteration {it} of {iterations} "
                                     f"(lr={lr:g}); try a lower lr")
        opt.zero_grad()
        loss.backward()
        if clip_grad is not None:
            nn.utils.clip_grad_norm_(params, clip_grad)
        opt.step()
        if sched is not None:
            sched.step()
        if bar is not None:
            bar.update(1)
            if it % 50 == 0 or it == iterations - 1:  # the last loss too (a short fit showed its first)
                bar.set_postfix(loss=f"{float(loss.detach()):.4f}")  # (float() of a grad tensor warns)
    if bar is not None:
        bar.close()


def fit_msvf(msvf: MSVFNominal, x_hat: torch.Tensor, command: torch.Tensor, limits, *, iterations: int = 2000,
             lr: float = 3e-3, batch_size: int = 1024, seed: int = 0, progress: bool = True,
             loss: str = "relative") -> dict:
    """Fit ``msvf`` in place to demonstrated (x_hat, command) pairs; returns the fit summary
    (initial and final mean scaled squared error, unweighted whatever ``loss``, cosine of the
    limited commands, seconds). ``loss="relative"`` weights each pair by its target's inverse
    squared size (see ``_target_weights``)."""
    limit = CommandLimit(msvf.manifold, limits)
    target = limit(command)
    weights = _target_weights(target, limit, loss)

    def error(idx):
        return _scaled_error(limit(msvf(x_hat[idx])), target[idx], limit)

    everything = torch.arange(x_hat.shape[0])
    with torch.no_grad():
        initial = float(error(everything).mean())
    t0 = time.perf_counter()
    regress(msvf.parameters(), lambda idx: (weights[idx] * error(idx)).mean(), x_hat.shape[0],
            iterations=iterations, lr=lr, batch_size=batch_size, seed=seed, clip_grad=1.0, cosine_lr=True,
            desc="fit MSVF" if progress else None)
    with torch.no_grad():
        pred = limit(msvf(x_hat))
        final = float(_scaled_error(pred, target, limit).mean())
        cos = nn.functional.cosine_similarity(pred, target, dim=-1)
    return dict(loss=loss, initial_error=initial, final_error=final, median_cosine=float(cos.median()),
                fit_seconds=time.perf_counter() - t0, iterations=iterations, transitions=int(x_hat.shape[0]))


def save_nominal(path: Path, msvf: MSVFNominal, *, task: str, msvf_kwargs: dict, limits, fit: dict,
                 demos: str) -> None:
    atomic_torch_save({"format": NOMINAL_FORMAT, "task": task, "manifold": msvf.manifold,
                       "msvf_kwargs": dict(msvf_kwargs), "command_limits": list(limits), "nominal_limit": True,
                       "state_dict": msvf.state_dict(), "fit": fit, "demos": demos}, Path(path))


def load_nominal(path: Path) -> dict:
    """The nominal checkpoint at ``path``, validated. A run reads it several times (the config
    check before the run dir exists, then the actor's initialisation): it is read from disk once
    per file version."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError:
        st = None  # load_checkpoint raises the clear error
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size) if st is not None else None
    if key is None or key not in _NOMINAL_CACHE:
        state = load_checkpoint(path, required=("format", "manifold", "msvf_kwargs", "state_dict"))
        if state["format"] != NOMINAL_FORMAT:
            raise CheckpointError(f"{str(path)!r} has format {state['format']!r}, not a nominal checkpoint "
                                  f"({NOMINAL_FORMAT!r}; write one with python -m msvf_rl.pretrain)")
        _NOMINAL_CACHE.clear()  # one entry: a run uses one prior
        _NOMINAL_CACHE[key] = state
    return copy.deepcopy(_NOMINAL_CACHE[key])


_NOMINAL_CACHE: dict = {}


def prior_config(cfg) -> None:
    """Make ``cfg.policy`` agree with its ``nominal_init`` checkpoint before anything is built:
    the MSVF options come from the checkpoint (so the run's resolved config rebuilds the same
    network), conflicting explicit options and a missing ``nominal_limit`` are errors."""
    pol = cfg.policy
    if pol.get("nominal_init"):
        if pol.method not in ("msvf", "msvf_residual"):
            raise ConfigError(f"policy.nominal_init is an MSVF checkpoint; policy={pol.method!r} has no MSVF: "
                              "use msvf or msvf_residual (policy.bc_init=<demos> initialises the mlp)")
        try:
            state = load_nominal(Path(pol.nominal_init))
        except CheckpointError as exc:
            raise CheckpointError(f"policy.nominal_init={pol.nominal_init}: {exc}") from None
        if state.get("task") not in (None, cfg.env.name):
            raise ConfigError(f"nominal checkpoint {pol.nominal_init!r} was fitted on task {state['task']!r}, "
                              f"not env={cfg.env.name!r}")
        # Options the policy group sets by default (conf/policy/<method>.yaml) are not the user's:
        # the checkpoint's replace them; an option given on top that differs is an error.
        defaults = shipped_msvf(cfg.algo.name, pol.method)
        given = {k: v for k, v in dict(pol.msvf).items() if k not in defaults or defaults[k] != v}
        conflict = {k: (v, state["msvf_kwargs"][k]) for k, v in given.items()
                    if k in state["msvf_kwargs"] and state["msvf_kwargs"][k] != v}
        extra = sorted(set(given) - set(state["msvf_kwargs"]))
        if conflict or extra:
            raise ConfigError(f"policy.msvf options {conflict or extra} differ from those the nominal checkpoint "
                              f"{pol.nominal_init!r} was fitted with ({state['msvf_kwargs']}); leave policy.msvf unset")
        pol.msvf = state["msvf_kwargs"]
        if not pol.nominal_limit:
            raise ConfigError("the nominal checkpoint was fitted with the nominal scaled into the velocity limits: "
                              "add policy.nominal_limit=true")
    if pol.get("freeze_nominal") and not pol.get("nominal_init"):
        raise ConfigError("policy.freeze_nominal=true needs policy.nominal_init=<nominal checkpoint>")
    if pol.get("bc_init") and pol.method != "mlp":
        raise ConfigError(f"policy.bc_init=<demos> behaviour-clones the mlp policy; policy={pol.method!r}: "
                          "fit an MSVF with python -m msvf_rl.pretrain and give policy.nominal_init")


def init_from_prior(cfg, actor, info: dict) -> dict:
    """Initialise a fresh actor from ``policy.nominal_init`` / ``policy.bc_init``; returns what
    was done (written to the run's metrics as a one-off record by the caller)."""
    pol = cfg.policy
    if pol.get("nominal_init"):
        state = load_nominal(Path(pol.nominal_init))
        if state["manifold"] != info["manifold"]:
            raise ConfigError(f"nominal checkpoint {pol.nominal_init!r} is on manifold {state['manifold']!r}; "
                              f"this run's env={cfg.env.name} (learn_rotation={cfg.learn_rotation}) is "
                              f"{info['manifold']!r}")
        msvf = find_msvf(actor)
        msvf.load_state_dict(state["state_dict"])
        reset_noise_reference(actor)  # policy.noise=nominal_relative: the std follows the fitted prior
        if pol.get("freeze_nominal"):
            msvf.requires_grad_(False)
        return {"nominal_init": str(pol.nominal_init), "frozen": bool(pol.get("freeze_nominal"))}
    if pol.get("bc_init"):
        from msvf_rl.demos import load_demo_option

        td, meta = load_demo_option("policy.bc_init", Path(pol.bc_init), cfg.env.name, info["manifold"])
        return behaviour_clone(actor, td, info, seed=cfg.seed)
    return {}


def behaviour_clone(actor, demos, info: dict, *, iterations: int = 2000, lr: float = 1e-3, seed: int = 0) -> dict:
    """Regress the actor's deterministic mean on the demonstrated commands (both clipped to the
    limits, each dim scaled by its limit), in place. For the mlp policy (its mean is the network output)."""
    from msvf_rl.export import policy_mean

    limit = CommandLimit(info["manifold"], info["command_limits"])
    target = limit(demos["command"])
    C = target.shape[-1]
    mean = policy_mean(actor)
    missing = [k for k in mean.input_names if k not in demos.keys()]
    if missing:
        raise ConfigError(f"policy.bc_init: the demonstrations have no {missing} (they hold {sorted(demos.keys())}); "
                          "the actor reads " + str(list(mean.input_names)))
    inputs = [demos[k] for k in mean.input_names]

    def error(idx):
        return _scaled_error(limit(mean(*(x[idx] for x in inputs))[0][..., :C]), target[idx], limit)

    params = [p for p in actor.parameters() if p.requires_grad]
    try:
        regress(params, lambda idx: error(idx).mean(), target.shape[0], iterations=iterations, lr=lr, seed=seed)
    except FloatingPointError as exc:
        raise ConfigError(f"behaviour cloning: {exc}") from exc
    with torch.no_grad():
        final = float(error(torch.arange(target.shape[0])).mean())
    if not math.isfinite(final):
        raise ConfigError("behaviour cloning diverged (non-finite error); check the demonstrations")
    return {"bc_init": "demos", "bc_error": final}


def starting_noise_scan(overrides, log_stds, *, episodes: int = 200, num_envs: int = 50, keep: float | None = None,
                        stop_at_kept: bool = False, eval_seed: int = 12345, report=None) -> tuple[list, float | None]:
    """How much starting exploration noise a policy that already inserts tolerates.

    Builds the epoch-0 actor exactly as ``python -m msvf_rl.train <overrides>`` would (the
    fitted nominal or the behaviour-cloned MLP, a zero residual) and runs ``episodes`` from the
    training start region (eval seed ``eval_seed``) with its mean action, then sampled at each
    starting ``policy.log_std_init`` of ``log_stds``. Returns the rows ``(log_std or None for
    the mean action, EpisodeStats)`` and the largest log-std whose sampled success is at least
    ``keep`` times the mean action's (None if none is, or ``keep`` is None). ``stop_at_kept``:
    the log-stds are tried largest first and the scan stops at the first one kept (success falls
    as the noise grows, so the rest could only be smaller; a Franka task's scan is minutes per
    row). ``report(row)``, if given, sees each row as it is measured."""
    from msvf_rl.api import compose_config
    from msvf_rl.build import build_env, build_models, env_info
    from msvf_rl.training.evaluation import run_episodes

    log_stds = [float(s) for s in log_stds]
    bad = [s for s in log_stds if not math.isfinite(s)]
    if bad:
        raise ValueError(f"log-stds {bad}: each must be a finite number")
    if stop_at_kept:
        if keep is None:
            raise ValueError("stop_at_kept needs keep=<fraction of the mean action's success>")
        log_stds.sort(reverse=True)
    rows = []
    for ls in [None, *log_stds]:  # None: the mean action
        cfg = compose_config([*overrides, f"policy.log_std_init={ls if ls is not None else -0.5}"])
        prior_config(cfg)
        env = build_env(cfg, num_envs=num_envs, seed=eval_seed)
        try:
            info = env_info(env)
            torch.manual_seed(cfg.seed)
            actor, _, _ = build_models(cfg, info)
            init_from_prior(cfg, actor, info)
            stats = run_episodes(env, actor, episodes, ls is None, info["max_steps"])
        finally:
            env.close()
        rows.append((ls, stats))
        if report is not None:
            report((ls, stats))
        if stop_at_kept and ls is not None and stats.success_rate >= keep * rows[0][1].success_rate:
            break
    kept = [] if keep is None else [ls for ls, st in rows[1:] if st.success_rate >= keep * rows[0][1].success_rate]
    return rows, (max(kept) if kept else None)


def noise_row_text(row) -> str:
    """One row of ``starting_noise_scan`` as a line: ``mean action: success 1.000, steps 65.3``
    or ``log-std -3.5 (sigma 0.030): ...``."""
    ls, stats = row
    label = "mean action" if ls is None else f"log-std {ls:g} (sigma {math.exp(ls):.3f})"
    return f"{label}: success {stats.success_rate:.3f}, steps {stats.mean_steps:.1f}"
