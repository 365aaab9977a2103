# @package _global_
# The paper's restricted table, Hollowbox, expert data: 1 train task with Hollowbox + 55 without,
# zero-shot on the other 63 with it. BC, IQL, CP-BC and CP-IQL × seeds 0-2 (12 jobs):
# `compo train -m experiment=restricted_Hollowbox`.
defaults:
  - override /dataset: expert
  - override /sampling: restricted

element: Hollowbox

hydra:
  sweeper:
    params:
      algo: bc,iql,cp_bc,cp_iql
      seed: 0,1,2
