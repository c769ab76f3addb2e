# MSVF only (thesis baseline 2): a learnable stable vector field, no residual.
method: msvf
residual_output: both
lam: 1.0
residual_zero_init: true
log_std_init: -0.5
noise: constant            # nominal_relative: std scaled by |nominal| / limit per part (fitted priors)
noise_floor: 0.05          # nominal_relative: the smallest scale, at the goal
nominal_limit: false       # true: scale the nominal into the velocity limits before adding the residual
# The MSVF's options: MSVFNominal's defaults, which runs trained before they were listed here
# recorded as msvf: {} (the same network). Listed so that policy.msvf.speed=... needs no Hydra +,
# as with policy=msvf_residual; this policy was not ablated in #23, so it keeps them.
msvf:
  speed: exp_tanh
  center: construction
  lipschitz: true
