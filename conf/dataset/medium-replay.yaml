# Transitions seen by the PPO agent until 30% success, subsampled to the per-task budget.
name: medium-replay
