# Multi-task PPO with the compositional actor-critic (CompoSuite-spinningup settings), the
# behaviour agent of the expert, medium and medium-replay datasets.
defaults:
  - /network@network: compositional  # PPO swaps in tanh and PyTorch's default init

kind: ppo
steps: 10000000       # environment steps over all tasks (625 epochs of 16,000)
steps_per_epoch: 16000
gamma: 0.99
gae_lambda: 0.97
clip_ratio: 0.2
pi_lr: 1.0e-4
vf_lr: 1.0e-4
train_pi_iters: 128
train_v_iters: 128
target_kl: 0.02
activation: tanh
log_std_init: 0.0     # fixed (not learned) log-std of the arm joints
gripper_log_std: -0.5
success_targets:      # per-task success at which a snapshot is saved for each dataset
  medium: 0.3
  expert: 0.9
success_window: 10    # a task's success rate: over its last this many training episodes
record_replay: true   # keep every transition of a task until it reaches the medium target
stop_when_reached: true  # stop training once every task reached every target
envs_per_task: 1      # envs per task, each stepping its share of the task's epoch steps (the
                      # original: 1); more envs batch more rows into each policy call
checkpoint: null      # collect from this PPO run directory (or snapshot file) instead of training
threads: null         # torch threads of the update (null: one per usable CPU)
