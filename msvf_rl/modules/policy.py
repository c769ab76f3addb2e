"""Composition of nominal and residual into TorchRL actor and critic modules.

``loc = nominal(x_hat) + residual(x_res)`` where the residual part is ``lam * r_command`` on
the command dimensions and ``tanh(r_gains)`` on the gain dimensions (lambda scales the
velocity correction, not the gains, which the env maps from [-1, 1] to [K_min, K_max]).
Both parts are written as full action-sized vectors (``nominal`` has zeros on the gain
dimensions), so ``loc == nominal + residual`` holds exactly in the recorded data.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator

from msvf_rl.geometry import TANGENT_DIM
from msvf_rl.modules.nominal import LinearNominal, MSVFNominal
from msvf_rl.modules.residual import ImpedanceHead, MLPResidual

__all__ = [
    "METHODS",
    "RESIDUAL_OUTPUTS",
    "ResidualPolicyMean",
    "StateIndependentScale",
    "make_actor",
    "make_critic",
    "find_msvf",
]

METHODS = ("mlp", "msvf", "linear_residual", "msvf_residual")
RESIDUAL_OUTPUTS = ("both", "gains")


class ResidualPolicyMean(nn.Module):
    """``forward(x_hat?, *x_res) -> (loc, nominal, residual)``.

    ``nominal`` is None for the pure MLP policy (then the inputs are only ``x_res``);
    ``residual`` is None for the pure nominal policy (then the only input is ``x_hat``).
    """

    def __init__(
        self,
        nominal: nn.Module | None,
        residual: MLPResidual | None,
        command_dim: int,
        gain_dim: int,
        residual_output: str = "both",
        lam: float = 1.0,
    ) -> None:
        super().__init__()
        if nominal is None and residual is None:
            raise ValueError("need a nominal, a residual, or both")
        if residual is None and gain_dim:
            raise ValueError("gains need a residual network to output them")
        if nominal is None and residual_output != "both":
            raise ValueError("without a nominal the residual must output the command ('both')")
        self.nominal = nominal
        self.residual = residual
        self.command_dim, self.gain_dim = int(command_dim), int(gain_dim)
        self.lam = float(lam)
        self.head = ImpedanceHead(self.command_dim if residual_output == "both" else 0, self.gain_dim)
        if residual is not None and residual.out_features != self.head.raw_dim:
            raise ValueError(
                f"residual outputs {residual.out_features} values, the head expects {self.head.raw_dim}"
            )

    def forward(self, *inputs: torch.Tensor):
        if self.nominal is not None:
            x_hat, x_res = inputs[0], inputs[1:]
            nominal = self.nominal(x_hat)
        else:
            x_res = inputs
            nominal = None
        if self.residual is None:
            return nominal, nominal, torch.zeros_like(nominal)
        command, gains = self.head(self.residual(*x_res))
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


def _valid_combination(method: str, residual_output: str, gain_dim: int) -> None:
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; valid: {list(METHODS)}")
    if residual_output not in RESIDUAL_OUTPUTS:
        raise ValueError(f"unknown residual_output {residual_output!r}; valid: {list(RESIDUAL_OUTPUTS)}")
    if method == "msvf" and gain_dim > 0:
        raise ValueError(
            "method 'msvf' has no learned network to output gains (gain_dim > 0); "
            "use 'msvf_residual' (optionally residual_output='gains') or gain_dim=0"
        )
    if residual_output == "gains":
        if method in ("mlp", "msvf"):
            raise ValueError(
                f"residual_output='gains' needs a nominal velocity plus a residual; method {method!r} "
                "is not one of ['linear_residual', 'msvf_residual']"
            )
        if gain_dim == 0:
            raise ValueError("residual_output='gains' with gain_dim=0 leaves the residual nothing to output")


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
    spec=None,
) -> ProbabilisticActor:
    """Gaussian actor writing ``action``, ``action_log_prob``, ``loc``, ``scale``, ``nominal``,
    ``residual`` (see the module docstring).

    method: "mlp" (MLP on ``residual_keys`` only), "msvf" (MSVF on ``nominal_key`` only),
    "linear_residual", "msvf_residual". ``command_dim`` must equal the manifold's tangent dim
    (fixed-rotation mode: pass manifold "R2"/"R3" with command_dim 2/3). ``msvf_kwargs`` go to
    :class:`MSVFNominal` and are ignored by methods without an MSVF. For "mlp",
    ``residual_zero_init`` is ignored (an all-zero standalone policy is no prior).
    """
    _valid_combination(method, residual_output, gain_dim)
    if manifold not in TANGENT_DIM:
        raise ValueError(f"unknown manifold {manifold!r}; valid: {sorted(TANGENT_DIM)}")
    if command_dim != TANGENT_DIM[manifold]:
        raise ValueError(
            f"command_dim {command_dim} != tangent dim {TANGENT_DIM[manifold]} of manifold {manifold!r}"
        )
    residual_keys = tuple(residual_keys)
    nominal: nn.Module | None = None
    if method in ("msvf", "msvf_residual"):
        nominal = MSVFNominal(manifold, **dict(msvf_kwargs or {}))
    elif method == "linear_residual":
        nominal = LinearNominal(manifold)
    residual = None
    if method != "msvf":
        if not residual_keys:
            raise ValueError(f"method {method!r} needs at least one residual key")
        out = (command_dim if residual_output == "both" else 0) + gain_dim
        residual = MLPResidual(
            residual_in_dim, out, residual_hidden, zero_init=residual_zero_init and method != "mlp"
        )
    mean = ResidualPolicyMean(nominal, residual, command_dim, gain_dim, residual_output, lam)
    in_keys = ([nominal_key] if nominal is not None else []) + (
        list(residual_keys) if residual is not None else []
    )
    module = TensorDictSequential(
        TensorDictModule(mean, in_keys=in_keys, out_keys=["loc", "nominal", "residual"]),
        TensorDictModule(
            StateIndependentScale(command_dim + gain_dim, log_std_init),
            in_keys=["loc"],
            out_keys=["loc", "scale"],
        ),
    )
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        out_keys=["action"],
        distribution_class=IndependentNormal,
        return_log_prob=True,
        spec=spec,
    )


def make_critic(in_keys: Sequence[str], in_dim: int, hidden: Sequence[int] = (64, 64)) -> ValueOperator:
    """State-value MLP (ReLU) on the concatenation of ``in_keys``, writing ``state_value``."""
    return ValueOperator(MLPResidual(in_dim, 1, hidden, zero_init=False), in_keys=list(in_keys))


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


def find_msvf(actor: nn.Module) -> MSVFNominal | None:
    """The MSVFNominal inside ``actor`` (for its ``fix_center_loss()``), or None."""
    return next((m for m in actor.modules() if isinstance(m, MSVFNominal)), None)
