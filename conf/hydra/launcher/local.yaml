# Parallel seed sweeps on one machine: python -m msvf_rl.train -m hydra/launcher=local seed='range(3)'
# Each job uses one process (env.workers=1) and one torch thread, so one job per core (joblib's n_jobs=-1: as many as there are cores).
defaults:
  - joblib
n_jobs: -1
backend: loky
prefer: processes
