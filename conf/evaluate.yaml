# Entry config of `python -m msvf_rl.evaluate run=<run_dir>`.
defaults:
  - evaluate_schema
  - _self_
run: null
episodes: 1000
deterministic: false
epoch: null          # null = every saved snapshot
num_envs: 100
seed: 12345
clearance: null
env: {}              # e.g. env.start_region.x=[-0.99,-0.8] for a stress test
tag: ""
noise_scale: 1.0     # multiplies the learned action std (deterministic=true is 0)
noise_dims: null     # e.g. [2]: only these action dims keep their noise (needs a tag)
hydra:
  run:
    dir: ${oc.select:run,outputs}/eval/.hydra_logs
  output_subdir: null
  job:
    chdir: false
