# MSVF only (thesis baseline 2): a learnable stable vector field, no residual.
method: msvf
residual_output: both
lam: 1.0
residual_zero_init: true
log_std_init: -0.5
noise: constant            # nominal_relative: std scaled by |nominal| / limit per part (fitted priors)
noise_floor: 0.05          # nominal_relative: the smallest scale, at the goal
nominal_limit: false       # true: scale the nominal into the velocity limits before adding the residual
msvf: {}
