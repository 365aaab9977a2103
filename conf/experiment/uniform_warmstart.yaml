# @package _global_
# Uniform sampling on warmstart data (the paper's uniform table has no warmstart rows): BC, IQL,
# CP-BC and CP-IQL × seeds 0-2 (12 jobs). `compo train -m experiment=uniform_warmstart`.
defaults:
  - override /dataset: warmstart
  - override /sampling: uniform

hydra:
  sweeper:
    params:
      algo: bc,iql,cp_bc,cp_iql
      seed: 0,1,2
