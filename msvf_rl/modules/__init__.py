"""Policy modules: nominal fields (linear, MSVF), residual MLP, impedance head, actor/critic."""

from .nominal import ROTATION_SLICE, LinearNominal, MSVFNominal
from .policy import (METHODS, RESIDUAL_OUTPUTS, ResidualPolicyMean, StateIndependentScale,
                     find_msvf, make_actor, make_critic)
from .residual import ImpedanceHead, MLPResidual, check_features

__all__ = [
    "ROTATION_SLICE", "LinearNominal", "MSVFNominal",
    "METHODS", "RESIDUAL_OUTPUTS", "ResidualPolicyMean", "StateIndependentScale",
    "find_msvf", "make_actor", "make_critic",
    "ImpedanceHead", "MLPResidual", "check_features",
]
