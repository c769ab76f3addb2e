# Parallel seed sweeps on one machine: python -m msvf_rl.train -m hydra/launcher=local seed='range(3)'
# Each job uses one process (env.workers=1) and one torch thread, so n_jobs = number of cores.
defaults:
  - joblib
n_jobs: 2
backend: loky
prefer: processes
