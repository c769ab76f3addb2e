# @package _global_
# Franka Ubongo3D (thesis 5.2.6): residual methods against the MLP, with and without VIC.
defaults:
  - override /env: franka_ubongo
hydra:
  sweeper:
    params:
      policy: mlp,linear_residual,msvf_residual
      vic: false,true
      seed: range(3)
