# @package _global_
# Block "variable impedance control" (thesis 5.2.4): the MLP/residual also outputs stiffness.
vic: true
hydra:
  sweeper:
    params:
      env: box2d,box3d,franka_box,franka_ubongo
      policy: mlp,linear_residual,msvf_residual
      seed: range(3)
