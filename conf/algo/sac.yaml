# @package _global_
# Soft actor-critic with the same actor (nominal + residual): msvf_rl/training/sac.py.
# One epoch = num_envs * sac.horizon frames (50 x 20 = 1,000), then utd_ratio * 1,000
# gradient steps: epochs=300 is 300k env steps. utd_ratio 0.1 (a replay ratio of 26 samples
# per env step) is a CPU compromise: one update costs ~30 ms with the linear nominal and
# ~100 ms with the MSVF on one core (benchmarks/offpolicy.py reports the split). The settings are documented in
# msvf_rl/training/config.py (SACConfig).
algo:
  name: sac
sac:
  horizon: 20
  gamma: 0.99
  n_steps: 3
  batch_size: 256
  utd_ratio: 0.1
  buffer_size: 1000000
  storage: memory      # memory | memmap (<run_dir>/replay_memmap)
  warmup_frames: 5000
  critic_warmup_frames: 0   # only the Q-networks learn until this many frames (critic burn-in)
  lr_actor: 3.0e-4
  lr_critic: 3.0e-4
  lr_alpha: 3.0e-4
  alpha_init: 0.05
  target_entropy: null # null: -action_dim + sum(log half-width of each action dimension)
  tau: 0.005
  q_hidden: [128, 128]
  max_grad_norm: 10.0
  fix_center_coef: 1.0
  demos: null          # a demonstration dir (python -m msvf_rl.demos): mixed into every minibatch
  demo_ratio: 0.25
num_envs: 50
epochs: 300
eval_every: 25
policy:
  # sigma 0.14 at the start (PPO's -0.5 is 0.61, three times Box2D's 0.2 limit); SAC's
  # temperature then tunes the noise towards the target entropy.
  log_std_init: -2.0
