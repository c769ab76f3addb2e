"""Export a trained run's deterministic policy as a self-contained artifact for a robot.

``python -m msvf_rl.export run=<run_dir> [epoch=N|last] [format=pt2|onnx|both] [out=<dir>]
[check=true]`` writes, for the snapshot ``policy/epoch_<N>.pt`` (default: the last one),

- ``<out>/policy_epoch_<N>.pt2``: a ``torch.export`` program (``torch.export.load(f).module()``);
- ``<out>/policy_epoch_<N>.onnx``: the same graph in ONNX (onnxruntime, or any ONNX runtime);
- ``<out>/policy_epoch_<N>.json``: the sidecar: input names/shapes/order, the action layout,
  the limits the env applies, the check results and the run's training config.

``out`` defaults to ``<run_dir>/export``. Neither artifact needs msvf_rl or Hydra to run: the
graph holds plain tensor ops with the weights baked in (the MSVF's spectral norms evaluated
once, :meth:`MSVFNominal.bake_weights`) and the pullback solved by the unrolled
Gauss-Jordan elimination (:func:`msvf_rl.modules.nominal.solve_unrolled`) with the guard's
damped least-squares fallback picked by ``torch.where``.

What the graph computes is the policy's mean action (what ``evaluate deterministic=true`` and
:func:`deterministic_policy` give): ``nominal(x_hat)`` (limited by ``policy.nominal_limit``
when the run used it) ``+ lam * residual command``, and ``tanh`` of the residual's gain
outputs, in the env's action layout ``[command (C), gains (G)]``. The env still clips: command
norms to the task's limits, gains to [-1, 1] (the sidecar says so); the graph does not, so
that its output is exactly what the trained actor outputs.

Inputs, in this order (batch dimension dynamic, float32): ``x_hat`` (unless the method is
"mlp"), then ``pose``, then ``force_normalised`` (runs with ``force_obs=true``); "msvf" (no
residual) takes ``x_hat`` only. The exported graph does not check its inputs for NaN: the
caller (the robot's control loop) must.

``check=true`` (default) compares each artifact with the eager actor on 10,000 random and
1,000 recorded observations (deterministic rollouts of the eager policy in the run's env) and
fails if any action differs by more than 1e-5.
"""

from __future__ import annotations

import contextlib
import copy
import importlib
import json
import logging
import math
import sys
import warnings
from pathlib import Path

import torch
from torch import nn

from msvf_rl.geometry import POSITION_DIM, TANGENT_DIM
from msvf_rl.modules.nominal import MSVFNominal
from msvf_rl.modules.policy import ResidualPolicyMean
from msvf_rl.training.cli import default_sigpipe, print_help_if_asked

PROG = "msvf_rl.export"
FORMATS = ("pt2", "onnx")
SIDECAR_VERSION = 1
TOLERANCE = 1e-5
_OPTIONS = {"run": None, "epoch": None, "format": "both", "out": None, "check": "true",
            "random": "10000", "recorded": "1000"}

_COMMAND_NAMES = {"R2": ["vx", "vy"], "R3": ["vx", "vy", "vz"], "R2xSO2": ["vx", "vy", "wz"],
                  "R3xSO3": ["vx", "vy", "vz", "wx", "wy", "wz"]}
_TASK_DIMS = {3: ["x", "y", "rz"], 6: ["x", "y", "z", "rx", "ry", "rz"]}
_INPUT_DOC = {
    "x_hat": "goal-frame tangent vector of the object pose: position - goal position, then the "
             "rotation (SO(2): wrapped angle; SO(3): rotation vector of R_goal^T R)",
    "pose": "object pose, world frame: 2D (x, y, theta); 3D (x, y, z, qw, qx, qy, qz)",
    "force_normalised": "net contact wrench on the object divided by the task's max_force, clipped to [0, 1]",
}


class DeterministicPolicy(nn.Module):
    """``forward(*inputs) -> action``: the mean action of a :func:`make_actor` actor, from
    plain tensors in the order of ``input_keys`` (no TensorDict)."""

    def __init__(self, mean: ResidualPolicyMean, input_keys: list[str]) -> None:
        super().__init__()
        self.mean = mean
        self.input_keys = list(input_keys)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.mean(*inputs)[0]


def policy_mean(actor: nn.Module) -> ResidualPolicyMean:
    """The :class:`ResidualPolicyMean` inside a :func:`make_actor` actor."""
    means = [m for m in actor.modules() if isinstance(m, ResidualPolicyMean)]
    if len(means) != 1:
        raise ValueError(f"actor has {len(means)} ResidualPolicyMean modules; expected one (a make_actor actor)")
    return means[0]


def input_keys(actor: nn.Module) -> list[str]:
    """The observation keys the actor's mean reads, in order."""
    mean = policy_mean(actor)
    return list(mean.input_names)


def deterministic_policy(actor: nn.Module, *, for_export: bool = False) -> DeterministicPolicy:
    """A copy of the actor's mean as a plain module (inference: no gradients needed).

    ``for_export=True``: the copy skips the NaN/inf checks, has the MSVF's spectral norms baked
    and uses the unrolled solve, so torch.export and ONNX take it; its actions equal the eager
    actor's to float rounding (~1e-6).
    """
    mean = copy.deepcopy(policy_mean(actor)).eval()
    for p in mean.parameters():
        p.requires_grad_(False)
    if for_export:
        mean.validate = False
        for m in mean.modules():
            if isinstance(m, MSVFNominal):
                m.bake_weights()
                m.pullback_solver = "unrolled"
    return DeterministicPolicy(mean, input_keys(actor)).eval()


# ----------------------------------------------------------------------------- observations
def random_observations(info: dict, keys: list[str], n: int, seed: int = 0) -> list[torch.Tensor]:
    """``n`` random observations (float32) for ``keys``, spread over and beyond the task
    workspace: positions N(0, 0.2^2) m, rotations of any angle below pi, random unit
    quaternions, forces uniform in [0, 1]."""
    g = torch.Generator().manual_seed(seed)
    manifold = info["manifold"]
    out = []
    for key in keys:
        if key == "x_hat":
            dim = TANGENT_DIM[manifold]
            x = 0.2 * torch.randn(n, dim, generator=g)
            if manifold == "R2xSO2":
                x[:, 2] = (torch.rand(n, generator=g) * 2 - 1) * math.pi * 0.999
            elif manifold == "R3xSO3":
                axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
                x[:, 3:] = axis * torch.rand(n, 1, generator=g) * math.pi * 0.999
            out.append(x)
        elif key == "pose":
            p = 0.2 * torch.randn(n, info["pose_dim"], generator=g)
            if info["pose_dim"] == 7:
                p[:, 3:] = torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1)
            else:
                p[:, 2] = (torch.rand(n, generator=g) * 2 - 1) * math.pi
            out.append(p)
        elif key == "force_normalised":
            out.append(torch.rand(n, info["force_dim"], generator=g))
        else:
            raise ValueError(f"no random observations for key {key!r}; known: x_hat, pose, force_normalised")
    return out


@torch.no_grad()
def recorded_observations(cfg, actor: nn.Module, keys: list[str], n: int, seed: int = 0) -> list[torch.Tensor]:
    """``n`` observations from deterministic rollouts of ``actor`` in the run's env (10 envs,
    episodes restart where they end)."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from msvf_rl.build import build_env

    num_envs = min(10, n)
    env = build_env(cfg, num_envs=num_envs, seed=seed)
    try:
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            td = env.rollout(-(-n // num_envs), actor, break_when_any_done=False)
    finally:
        env.close()
    return [td.get(k).reshape(-1, td.get(k).shape[-1])[:n].contiguous() for k in keys]


@torch.no_grad()
def eager_actions(actor: nn.Module, keys: list[str], obs: list[torch.Tensor]) -> torch.Tensor:
    """The actor's deterministic ``action`` (its TensorDict path, as evaluation runs it)."""
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    td = TensorDict(dict(zip(keys, obs)), batch_size=[obs[0].shape[0]])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return actor(td).get("action")


# ----------------------------------------------------------------------------- export
def _dynamic_shapes(keys):
    batch = torch.export.Dim("batch", min=1, max=1 << 20)
    # forward(*inputs): the var-positional parameter takes one tuple of per-input specs
    return (tuple({0: batch} for _ in keys),)


def export_pt2(policy: DeterministicPolicy, example: list[torch.Tensor], path: Path):
    ep = torch.export.export(policy, tuple(example), dynamic_shapes=_dynamic_shapes(policy.input_keys))
    torch.export.save(ep, str(path))
    return ep


def require_onnx(check: bool) -> None:
    """The ``export`` extra's packages the ONNX export needs: onnx and onnxscript (torch.onnx's
    exporter), and onnxruntime for the check. Missing ones fail before anything is written
    (onnxruntime was a traceback after the .pt2 and .onnx files had been written)."""
    missing = []
    for name in ("onnx", "onnxscript", *(("onnxruntime",) if check else ())):
        try:
            importlib.import_module(name)
        except ImportError:
            missing.append(name)
    if missing:
        unchecked = ", or check=false" if missing == ["onnxruntime"] else ""
        raise RuntimeError(f"format=onnx needs {', '.join(missing)}: pip install 'msvf_rl[export]' "
                           f"(or format=pt2{unchecked}); nothing was written")


def export_onnx(policy: DeterministicPolicy, example: list[torch.Tensor], path: Path) -> None:
    require_onnx(check=False)
    with _quiet_onnx_exporter():
        torch.onnx.export(policy, tuple(example), str(path), dynamo=True, input_names=list(policy.input_keys),
                          output_names=["action"], dynamic_shapes=_dynamic_shapes(policy.input_keys),
                          optimize=True, verbose=False,
                          external_data=False)  # one file to deploy: the weights are kilobytes, not the 2 GB limit


@contextlib.contextmanager
def _quiet_onnx_exporter():
    """Silence three messages of torch's ONNX exporter that say nothing about the user's policy:
    "torchvision is not installed. Skipping torchvision::nms" (x4, its op registry), a
    FutureWarning about its own pytree ``LeafSpec`` use, and "The axis name: batch will not be
    used" (every input shares the one ``batch`` Dim, which is the intent). Anything else it
    says still reaches the user."""
    registry_log = logging.getLogger("torch.onnx._internal.exporter._registration")
    level = registry_log.level
    registry_log.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r"`isinstance\(treespec, LeafSpec\)` is deprecated",
                                    category=FutureWarning)
            warnings.filterwarnings("ignore", message=r"# The axis name: batch will not be used", category=UserWarning)
            yield
    finally:
        registry_log.setLevel(level)


def run_pt2(path: Path):
    """A callable ``f(*inputs) -> action`` from a saved .pt2 (torch only)."""
    return torch.export.load(str(path)).module()


def run_onnx(path: Path, threads: int = 1):
    """A callable ``f(*inputs) -> action`` from a saved .onnx (onnxruntime)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = so.inter_op_num_threads = threads
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]

    def f(*inputs):
        feeds = {k: v.detach().cpu().numpy() for k, v in zip(names, inputs)}
        return torch.from_numpy(sess.run(None, feeds)[0])

    return f


def _action_layout(info: dict) -> list[dict]:
    names = _COMMAND_NAMES[info["manifold"]]
    layout = [{"index": i, "name": n, "kind": "command",
               "unit": "rad/s" if n.startswith("w") else "m/s"} for i, n in enumerate(names)]
    gain_names = _TASK_DIMS.get(info["gain_dim"], [str(i) for i in range(info["gain_dim"])])
    layout += [{"index": len(names) + i, "name": f"stiffness_{n}", "kind": "gain", "range": [-1.0, 1.0]}
               for i, n in enumerate(gain_names)]
    return layout


def sidecar(cfg, info: dict, keys: list[str], epoch: int, run_dir: Path, files: dict, checks: dict) -> dict:
    from omegaconf import OmegaConf

    import msvf_rl

    lin, ang = info["command_limits"]
    n_lin = POSITION_DIM[info["manifold"]]
    dims = {"x_hat": TANGENT_DIM[info["manifold"]],
            "pose": info["pose_dim"], "force_normalised": info["force_dim"]}
    return {
        "format": f"msvf_rl.export/{SIDECAR_VERSION}",
        "run": str(run_dir),
        "epoch": epoch,
        "msvf_rl_version": msvf_rl.__version__,
        "torch_version": torch.__version__,
        "files": files,
        "inputs": [{"name": k, "shape": ["batch", dims[k]], "dtype": "float32", "meaning": _INPUT_DOC[k]}
                   for k in keys],
        "output": {"name": "action", "shape": ["batch", info["command_dim"] + info["gain_dim"]],
                   "dtype": "float32", "meaning": "mean action, before the env's clipping"},
        "manifold": info["manifold"],
        "action_layout": _action_layout(info),
        "limits": {
            "command": {"kind": "norm", "linear_max_norm": lin, "angular_max_norm": ang,
                        "linear_indices": list(range(n_lin)),
                        "angular_indices": list(range(n_lin, info["command_dim"])),
                        "applied_by": "the env (clip_by_norm of each part: v * min(1, limit / |v|))"},
            "gains": {"kind": "box", "low": -1.0, "high": 1.0,
                      "applied_by": "the env (clip), then mapped linearly to [0.5 Kp, 2 Kp]"},
            "nominal_limit": bool(cfg.policy.get("nominal_limit")),
        },
        "checks": checks,
        "usage": {
            "pt2": "ep = torch.export.load(path); action = ep.module()(*inputs)",
            "onnx": "sess = onnxruntime.InferenceSession(path); action = sess.run(None, {name: array, ...})[0]",
        },
        "config": OmegaConf.to_container(cfg, resolve=True),
    }


def _compare(fn, obs, reference) -> float:
    with torch.no_grad():
        got = fn(*obs)
    if got.shape != reference.shape:
        raise AssertionError(f"exported output has shape {tuple(got.shape)}, eager {tuple(reference.shape)}")
    return float((got - reference).abs().max())


def load_run(run_dir: Path, epoch: int | str | None = None):
    """``(cfg, info, actor, epoch)`` of a run's snapshot (see :func:`msvf_rl.load_policy`)."""
    from msvf_rl.api import load_policy

    loaded = load_policy(run_dir, epoch)
    return loaded.cfg, loaded.info, loaded.actor, loaded.epoch


def export_policy(run_dir, epoch: int | str | None = None, formats=FORMATS, out_dir=None, check: bool = True,
                  n_random: int = 10_000, n_recorded: int = 1_000) -> dict:
    """Write the artifacts and the sidecar (module docstring); returns the sidecar dict."""
    formats = (formats,) if isinstance(formats, str) else tuple(formats)  # "pt2" is one format, not 3 letters
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise ValueError(f"format {bad[0] if bad else formats!r} is not valid; valid: {list(FORMATS)} (or both)")
    if "onnx" in formats:
        require_onnx(check)
    run_dir = Path(run_dir)
    cfg, info, actor, epoch = load_run(run_dir, epoch)
    keys = input_keys(actor)
    policy = deterministic_policy(actor, for_export=True)
    out_dir = Path(out_dir) if out_dir is not None else run_dir / "export"
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = f"policy_epoch_{epoch}"
    example = random_observations(info, keys, 4, seed=1)
    files, runners = {}, {}
    if "pt2" in formats:
        path = out_dir / f"{stem}.pt2"
        export_pt2(policy, example, path)
        files["pt2"] = path.name
        runners["pt2"] = lambda p=path: run_pt2(p)
    if "onnx" in formats:
        path = out_dir / f"{stem}.onnx"
        export_onnx(policy, example, path)
        files["onnx"] = path.name
        runners["onnx"] = lambda p=path: run_onnx(p)
    checks = {}
    if check:
        sets = {"random": random_observations(info, keys, n_random, seed=0)}
        if n_recorded > 0:
            sets["recorded"] = recorded_observations(cfg, actor, keys, n_recorded, seed=cfg.seed + 7)
        for fmt, make in runners.items():
            fn = make()
            for name, obs in sets.items():
                err = _compare(fn, obs, eager_actions(actor, keys, obs))
                checks[f"{fmt}_{name}"] = {"observations": obs[0].shape[0], "max_abs_error": err,
                                           "tolerance": TOLERANCE, "passed": err <= TOLERANCE}
    meta = sidecar(cfg, info, keys, epoch, run_dir, files, checks)
    (out_dir / f"{stem}.json").write_text(json.dumps(meta, indent=2))
    failed = {k: v["max_abs_error"] for k, v in checks.items() if not v["passed"]}
    if failed:
        raise AssertionError(f"exported actions differ from the eager actor's by more than {TOLERANCE}: {failed} "
                             f"(artifacts kept in {out_dir} for inspection)")
    return meta


def _parse(argv: list[str]) -> dict:
    print_help_if_asked(PROG, argv, __doc__, _OPTIONS)
    opts = dict(_OPTIONS)
    for arg in argv:
        key, sep, value = arg.partition("=")
        if not sep or key not in _OPTIONS:
            raise ValueError(f"argument {arg!r} is not valid; give key=value with key one of {list(_OPTIONS)}")
        opts[key] = value
    if not opts["run"]:
        raise ValueError("run=<run_dir> is required")
    if opts["format"] not in (*FORMATS, "both"):
        raise ValueError(f"format={opts['format']} is not valid; valid: {[*FORMATS, 'both']}")
    if opts["check"] not in ("true", "false"):
        raise ValueError(f"check={opts['check']} is not valid; give true or false")
    for key in ("random", "recorded"):  # epoch: N or last, read by select_epoch
        if opts[key] is not None:
            try:
                opts[key] = int(opts[key])
            except ValueError:
                raise ValueError(f"{key}={opts[key]} is not an integer") from None
    return opts


def main(argv: list[str] | None = None) -> dict:
    from msvf_rl.training.config import ConfigError
    from msvf_rl.training.run_files import CheckpointError

    try:
        opts = _parse(sys.argv[1:] if argv is None else argv)
        formats = FORMATS if opts["format"] == "both" else (opts["format"],)
        meta = export_policy(opts["run"], opts["epoch"], formats, opts["out"], opts["check"] == "true",
                             opts["random"], opts["recorded"])
    except (ValueError, ConfigError, CheckpointError, RuntimeError, AssertionError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    out = Path(opts["out"]) if opts["out"] else Path(opts["run"]) / "export"
    print(f"{PROG}: epoch {meta['epoch']}: wrote {', '.join(str(out / f) for f in meta['files'].values())} "
          f"and {out / ('policy_epoch_%d.json' % meta['epoch'])}")
    for name, c in meta["checks"].items():
        print(f"{PROG}: {name}: max |exported - eager| = {c['max_abs_error']:.2e} over {c['observations']} "
              f"observations ({'ok' if c['passed'] else 'FAILED'}, tolerance {c['tolerance']:g})")
    return meta


if __name__ == "__main__":
    default_sigpipe()
    main()
