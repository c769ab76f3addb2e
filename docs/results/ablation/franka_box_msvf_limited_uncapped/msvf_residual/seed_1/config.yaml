env:
  name: franka_box
  start_region: {}
  max_steps: null
  workers: 1
  full_osc: false
policy:
  method: msvf_residual
  residual_output: both
  lam: 1.0
  residual_zero_init: true
  log_std_init: -0.5
  nominal_limit: true
  msvf:
    speed: min_softplus
ppo:
  horizon: 100
  gamma: 0.995
  gae_lambda: 0.95
  clip_epsilon: 0.2
  entropy_coef: 0.01
  critic_coef: 1.0
  lr_actor: 0.0003
  lr_critic: 0.001
  weight_decay: 1.0e-06
  mini_epochs: 4
  minibatch_size: 1000
  normalize_advantage: true
  normalize_value: true
  quaternion_duplication: true
  fix_center_coef: 1.0
  max_grad_norm: 1.0
seed: 1
device: cpu
vic: false
force_obs: false
learn_rotation: true
clearance: null
num_envs: 100
epochs: 150
eval_every: 25
eval_episodes: 100
resume: null
threads: 1
tensorboard: true
wandb: false
progress: false
