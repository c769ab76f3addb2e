# Entry config of `python -m msvf_rl.record run=<run_dir>` (also read by msvf_rl.plot_fields
# and msvf_rl.plot_gains, which ignore `video`).
defaults:
  - record_schema
  - override hydra/job_logging: stdout  # no log file: these commands write only their results
  - override hydra/help: run_reader    # --help lists this command's keys, not the training groups
  - _self_
run: null
episodes: 3
epoch: null          # null = the latest snapshot
deterministic: true  # the policy mean (false: sample actions)
seed: 0
out: null            # null = <run>/recordings/epoch_<N>.mcap (plots: <run>/plots/...)
video: true
overwrite: false     # record: true replaces an existing recording at the output paths
threads: 1           # torch intra-op threads (0 = torch's default)
# Hydra creates its run dir before the command starts: "." (which exists) and no .hydra/
# subdir, so a command, failing or not, creates nothing but its results.
hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
