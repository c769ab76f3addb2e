# Entry config of `python -m msvf_rl.train`. Typed by msvf_rl.training.config.TrainConfig.
defaults:
  - train_schema
  - env: box2d
  - policy: msvf_residual
  - ppo: thesis
  - _self_
  - algo: ppo   # after _self_: algo=sac sets its own num_envs/epochs/eval_every defaults
  - override hydra/help: train   # --help: usage and examples before the groups and keys

seed: 0
device: cpu          # cpu | cuda | auto
vic: false           # variable impedance: the MLP/residual also outputs the stiffness
force_obs: false     # the MLP/residual (never the nominal) observes the normalised contact force
learn_rotation: true # false: policies command only linear velocity, a linear controller rotates
clearance: null      # null = the task's default (0.005 m)
num_envs: 100
epochs: 300
eval_every: 50
eval_episodes: 100
resume: null         # resume=<run_dir> continues an interrupted run, in that directory
threads: 1           # torch intra-op threads of this process (workers: 1 each); 0 = torch's default

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${env.name}_${policy.method}_s${seed}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${env.name}_${algo.name}_${policy.method}_vic${vic}_s${seed}
  job:
    chdir: false
