# @package _global_
# The paper's restricted table, ObjectWall, expert data: 1 train task with ObjectWall + 55 without,
# zero-shot on the other 63 with it. BC, IQL, CP-BC and CP-IQL × seeds 0-2 (12 jobs):
# `compo train -m experiment=restricted_ObjectWall`.
defaults:
  - override /dataset: expert
  - override /sampling: restricted

element: ObjectWall

hydra:
  sweeper:
    params:
      algo: bc,iql,cp_bc,cp_iql
      seed: 0,1,2
