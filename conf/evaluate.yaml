# Entry config of `python -m msvf_rl.evaluate run=<run_dir>`.
defaults:
  - evaluate_schema
  - override hydra/job_logging: stdout  # no log file: these commands write only their results
  - override hydra/help: run_reader    # --help lists this command's keys, not the training groups
  - _self_
run: null
episodes: 1000
deterministic: false
epoch: null          # null = every saved snapshot; N = that one; last = the latest
num_envs: 100
seed: 12345
clearance: null
env: {}              # e.g. env.start_region.x=[-0.99,-0.8] for a stress test
tag: ""
noise_scale: 1.0     # multiplies the learned action std (deterministic=true is 0)
noise_dims: null     # e.g. [2]: only these action dims keep their noise (needs a tag)
residual_command: true  # false: the trained nominal alone, the residual command off (needs a tag)
threads: 1           # torch intra-op threads (0 = torch's default)
# Hydra creates its run dir before the command starts: "." (which exists) and no .hydra/
# subdir, so a command, failing or not, creates nothing but its results.
hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
