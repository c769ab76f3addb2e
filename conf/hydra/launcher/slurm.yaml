# SLURM cluster sweeps: python -m msvf_rl.train -m hydra/launcher=slurm hydra.launcher.partition=<p> seed='range(15)'
defaults:
  - submitit_slurm
timeout_min: 240
cpus_per_task: 2
mem_gb: 8
nodes: 1
tasks_per_node: 1
partition: null
array_parallelism: 64
