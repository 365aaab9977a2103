# Per-task SAC (Spinning Up defaults); every transition it sees is the warmstart dataset.
kind: sac
steps: 1000000        # environment steps per task
learning_rate: 1.0e-3
alpha: 0.2
polyak: 0.995
batch_size: 100
replay_size: 1000000
start_steps: 10000
update_after: 1000
update_every: 50
hidden_sizes: [256, 256]
checkpoint: null      # collect from this agent instead of training one
threads: null         # torch threads of the update (null: 1, its batches are too small to split)
