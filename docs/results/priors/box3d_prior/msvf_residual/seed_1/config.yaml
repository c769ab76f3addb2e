env:
  name: box3d
  start_region: {}
  max_steps: null
  workers: 1
  full_osc: false
policy:
  method: msvf_residual
  residual_output: both
  lam: 1.0
  residual_zero_init: true
  log_std_init: -2.0
  noise: nominal_relative
  noise_floor: 0.05
  nominal_limit: true
  nominal_init: outputs/priors/fits/box3d/seed_1/nominal.pt
  freeze_nominal: false
  bc_init: null
  msvf:
    speed: min_softplus
    latent_gain: diagonal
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
algo:
  name: ppo
sac:
  horizon: 20
  gamma: 0.99
  n_steps: 3
  batch_size: 256
  utd_ratio: 0.1
  buffer_size: 1000000
  storage: memory
  warmup_frames: 5000
  critic_warmup_frames: 0
  lr_actor: 0.0003
  lr_critic: 0.0003
  lr_alpha: 0.0003
  alpha_init: 0.05
  target_entropy: null
  tau: 0.005
  q_hidden:
  - 128
  - 128
  max_grad_norm: 10.0
  fix_center_coef: 1.0
  demos: null
  demo_ratio: 0.25
seed: 1
device: cpu
vic: false
force_obs: false
learn_rotation: true
clearance: null
num_envs: 100
epochs: 50
eval_every: 5
eval_episodes: 100
resume: null
threads: 1
tensorboard: true
wandb: false
progress: false
