# @package _global_
# A few iterations with a handful of envs on the CPU (CI, quick checks).
device: cpu
num_envs: 4
max_iterations: 2
save_interval: 1
agent:
  num_steps_per_env: 8
  num_mini_batches: 2
