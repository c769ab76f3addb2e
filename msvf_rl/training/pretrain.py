"""Priors from demonstrations: fit the MSVF nominal (or behaviour-clone the MLP) by regression,
and start PPO from the result.

The MSVF is fitted to what the env executes: ``limit(nominal(x_hat))`` against
``limit(command)``, both through :class:`~msvf_rl.modules.CommandLimit` with the task's
velocity limits, each dimension scaled by its limit. Beyond the limit only the direction of
the field matters, which is all a clipped command carries. The fitted field is stable by
construction (the MSVF's diffeomorphism and latent field), so no stability penalty is needed;
the policy that uses it runs with ``policy.nominal_limit=true``, the setting it was fitted in.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import torch
from torch import nn

from msvf_rl.modules import CommandLimit, MSVFNominal, find_msvf
from msvf_rl.training.config import ConfigError
from msvf_rl.training.run_files import CheckpointError, atomic_torch_save, load_checkpoint

__all__ = ["NOMINAL_FORMAT", "behaviour_clone", "fit_msvf", "init_from_prior", "load_nominal", "prior_config"]

NOMINAL_FORMAT = "msvf_rl.nominal/1"


def _scaled_error(pred: torch.Tensor, target: torch.Tensor, limit: CommandLimit) -> torch.Tensor:
    scale = torch.ones(pred.shape[-1], dtype=pred.dtype)
    scale[: limit.n_lin] = limit.limits[0]
    scale[limit.n_lin :] = limit.limits[1]
    return ((pred - target) / scale).square().sum(-1)


def fit_msvf(msvf: MSVFNominal, x_hat: torch.Tensor, command: torch.Tensor, limits, *, iterations: int = 2000,
             lr: float = 3e-3, batch_size: int = 1024, seed: int = 0, progress: bool = True) -> dict:
    """Fit ``msvf`` in place to demonstrated (x_hat, command) pairs; returns the fit summary
    (initial and final mean scaled squared error, cosine of the limited commands, seconds)."""
    limit = CommandLimit(msvf.manifold, limits)
    target = limit(command)
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(msvf.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, iterations)

    def error(x, t):
        return _scaled_error(limit(msvf(x)), t, limit)

    with torch.no_grad():
        initial = float(error(x_hat, target).mean())
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=iterations, desc="fit MSVF", unit="it")
    t0 = time.perf_counter()
    for it in range(iterations):
        idx = torch.randint(0, x_hat.shape[0], (min(batch_size, x_hat.shape[0]),), generator=gen)
        loss = error(x_hat[idx], target[idx]).mean()
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(msvf.parameters(), 1.0)
        opt.step()
        sched.step()
        if bar is not None:
            bar.update(1)
            if it % 50 == 0:
                bar.set_postfix(loss=f"{float(loss):.4f}")
    if bar is not None:
        bar.close()
    with torch.no_grad():
        pred = limit(msvf(x_hat))
        final = float(_scaled_error(pred, target, limit).mean())
        cos = nn.functional.cosine_similarity(pred, target, dim=-1)
    return dict(initial_error=initial, final_error=final, median_cosine=float(cos.median()),
                fit_seconds=time.perf_counter() - t0, iterations=iterations, transitions=int(x_hat.shape[0]))


def save_nominal(path: Path, msvf: MSVFNominal, *, task: str, msvf_kwargs: dict, limits, fit: dict,
                 demos: str) -> None:
    atomic_torch_save({"format": NOMINAL_FORMAT, "task": task, "manifold": msvf.manifold,
                       "msvf_kwargs": dict(msvf_kwargs), "command_limits": list(limits), "nominal_limit": True,
                       "state_dict": msvf.state_dict(), "fit": fit, "demos": demos}, Path(path))


def load_nominal(path: Path) -> dict:
    state = load_checkpoint(Path(path), required=("format", "manifold", "msvf_kwargs", "state_dict"))
    if state["format"] != NOMINAL_FORMAT:
        raise CheckpointError(f"{str(path)!r} has format {state['format']!r}, not a nominal checkpoint "
                              f"({NOMINAL_FORMAT!r}; write one with python -m msvf_rl.pretrain)")
    return state


def prior_config(cfg) -> None:
    """Make ``cfg.policy`` agree with its ``nominal_init`` checkpoint before anything is built:
    the MSVF options come from the checkpoint (so the run's resolved config rebuilds the same
    network), conflicting explicit options and a missing ``nominal_limit`` are errors."""
    pol = cfg.policy
    if pol.get("nominal_init"):
        if pol.method not in ("msvf", "msvf_residual"):
            raise ConfigError(f"policy.nominal_init is an MSVF checkpoint; policy={pol.method!r} has no MSVF: "
                              "use msvf or msvf_residual (policy.bc_init=<demos> initialises the mlp)")
        state = load_nominal(Path(pol.nominal_init))
        if state.get("task") not in (None, cfg.env.name):
            raise ConfigError(f"nominal checkpoint {pol.nominal_init!r} was fitted on task {state['task']!r}, "
                              f"not env={cfg.env.name!r}")
        given = dict(pol.msvf)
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
        if pol.get("freeze_nominal"):
            msvf.requires_grad_(False)
        return {"nominal_init": str(pol.nominal_init), "frozen": bool(pol.get("freeze_nominal"))}
    if pol.get("bc_init"):
        from msvf_rl.demos import load_demos

        td, meta = load_demos(Path(pol.bc_init), task=cfg.env.name, manifold=info["manifold"])
        return behaviour_clone(actor, td, info, seed=cfg.seed)
    return {}


def behaviour_clone(actor, demos, info: dict, *, iterations: int = 2000, lr: float = 1e-3, seed: int = 0) -> dict:
    """Regress the actor's mean on the demonstrated commands (clipped to the limits, each dim
    scaled by its limit), in place. For the mlp policy (its mean is the network output)."""
    from tensordict import TensorDict

    limit = CommandLimit(info["manifold"], info["command_limits"])
    target = limit(demos["command"])
    C = target.shape[-1]
    obs = TensorDict({k: demos[k] for k in ("pose", "x_hat") if k in demos.keys()}, demos.batch_size)
    if "force_normalised" in actor.in_keys and "force_normalised" not in obs.keys():
        raise ConfigError("policy.bc_init with force_obs=true needs demonstrations with force observations")
    gen = torch.Generator().manual_seed(seed)
    params = [p for p in actor.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=lr)
    mean = actor.module[0]
    for _ in range(iterations):
        idx = torch.randint(0, obs.shape[0], (min(1024, obs.shape[0]),), generator=gen)
        loc = mean(obs[idx].clone())["loc"][..., :C]
        loss = _scaled_error(limit(loc), target[idx], limit).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        final = float(_scaled_error(limit(mean(obs.clone())["loc"][..., :C]), target, limit).mean())
    if not math.isfinite(final):
        raise ConfigError("behaviour cloning diverged (non-finite error); check the demonstrations")
    return {"bc_init": "demos", "bc_error": final}
