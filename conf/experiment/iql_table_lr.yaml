# @package _global_
# The learning rates printed in the paper's IQL table (its code ran 3e-4).
algo:
  actor_learning_rate: 4.0e-3
  critic_learning_rate: 4.0e-3
