# Sweeps on this machine: one process per job.
defaults:
  - joblib
n_jobs: 2
