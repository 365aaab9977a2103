# Hydra's own folders, below paths.runs, named by the command (compo_offline/sweep.py): a sweep's
# multirun.yaml, job index and per-job folders; nothing goes to the working directory.
run:
  dir: ${paths.runs}/hydra/${hydra.job.name}/${now:%Y-%m-%d_%H-%M-%S}
sweep:
  dir: ${paths.runs}/sweeps/${hydra.job.name}/${now:%Y-%m-%d_%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
