# Task franka_box (defaults of the task itself live in msvf_rl/envs).
name: franka_box
start_region: {}
max_steps: null
workers: 1
