# @package _global_
# The paper's uniform table, expert rows: BC, IQL, CP-BC and CP-IQL × seeds 0-2 (12 jobs).
# `compo train -m experiment=uniform_expert`, then `compo eval -m experiment=uniform_expert`.
defaults:
  - override /dataset: expert
  - override /sampling: uniform

hydra:
  sweeper:
    params:
      algo: bc,iql,cp_bc,cp_iql
      seed: 0,1,2
