# The SLURM launcher's local twin (submitit_local): same sweep, run as local subprocesses.
defaults:
  - submitit_local
timeout_min: 240
cpus_per_task: 1
nodes: 1
