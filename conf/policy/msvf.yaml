# MSVF only (thesis baseline 2): a learnable stable vector field, no residual.
method: msvf
residual_output: both
lam: 1.0
residual_zero_init: true
log_std_init: -0.5
nominal_limit: false       # true: scale the nominal into the velocity limits before adding the residual
msvf: {}
