# Sweeps on a Slurm cluster through submitit; set partition and account for your site.
defaults:
  - submitit_slurm
timeout_min: 720
cpus_per_task: 8
gpus_per_node: 0
mem_gb: 32
