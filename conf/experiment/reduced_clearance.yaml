# @package _global_
# Reduced clearance of 2 mm (thesis 5.2.7), with variable impedance as in the thesis.
vic: true
clearance: 0.002
hydra:
  sweeper:
    params:
      env: franka_box,franka_ubongo
      policy: mlp,linear_residual,msvf_residual
      seed: range(3)
