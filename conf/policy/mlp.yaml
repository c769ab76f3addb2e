# MLP only (thesis baseline 1): a [64, 64] ReLU network outputs the whole mean.
method: mlp
residual_output: both
lam: 1.0
residual_zero_init: false   # no nominal to start from: a zero mean would be a policy that never moves
log_std_init: -0.5
msvf: {}
