# @package _global_
# PPO (thesis appendix A): today's loop, msvf_rl/training/ppo.py. Its settings are the ppo:
# node (conf/ppo/thesis.yaml); num_envs, epochs and eval_every keep conf/config.yaml's values.
algo:
  name: ppo
