# --help of python -m msvf_rl.train: what the command does and the shape of its arguments before
# Hydra's lists of groups and keys (Hydra's default header says only "train is powered by Hydra").
header: |
  python -m msvf_rl.train [group=option ...] [key=value ...]

  Trains a policy with PPO (algo=ppo) or SAC (algo=sac) and writes its run directory
  (outputs/<date>/<time>_<env>_<method>_s<seed>/: config.yaml, metrics.csv, train.log,
  checkpoint.pt, policy/epoch_N.pt snapshots, eval/, tensorboard/). Examples:

    python -m msvf_rl.train env=franka_ubongo policy=msvf_residual vic=true
    python -m msvf_rl.train env=box3d policy=linear_residual policy.nominal_limit=true epochs=150
    python -m msvf_rl.train policy.msvf.speed=min_softplus +policy.msvf.steps=4   # MSVF options (+: those conf/policy does not set)
    python -m msvf_rl.train resume=<run_dir> [epochs=N]            # continue a run in its directory
    python -m msvf_rl.train -m seed='range(3)' hydra/launcher=local   # a seed sweep, jobs in parallel
    python -m msvf_rl.train -m +experiment=vic     # a thesis table block (experiment takes a leading +)
    python -m msvf_rl.train env.name=<task>        # a task an installed package adds (README "Your own task")

  Then: python -m msvf_rl.evaluate run=<run_dir>, python -m msvf_rl.report outputs/
  (README.md: "Training", "Evaluation and reports").

footer: |
  Powered by Hydra (https://hydra.cc); --hydra-help lists Hydra's own options.

template: |
  ${hydra.help.header}
  == Configuration groups ==
  Compose your configuration from those groups (group=option)

  $APP_CONFIG_GROUPS

  == Config ==
  Override any key below (key=value)

  $CONFIG

  ${hydra.help.footer}
