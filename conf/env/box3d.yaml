# Task box3d (defaults of the task itself live in msvf_rl/envs).
name: box3d
start_region: {}
max_steps: null
workers: 1
