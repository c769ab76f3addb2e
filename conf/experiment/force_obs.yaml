# @package _global_
# Block "observing force" (thesis 5.2.5): the MLP/residual observes the normalised contact force.
force_obs: true
hydra:
  sweeper:
    params:
      env: box2d,box3d,franka_box
      policy: mlp,linear_residual,msvf_residual
      seed: range(3)
