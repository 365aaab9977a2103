# @package _global_
# The paper's uniform table: its expert, medium and medium-replay rows, and warmstart (not in the
# paper), each BC, IQL, CP-BC and CP-IQL × seeds 0-2 (48 jobs): `compo train -m
# experiment=uniform`, then `compo eval -m experiment=uniform`. One dataset's 12 jobs: add
# dataset=medium (a command-line value wins over the preset's list); without -m, a single run on
# expert data unless dataset= says otherwise.
defaults:
  - _self_        # first: the swept dataset varies slowest, one table row block after another
  - paper_sweep
  - override /dataset: expert
  - override /sampling: uniform

hydra:
  sweeper:
    params:
      dataset: expert,medium,medium-replay,warmstart
