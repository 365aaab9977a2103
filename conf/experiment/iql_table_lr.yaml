# @package _global_
# IQL with the learning rates printed in the paper's table (its code ran 3e-4). Combine with
# algo=cp_iql for CP-IQL.
defaults:
  - override /algo: iql

algo:
  actor_learning_rate: 4.0e-3
  critic_learning_rate: 4.0e-3
