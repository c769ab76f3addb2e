# @package _global_
# Gains-only residual (thesis fig. 5.9): velocities from the nominal, the residual sets stiffness.
vic: true
policy:
  residual_output: gains
hydra:
  sweeper:
    params:
      env: box2d,box3d,franka_box
      policy: linear_residual,msvf_residual
      seed: range(3)
