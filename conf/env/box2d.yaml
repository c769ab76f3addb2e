# Task box2d (defaults of the task itself live in msvf_rl/envs).
name: box2d
start_region: {}
max_steps: null
workers: 1
