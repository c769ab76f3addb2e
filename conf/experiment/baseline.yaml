# @package _global_
# Thesis tables 5.1/5.2, block "baseline": every method on Box2D, Box3D and Box3D-Franka.
# python -m msvf_rl.train -m +experiment=baseline   (seeds: override seed='range(15)' for the thesis' 15)
hydra:
  sweeper:
    params:
      env: box2d,box3d,franka_box
      policy: mlp,msvf,linear_residual,msvf_residual
      seed: range(3)
