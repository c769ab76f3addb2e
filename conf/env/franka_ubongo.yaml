# Task franka_ubongo (defaults of the task itself live in msvf_rl/envs).
name: franka_ubongo
start_region: {}
max_steps: null
workers: 1
