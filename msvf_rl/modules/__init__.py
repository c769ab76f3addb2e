"""Policy modules: nominal fields (linear, MSVF), residual MLP, impedance head, actor/critic."""

from .nominal import ROTATION_SLICE, LinearNominal, MSVFNominal
from .policy import (METHODS, RESIDUAL_OUTPUTS, CommandLimit, NominalRelativeScale, ResidualPolicyMean, StateIndependentScale,
                     find_msvf, make_actor, make_critic, nominal_module, per_env_spec, prior_diagnostics,
                     reset_noise_reference, residual_module, scale_action_std, switch_off_residual_command)
from .residual import ImpedanceHead, MLPResidual, check_features

__all__ = [
    "ROTATION_SLICE", "LinearNominal", "MSVFNominal",
    "METHODS", "RESIDUAL_OUTPUTS", "CommandLimit", "NominalRelativeScale", "ResidualPolicyMean", "StateIndependentScale",
    "find_msvf", "make_actor", "make_critic", "nominal_module", "per_env_spec", "prior_diagnostics", "reset_noise_reference",
    "residual_module", "scale_action_std", "switch_off_residual_command",
    "ImpedanceHead", "MLPResidual", "check_features",
]
