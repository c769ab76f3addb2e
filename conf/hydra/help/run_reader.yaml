# --help of the commands that read a training run (evaluate, record, plot_fields, plot_gains):
# Hydra's default lists the training groups (env=, policy=, algo=...), which these commands do
# not take: the run's own config.yaml decides the task and the method.
header: |
  This command reads a training run: run=<run_dir> (a directory written by
  python -m msvf_rl.train). The task, method and options are the run's own (its config.yaml);
  the keys below are this command's (env.* overrides the run's env where the command takes it).

footer: |
  Powered by Hydra (https://hydra.cc); --hydra-help lists Hydra's own options.

template: |
  ${hydra.help.header}
  == Config ==
  Override any key below (key=value)

  $CONFIG

  ${hydra.help.footer}
