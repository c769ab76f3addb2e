# PPO settings of thesis appendix A (100 envs x 100 steps = 10,000 frames per epoch).
horizon: 100
gamma: 0.995
gae_lambda: 0.95
clip_epsilon: 0.2
entropy_coef: 0.01
critic_coef: 1.0
lr_actor: 3.0e-4
lr_critic: 1.0e-3
weight_decay: 1.0e-6
mini_epochs: 4
minibatch_size: 1000
normalize_advantage: true
normalize_value: true
quaternion_duplication: true
fix_center_coef: 1.0
max_grad_norm: 1.0
# not in the thesis: a cap on pi / pi_behav (e.g. 100) keeps a tiny-std policy's update finite (README, Training)
max_importance_ratio: null
# not in the thesis: stop an epoch's update once the approximate KL passes this (e.g. 0.05)
target_kl: null
# not in the thesis: epochs at the start in which only the critic learns (residual RL's burn-in)
critic_warmup_epochs: 0
