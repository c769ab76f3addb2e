# @package _global_
# Block "not learning rotation" (thesis 5.2.3): policies command only linear velocity.
learn_rotation: false
hydra:
  sweeper:
    params:
      env: box2d,box3d,franka_box
      policy: mlp,linear_residual,msvf_residual
      seed: range(3)
