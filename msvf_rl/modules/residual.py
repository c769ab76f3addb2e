"""Residual MLP and the variable-impedance head.

The residual network sees ``x_res`` (pose, optionally the normalised contact force) and outputs
a correction to the nominal velocity command and/or one stiffness value per controlled
dimension (thesis section 4.3).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["check_features", "is_traced", "MLPResidual", "ImpedanceHead"]


_is_wrapped = getattr(torch._C._functorch, "is_functorch_wrapped_tensor", lambda x: False)


def is_traced(*xs: torch.Tensor) -> bool:
    """True under vmap/grad transforms, torch.compile or torch.export, which cannot branch on
    tensor data (TorchRL's GAE vmaps the value network; ensembles vmap the actor over stacked
    parameters). Value checks are skipped there: eager calls at the module boundary did them."""
    return torch.compiler.is_compiling() or any(_is_wrapped(x) for x in xs)


def check_features(x: torch.Tensor, expected: int, what: str, validate: bool = True,
                   dtype: torch.dtype | None = None) -> None:
    """Raise ``ValueError`` if ``x`` has the wrong last dimension, is not of the module's
    parameter ``dtype`` (when given) or, with ``validate`` and outside traced code
    (:func:`is_traced`), contains NaN or inf rows.

    A NaN observation would otherwise propagate into a NaN action that the physics turns
    into a blow-up far from its cause, so it is rejected at the policy input. The shape check
    is static and always runs (also under vmap/compile/export).
    """
    if x.ndim == 0 or x.shape[-1] != expected:
        raise ValueError(
            f"{what}: expected {expected} features in the last dimension, got shape {tuple(x.shape)}"
        )
    if dtype is not None and x.dtype != dtype:  # else torch's "expected m1 and m2 to have the same dtype"
        raise ValueError(f"{what}: got a {x.dtype} input, but the module's parameters are {dtype}: "
                         f"pass {dtype} tensors, or convert the module (module.to({x.dtype}))")
    if not validate or is_traced(x):
        return
    bad_rows = ~torch.isfinite(x).all(dim=-1)
    if bool(bad_rows.any()):
        raise ValueError(
            f"{what}: {int(bad_rows.sum())} of {bad_rows.numel()} input rows contain NaN or inf"
        )


class MLPResidual(nn.Module):
    """ReLU MLP ``in_features -> hidden... -> out_features``.

    ``forward(*xs)`` concatenates its inputs along the last dimension, so it can read several
    TensorDict keys (e.g. ``("pose", "force_normalised")``) without a separate concat module.

    ``zero_init=True`` (default) zeroes the last layer's weight and bias: the residual then
    outputs exactly 0 at initialisation, so training starts from the nominal policy (and, for
    the impedance head, from mid-range gains, tanh(0) = 0). The hidden layers keep their random
    init, so gradients reach every layer after the first update. Use ``zero_init=False`` for a
    standalone network (the "mlp" method, the critic), where an all-zero start is no prior.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        hidden: Sequence[int] = (64, 64),
        zero_init: bool = True,
    ) -> None:
        super().__init__()
        self.in_features = int(in_features)
        self.out_features = int(out_features)
        layers: list[nn.Module] = []
        width = self.in_features
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        last = nn.Linear(width, self.out_features)
        if zero_init:
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
        layers.append(last)
        self.net = nn.Sequential(*layers)

    def forward(self, *xs: torch.Tensor, validate: bool = True) -> torch.Tensor:
        """``validate=False``: skip the NaN/inf check (the caller checked its inputs)."""
        x = xs[0] if len(xs) == 1 else torch.cat(xs, dim=-1)
        check_features(x, self.in_features, type(self).__name__, validate, dtype=self.net[-1].weight.dtype)
        return self.net(x)


class ImpedanceHead(nn.Module):
    """Split a raw network output into ``(command, gains)``, ``gains = tanh(raw)`` in [-1, 1].

    The env maps the gain actions linearly to [K_min, K_max]; tanh keeps the Gaussian mean
    inside that range while the sampled action may leave it (the env clips). ``command_dim``
    is 0 in gains-only mode (thesis fig. 5.9), where the velocity command is the nominal's.
    """

    def __init__(self, command_dim: int, gain_dim: int) -> None:
        super().__init__()
        self.command_dim = int(command_dim)
        self.gain_dim = int(gain_dim)

    @property
    def raw_dim(self) -> int:
        return self.command_dim + self.gain_dim

    def forward(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        command, gains = raw.split([self.command_dim, self.gain_dim], dim=-1)
        return command, torch.tanh(gains)
