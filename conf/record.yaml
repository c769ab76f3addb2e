# Entry config of `python -m msvf_rl.record run=<run_dir>` (also read by msvf_rl.plot_fields
# and msvf_rl.plot_gains, which ignore `video`).
defaults:
  - record_schema
  - _self_
run: null
episodes: 3
epoch: null          # null = the latest snapshot
deterministic: true  # the policy mean (false: sample actions)
seed: 0
out: null            # null = <run>/recordings/epoch_<N>.mcap (plots: <run>/plots/...)
video: true
hydra:
  run:
    dir: ${oc.select:run,outputs}/recordings/.hydra_logs
  output_subdir: null
  job:
    chdir: false
