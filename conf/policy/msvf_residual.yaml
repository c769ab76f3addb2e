# Learnable MSVF nominal plus an MLP residual (the thesis' method).
method: msvf_residual
residual_output: both
lam: 1.0
residual_zero_init: true    # training starts from the nominal policy
log_std_init: -0.5
noise: constant            # nominal_relative: std scaled by |nominal| / limit per part (fitted priors)
noise_floor: 0.05          # nominal_relative: the smallest scale, at the goal
nominal_limit: false       # true: scale the nominal into the velocity limits before adding the residual
# The MSVF nominal's options (any MSVFNominal keyword; others take Hydra's +: +policy.msvf.steps=4).
# The thesis-faithful MSVF (4.2): latent speed softplus(.) (no upper cap; positive, so stable, but not
# bounded away from 0: in #23's ablation it rose from 0.72 to about 10.6 over 150 epochs), the centre
# held at the goal by the fix-centre loss (a penalty: F(0) is near 0, not exactly 0 as with
# center=construction), no Lipschitz normalisation. Since #23 it is the default:
# on franka_box it inserts in 95.8 +- 47.8 steps at epoch 100 (3 seeds) where the best linear
# prior takes 388.7 +- 15.8 (docs/results.md, "What makes the prior help"). Runs trained before
# it recorded msvf: {} (MSVFNominal's defaults: speed=exp_tanh, center=construction,
# lipschitz=true) and load with those; the reports label them so.
msvf:
  speed: softplus
  center: penalty
  lipschitz: false
