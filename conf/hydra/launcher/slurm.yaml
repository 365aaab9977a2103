# Sweeps on a Slurm cluster through submitit, one array task per job; set partition (and account,
# qos... as your site needs) on the command line, e.g. hydra.launcher.partition=gpu.
# 224-task training took the paper about two days on one RTX A6000 with up to 256 GB of RAM:
# hydra.launcher.gpus_per_node=1 hydra.launcher.mem_gb=256 hydra.launcher.timeout_min=3000.
defaults:
  - submitit_slurm
timeout_min: 720          # minutes before Slurm stops a job (train --resume continues it)
cpus_per_task: 8
gpus_per_node: 0
mem_gb: 32
array_parallelism: 64     # jobs of the sweep running at once
