"""Composition of nominal and residual into TorchRL actor and critic modules.

``loc = nominal(x_hat) + residual(x_res)`` where the residual part is ``lam * r_command`` on
the command dimensions and ``tanh(r_gains)`` on the gain dimensions (lambda scales the
velocity correction, not the gains, which the env maps from [-1, 1] to [K_min, K_max]).
Both parts are written as full action-sized vectors (``nominal`` has zeros on the gain
dimensions), so ``loc == nominal + residual`` holds exactly in the recorded data.

With ``nominal_limits=(linear, angular)`` the nominal command is first scaled into the task's
velocity limits (:class:`CommandLimit`, the env's own norm clip made differentiable), so the
recorded ``nominal`` is the limited one. Without it a far-away nominal can be many times the
limit and the residual, added before the env's clip, can hardly turn it (thesis 4.4 clips the
linear nominal the same way).

The exploration std is learned (``log_std``, one per action dimension). With
``noise="nominal_relative"`` it is scaled in each command part by the size of the prior's
command (the nominal at its initial or fitted weights) against that part's limit
(:class:`NominalRelativeScale`): a fitted prior slows down as it lines the object up with the
opening, and a constant std there is several times its command.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, ValueOperator

from msvf_rl import registry
from msvf_rl.geometry import ROTATION_SLICE, TANGENT_DIM
from msvf_rl.registry import METHODS, RESIDUAL_OUTPUTS
from msvf_rl.modules.nominal import LinearNominal, MSVFNominal
from msvf_rl.modules.residual import ImpedanceHead, MLPResidual, check_features

__all__ = [
    "ActionNormal",
    "CommandLimit",
    "METHODS",
    "RESIDUAL_OUTPUTS",
    "ResidualPolicyMean",
    "NominalRelativeScale",
    "StateIndependentScale",
    "reset_noise_reference",
    "make_actor",
    "make_critic",
    "per_env_spec",
    "nominal_module",
    "residual_module",
    "find_msvf",
    "prior_diagnostics",
]



class CommandLimit(nn.Module):
    """Scale the linear and the angular part of a velocity command each into its norm limit,
    direction kept: ``v * min(1, limit / |v|)``, as the env's ``control.clip_by_norm`` does,
    but in torch and differentiable (the gradient through a clipped part is that of
    ``limit * v / |v|``).

    ``manifold`` is the command's manifold (``"R2"``/``"R3"``: linear part only).
    """

    def __init__(self, manifold: str, limits: Sequence[float]) -> None:
        super().__init__()
        if manifold not in TANGENT_DIM:
            raise ValueError(f"unknown manifold {manifold!r}; valid: {sorted(TANGENT_DIM)}")
        lin, ang = (float(v) for v in limits)
        if not (lin > 0 and ang > 0 and math.isfinite(lin) and math.isfinite(ang)):
            raise ValueError(f"command limits must be finite and > 0, got {tuple(limits)!r}")
        rot = ROTATION_SLICE[manifold]
        self.n_lin = TANGENT_DIM[manifold] if rot is None else rot.start
        self.limits = (lin, ang)

    @staticmethod
    def _limit(v: torch.Tensor, max_norm: float) -> torch.Tensor:
        norm = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
        # clamp_min keeps the zero vector's gradient finite; there the factor is 1 anyway.
        return v * (max_norm / norm.clamp_min(max_norm)).clamp_max(1.0)

    def forward(self, command: torch.Tensor) -> torch.Tensor:
        lin = self._limit(command[..., : self.n_lin], self.limits[0])
        if command.shape[-1] == self.n_lin:
            return lin
        return torch.cat([lin, self._limit(command[..., self.n_lin :], self.limits[1])], dim=-1)

    def extra_repr(self) -> str:
        return f"n_lin={self.n_lin}, limits={self.limits}"


class ResidualPolicyMean(nn.Module):
    """``forward(x_hat?, *x_res) -> (loc, nominal, residual)``.

    ``nominal`` is None for the pure MLP policy (then the inputs are only ``x_res``);
    ``residual`` is None for the pure nominal policy (then the only input is ``x_hat``).

    Validation happens here, at the boundary: every input's feature count always, and (with
    ``validate=True``, the default, in eager calls) NaN/inf rows, as a ``ValueError`` naming
    the input. The nominal and residual are then called with ``validate=False``, so nothing
    inside branches on data and the module runs under ``torch.vmap`` (e.g. over stacked
    parameters), ``torch.compile(fullgraph=True)`` and ``torch.export``, where value checks
    are skipped (see ``msvf_rl.modules.residual.is_traced``).
    """

    def __init__(
        self,
        nominal: nn.Module | None,
        residual: MLPResidual | None,
        command_dim: int,
        gain_dim: int,
        residual_output: str = "both",
        lam: float = 1.0,
        nominal_limit: CommandLimit | None = None,
    ) -> None:
        super().__init__()
        if nominal is None and residual is None:
            raise ValueError("need a nominal, a residual, or both")
        if residual is None and gain_dim:
            raise ValueError("gains need a residual network to output them")
        if nominal is None and residual_output != "both":
            raise ValueError("without a nominal the residual must output the command ('both')")
        if nominal_limit is not None and nominal is None:
            raise ValueError("nominal_limit limits the nominal command; this policy has no nominal")
        if not (math.isfinite(lam) and lam >= 0):  # the residual's leverage (thesis eq. 4.1)
            raise ValueError(f"lam={lam!r} is not valid; it must be a finite number >= 0")
        self.nominal = nominal
        self.nominal_limit = nominal_limit
        self.residual = residual
        # False: skip the NaN/inf checks in eager calls too (shape checks stay).
        self.validate = True
        self.input_names: list[str] | None = None
        self.command_dim, self.gain_dim = int(command_dim), int(gain_dim)
        self.lam = float(lam)
        self.head = ImpedanceHead(self.command_dim if residual_output == "both" else 0, self.gain_dim)
        if residual is not None and residual.out_features != self.head.raw_dim:
            raise ValueError(
                f"residual outputs {residual.out_features} values, the head expects {self.head.raw_dim}"
            )

    def _check_inputs(self, inputs: tuple[torch.Tensor, ...]) -> None:
        # input_names: the TensorDict keys make_actor wires in, so that an error names the key.
        names = self.input_names or [f"input {i}" for i in range(len(inputs))]
        n_nominal = int(self.nominal is not None)
        if (self.residual is None and len(inputs) != 1) or len(inputs) < n_nominal + (self.residual is not None):
            raise ValueError(f"{type(self).__name__}: got {len(inputs)} input tensors; expected "
                             + ("x_hat only" if self.residual is None else
                                "x_hat, then the residual inputs" if n_nominal else "the residual inputs"))
        if any(x.shape[:-1] != inputs[0].shape[:-1] for x in inputs[1:]):
            # a (1, n) x_hat beside (B, m) residual inputs once broadcast nominal + residual silently
            shapes = ", ".join(f"{names[i]} {tuple(x.shape)}" for i, x in enumerate(inputs))
            raise ValueError(f"{type(self).__name__}: the inputs' batch shapes differ ({shapes}); every input "
                             "needs the same leading dimensions")
        if n_nominal:
            check_features(inputs[0], self.nominal.dim,
                           f"{type(self.nominal).__name__}({self.nominal.manifold}) {names[0]}", self.validate)
        if self.residual is not None:
            width = sum(x.shape[-1] if x.ndim else 0 for x in inputs[n_nominal:])
            if width != self.residual.in_features:
                shape = (*inputs[n_nominal].shape[:-1], width)
                parts = ", ".join(f"{names[i]} {tuple(inputs[i].shape)}" for i in range(n_nominal, len(inputs)))
                raise ValueError(f"{type(self.residual).__name__}: expected {self.residual.in_features} features in "
                                 f"the last dimension, got shape {shape} (concatenated from {parts})")
            for i in range(n_nominal, len(inputs)):
                check_features(inputs[i], inputs[i].shape[-1], f"{type(self.residual).__name__} {names[i]}",
                               self.validate)

    def forward(self, *inputs: torch.Tensor):
        self._check_inputs(inputs)
        if self.nominal is not None:
            x_hat, x_res = inputs[0], inputs[1:]
            nominal = self.nominal(x_hat, validate=False)
            if self.nominal_limit is not None:
                nominal = self.nominal_limit(nominal)
        else:
            x_res = inputs
            nominal = None
        if self.residual is None:
            return nominal, nominal, torch.zeros_like(nominal)
        command, gains = self.head(self.residual(*x_res, validate=False))
        if nominal is None:
            nominal = gains.new_zeros(*gains.shape[:-1], self.command_dim)
        if command.shape[-1]:
            command = self.lam * command
        else:
            command = torch.zeros_like(nominal)
        nominal = torch.cat([nominal, torch.zeros_like(gains)], dim=-1)
        residual = torch.cat([command, gains], dim=-1)
        return nominal + residual, nominal, residual


class StateIndependentScale(nn.Module):
    """``loc -> (loc, exp(log_std))`` with a learned log-std vector, expanded to loc's batch."""

    def __init__(self, action_dim: int, log_std_init: float = -0.5) -> None:
        super().__init__()
        self.log_std = nn.Parameter(torch.full((int(action_dim),), float(log_std_init)))

    def forward(self, loc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return loc, self.log_std.exp().expand_as(loc)


class NominalRelativeScale(StateIndependentScale):
    """``(loc, x_hat) -> (loc, exp(log_std) * f)`` with, per command part (linear, angular),
    ``f = clamp(|reference command part| / limit, floor, 1)``; the gain dimensions keep ``f = 1``.

    Why: a prior fitted to demonstrations approaches the opening slowly and precisely, so near
    it a constant std is several times its command and, summed over a hundred steps, walks the
    object off its line (benchmarks/prior_noise.py: the franka_box seed-1 prior inserts 0.84
    with its mean action and 0.14 with sampled actions at sigma 0.018). Scaled by the command,
    the noise keeps its size relative to what the prior asks for; ``floor`` keeps some
    exploration at the goal, where the command vanishes.

    The reference command is the nominal's with its parameters as they were when the actor was
    built or :meth:`reset_reference` was last called (``init_from_prior`` calls it after loading
    a fitted nominal): a snapshot kept as buffers, so it is saved and restored with the actor.
    Not the nominal being trained: PPO recomputes the log-probability of collected actions after
    the nominal has moved, and where its command is small its relative change is large, so a std
    that followed it could differ from the one that was sampled by orders of magnitude (a
    franka_ubongo run whose std followed the trained nominal stopped at epoch 32 on an infinite
    actor gradient).
    With the snapshot the std is a fixed function of the state times the learned ``log_std``.
    """

    def __init__(self, action_dim: int, log_std_init: float, nominal: nn.Module, limits: Sequence[float],
                 floor: float = 0.05) -> None:
        super().__init__(action_dim, log_std_init)
        registry.check_noise_floor(floor)
        self._nominal = [nominal]  # a list: the mean's own module, not registered a second time
        self.limit = CommandLimit(nominal.manifold, limits)
        self.command_dim = TANGENT_DIM[nominal.manifold]
        self.floor = float(floor)
        self._names = [n for n, _ in nominal.named_parameters()]
        for i, (_, p) in enumerate(nominal.named_parameters()):
            self.register_buffer(f"reference_{i}", p.detach().clone())

    @torch.no_grad()
    def reset_reference(self) -> None:
        """Take the nominal's current parameters as the reference (after loading a prior)."""
        for i, (_, p) in enumerate(self._nominal[0].named_parameters()):
            getattr(self, f"reference_{i}").copy_(p)

    def _factor(self, part: torch.Tensor, limit: float) -> torch.Tensor:
        size = torch.linalg.vector_norm(part, dim=-1, keepdim=True) / limit
        return size.clamp(self.floor, 1.0).expand_as(part)

    def forward(self, loc: torch.Tensor, x_hat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        reference = {n: getattr(self, f"reference_{i}") for i, n in enumerate(self._names)}
        with torch.no_grad():
            command = torch.func.functional_call(self._nominal[0], reference, (x_hat,), {"validate": False})
        n_lin, (lin, ang) = self.limit.n_lin, self.limit.limits
        parts = [self._factor(command[..., :n_lin], lin)]
        if self.command_dim > n_lin:
            parts.append(self._factor(command[..., n_lin:], ang))
        gains = loc.shape[-1] - self.command_dim
        if gains:
            parts.append(loc.new_ones(*loc.shape[:-1], gains))
        return loc, self.log_std.exp() * torch.cat(parts, dim=-1)

    def extra_repr(self) -> str:
        return f"limits={self.limit.limits}, floor={self.floor}"


def reset_noise_reference(actor: nn.Module) -> None:
    """After a nominal's weights were loaded into ``actor``: its ``NominalRelativeScale`` (if
    any) takes them as its reference."""
    for m in actor.modules():
        if isinstance(m, NominalRelativeScale):
            m.reset_reference()


class ActionNormal(IndependentNormal):
    """The actor's distribution: TorchRL's ``IndependentNormal`` (event dim 1) whose
    ``log_prob`` and ``entropy`` also work on an empty batch. torch's ``Independent`` sums by
    reshaping to ``(*batch, -1)``, which is ambiguous for 0 elements; summing the last
    dimension is the same reduction, so the values are identical."""

    def __init__(self, loc, scale, **kwargs):
        if kwargs.get("event_dim", 1) != 1:
            raise ValueError(f"ActionNormal has event_dim 1, got {kwargs['event_dim']}")
        super().__init__(loc, scale, **kwargs)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        if self._validate_args:
            self._validate_sample(value)
        return self.base_dist.log_prob(value).sum(-1)

    def entropy(self) -> torch.Tensor:
        return self.base_dist.entropy().sum(-1)


def make_actor(
    method: str,
    manifold: str,
    command_dim: int,
    gain_dim: int,
    residual_in_dim: int,
    nominal_key: str = "x_hat",
    residual_keys: Sequence[str] = ("pose",),
    residual_output: str = "both",
    lam: float = 1.0,
    msvf_kwargs: Mapping | None = None,
    residual_zero_init: bool = True,
    log_std_init: float = -0.5,
    residual_hidden: Sequence[int] = (64, 64),
    nominal_limits: Sequence[float] | None = None,
    noise: str = "constant",
    noise_limits: Sequence[float] | None = None,
    noise_floor: float = 0.05,
    spec=None,
) -> ProbabilisticActor:
    """Gaussian actor writing ``action``, ``action_log_prob``, ``loc``, ``scale``, ``nominal``,
    ``residual`` (see the module docstring).

    method: "mlp" (MLP on ``residual_keys`` only), "msvf" (MSVF on ``nominal_key`` only),
    "linear_residual", "msvf_residual". ``command_dim`` must equal the manifold's tangent dim
    (fixed-rotation mode: pass manifold "R2"/"R3" with command_dim 2/3). ``msvf_kwargs`` go to
    :class:`MSVFNominal` and are ignored by methods without an MSVF. For "mlp",
    ``residual_zero_init`` is ignored (an all-zero standalone policy is no prior).
    ``nominal_limits=(linear, angular)``: scale the nominal command into these norm limits
    before the residual is added (:class:`CommandLimit`; not for "mlp", which has no nominal).
    ``noise="nominal_relative"``: the std scaled by the size of the nominal's command at its
    initial (or :func:`reset_noise_reference`) weights against ``noise_limits=(linear,
    angular)``, floored at ``noise_floor`` (:class:`NominalRelativeScale`).

    ``spec``: the action spec, for TorchRL losses that read it: ``SACLoss``' automatic target
    entropy (``-action_dim``) and ``TD3Loss``' bounds. Give the env's ``action_spec``,
    ``full_action_spec`` or ``per_env_action_spec``: leading batch dimensions are dropped (a
    batch-locked spec of N envs would make SAC's target entropy ``-N * action_dim``). The
    actor is built with ``safe=False``, so the spec never clamps a sampled action (PPO samples
    the unbounded Normal; the env clips); ``msvf_rl.train`` passes no spec.
    """
    parts = registry.method(method, key="method")
    registry.check_policy_options(method, residual_output=residual_output, gains=gain_dim > 0,
                                  nominal_limit=nominal_limits is not None, noise=noise, noise_floor=noise_floor)
    if not math.isfinite(log_std_init):  # a NaN std reached the env as a NaN action
        raise ValueError(f"log_std_init={log_std_init!r} is not valid; it must be a finite number")
    if noise == "nominal_relative" and noise_limits is None:
        raise ValueError("noise='nominal_relative' needs noise_limits=(linear, angular), the task's command limits")
    spec = per_env_spec(spec, command_dim + gain_dim)
    if manifold not in TANGENT_DIM:
        raise ValueError(f"unknown manifold {manifold!r}; valid: {sorted(TANGENT_DIM)}")
    if command_dim != TANGENT_DIM[manifold]:
        raise ValueError(
            f"command_dim {command_dim} != tangent dim {TANGENT_DIM[manifold]} of manifold {manifold!r}"
        )
    residual_keys = tuple(residual_keys)
    nominal: nn.Module | None = None
    if parts.nominal == "msvf":
        nominal = MSVFNominal(manifold, **dict(msvf_kwargs or {}))
    elif parts.nominal == "linear":
        nominal = LinearNominal(manifold)
    residual = None
    if parts.residual:
        if not residual_keys:
            raise ValueError(f"method {method!r} needs at least one residual key")
        out = (command_dim if residual_output == "both" else 0) + gain_dim
        residual = MLPResidual(
            residual_in_dim, out, residual_hidden, zero_init=residual_zero_init and nominal is not None
        )
    limit = None
    if nominal_limits is not None:
        limit = CommandLimit(manifold, nominal_limits)
    mean = ResidualPolicyMean(nominal, residual, command_dim, gain_dim, residual_output, lam, limit)
    in_keys = ([nominal_key] if nominal is not None else []) + (
        list(residual_keys) if residual is not None else []
    )
    mean.input_names = [str(k) for k in in_keys]
    module = TensorDictSequential(
        TensorDictModule(mean, in_keys=in_keys, out_keys=["loc", "nominal", "residual"]),
        TensorDictModule(
            StateIndependentScale(command_dim + gain_dim, log_std_init),
            in_keys=["loc"],
            out_keys=["loc", "scale"],
        ) if noise == "constant" else TensorDictModule(
            NominalRelativeScale(command_dim + gain_dim, log_std_init, nominal, noise_limits, noise_floor),
            in_keys=["loc", nominal_key],
            out_keys=["loc", "scale"],
        ),
    )
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        out_keys=["action"],
        distribution_class=ActionNormal,
        return_log_prob=True,
        spec=spec,
        safe=False,  # never project samples onto the spec (see the docstring)
    )


def nominal_module(kind: str, manifold: str, *, in_key: str = "x_hat", out_key: str = "nominal",
                   nominal_limits: Sequence[float] | None = None, **msvf_kwargs) -> TensorDictModule:
    """A nominal field as a TensorDictModule: reads ``in_key`` (the goal-frame tangent vector,
    (..., n)), writes ``out_key`` (the world-frame velocity command, (..., n)).

    ``kind``: "linear" (:class:`LinearNominal`) or "msvf" (:class:`MSVFNominal`, with
    ``msvf_kwargs``). ``nominal_limits=(linear, angular)`` appends :class:`CommandLimit`. Inputs
    are checked like the actor's (feature count; NaN/inf in eager calls). The module is
    ``module.module`` (an ``nn.Sequential`` when limited); ``find_msvf`` finds the MSVF in it."""
    if kind == "linear":
        if msvf_kwargs:
            raise ValueError(f"LinearNominal takes no options; got {sorted(msvf_kwargs)}")
        field: nn.Module = LinearNominal(manifold)
    elif kind == "msvf":
        field = MSVFNominal(manifold, **msvf_kwargs)
    else:
        raise ValueError(f"unknown nominal kind {kind!r}; valid: ['linear', 'msvf']")
    if nominal_limits is not None:
        field = nn.Sequential(field, CommandLimit(manifold, nominal_limits))
    return TensorDictModule(field, in_keys=[in_key], out_keys=[out_key])


def residual_module(in_keys: Sequence[str], in_dim: int, out_dim: int, *, out_key: str = "residual",
                    hidden: Sequence[int] = (64, 64), zero_init: bool = True) -> TensorDictModule:
    """The residual MLP as a TensorDictModule: reads ``in_keys`` (concatenated along the last
    dimension, ``in_dim`` features together, e.g. ``["pose", "force_normalised"]``), writes
    ``out_key`` (``out_dim`` raw outputs; in an actor the impedance head splits them into
    command and ``tanh``-ed gains). ``zero_init``: outputs 0 until trained (see
    :class:`MLPResidual`)."""
    return TensorDictModule(MLPResidual(in_dim, out_dim, hidden, zero_init=zero_init),
                            in_keys=list(in_keys), out_keys=[out_key])


def per_env_spec(spec, action_dim: int):
    """The action spec of one env from a (possibly batch-locked or Composite) action spec."""
    if spec is None:
        return None
    from torchrl.data import Composite

    if isinstance(spec, Composite):
        if "action" not in spec.keys():
            raise ValueError(f"spec is a Composite without an 'action' entry (keys: {list(spec.keys())})")
        spec = spec["action"]
    if spec.ndim < 1 or spec.shape[-1] != action_dim:
        raise ValueError(f"spec has shape {tuple(spec.shape)}; the actor's actions have {action_dim} "
                         "dimensions (command_dim + gain_dim)")
    while spec.ndim > 1:
        spec = spec[0]
    return spec


def make_critic(in_keys: Sequence[str], in_dim: int, hidden: Sequence[int] = (64, 64)) -> ValueOperator:
    """State-value MLP (ReLU; ``torchrl.modules.MLP``, which concatenates its inputs) on
    ``in_keys``, writing ``state_value``. Its inputs are the actor's, which checks them."""
    return ValueOperator(MLP(in_features=in_dim, out_features=1, num_cells=list(hidden), activation_class=nn.ReLU),
                         in_keys=list(in_keys))


def scale_action_std(actor: nn.Module, factor: float | Sequence[float]) -> None:
    """Multiply the learned action std of a :func:`make_actor` actor by ``factor`` (one number,
    or one per action dimension), in place. Evaluation only: how much exploration noise a
    trained policy needs, and in which dimensions."""
    scales = [m for m in actor.modules() if isinstance(m, StateIndependentScale)]
    if len(scales) != 1:
        raise ValueError(f"actor has {len(scales)} StateIndependentScale modules; expected one (a make_actor actor)")
    log_std = scales[0].log_std
    factors = [factor] if isinstance(factor, (int, float)) else list(factor)
    if len(factors) not in (1, log_std.numel()):
        raise ValueError(f"{len(factors)} std factors for {log_std.numel()} action dimensions; give 1 or "
                         f"{log_std.numel()}")
    bad = [f for f in factors if not (math.isfinite(f) and f > 0)]
    if bad:
        raise ValueError(f"std factor {bad[0]!r} is not valid; it must be a finite number > 0")
    with torch.no_grad():
        log_std.add_(torch.tensor(factors, dtype=log_std.dtype).log())


def switch_off_residual_command(actor: nn.Module) -> None:
    """Zero the residual's command share of a :func:`make_actor` actor's mean, in place (its
    gains, with ``vic``, stay). Evaluation only: what the trained nominal does on its own, so a
    user can tell whether a behaviour comes from the prior or from the residual."""
    means = [m for m in actor.modules() if isinstance(m, ResidualPolicyMean)]
    if len(means) != 1:
        raise ValueError(f"actor has {len(means)} ResidualPolicyMean modules; expected one (a make_actor actor)")
    mean = means[0]
    if mean.nominal is None or mean.residual is None or mean.head.command_dim == 0:
        what = ("has no nominal (a plain MLP policy)" if mean.nominal is None else
                "has no residual (a nominal-only policy)" if mean.residual is None else
                "has a residual that outputs gains only")
        raise ValueError(f"residual_command=false needs a nominal + residual policy; this one {what}")
    mean.lam = 0.0


def find_msvf(actor: nn.Module) -> MSVFNominal | None:
    """The MSVFNominal inside ``actor`` (for its ``fix_center_loss()``), or None."""
    return next((m for m in actor.modules() if isinstance(m, MSVFNominal)), None)


def _nominal_of(actor: nn.Module) -> nn.Module | None:
    return next((m.nominal for m in actor.modules() if isinstance(m, ResidualPolicyMean)), None)


@torch.no_grad()
def prior_diagnostics(actor: nn.Module, x_hat: torch.Tensor, limits: Sequence[float],
                      max_points: int = 2000) -> dict[str, float]:
    """What the nominal of a :func:`make_actor` actor does on the goal-frame states ``x_hat``
    (..., n): has an MSVF become more than a gain on the linear field?

    - ``prior_over_limit``: fraction of (unlimited) nominal commands whose linear or angular
      norm exceeds ``limits`` (any nominal);
    - MSVF only: ``msvf_speed`` median latent speed ``s(F(x))``, ``msvf_gain`` median
      ``|field| / |x_hat|``, ``msvf_angle_deg`` median angle between the field and ``-x_hat``.

    At most ``max_points`` states are used, taken at a fixed stride (no random numbers are
    drawn, so calling this never changes a training run's random stream). Empty dict for a
    policy without a nominal.
    """
    nominal = _nominal_of(actor)
    if nominal is None:
        return {}
    x = x_hat.reshape(-1, x_hat.shape[-1])
    x = x[:: max(1, -(-x.shape[0] // max_points))]
    command = nominal(x)
    limit = CommandLimit(nominal.manifold, limits)
    nl = limit.n_lin
    over = torch.linalg.vector_norm(command[:, :nl], dim=-1) > limit.limits[0] * (1 + 1e-6)
    if command.shape[-1] > nl:
        over |= torch.linalg.vector_norm(command[:, nl:], dim=-1) > limit.limits[1] * (1 + 1e-6)
    out = {"prior_over_limit": float(over.float().mean())}
    if isinstance(nominal, MSVFNominal):
        field, y = nominal.field(x, return_latent=True)
        xn, fn = torch.linalg.vector_norm(x, dim=-1), torch.linalg.vector_norm(field, dim=-1)
        away = xn > 1e-6  # the direction of -x_hat is undefined at the goal
        cos = (-(field * x).sum(-1))[away] / (fn[away] * xn[away]).clamp_min(1e-12)
        out.update(
            msvf_speed=float(nominal.latent_speed(y).median()),
            msvf_gain=float((fn[away] / xn[away]).median()) if away.any() else float("nan"),
            msvf_angle_deg=float(torch.rad2deg(torch.acos(cos.clamp(-1.0, 1.0))).median())
            if away.any() else float("nan"),
        )
    return out
