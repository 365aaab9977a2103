# @package _global_
# The paper's uniform table, medium rows: BC, IQL, CP-BC and CP-IQL × seeds 0-2 (12 jobs).
# `compo train -m experiment=uniform_medium`, then `compo eval -m experiment=uniform_medium`.
defaults:
  - override /dataset: medium
  - override /sampling: uniform

hydra:
  sweeper:
    params:
      algo: bc,iql,cp_bc,cp_iql
      seed: 0,1,2
