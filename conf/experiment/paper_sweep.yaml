# @package _global_
# One cell of the paper's tables as a sweep: BC, IQL, CP-BC and CP-IQL × seeds 0-2 (12 jobs) on
# the dataset and sampling given, e.g. `compo train -m experiment=paper_sweep dataset=medium`.
# The table presets (uniform, restricted, compositional_warmstart_expert) extend it.
hydra:
  sweeper:
    params:
      algo: bc,iql,cp_bc,cp_iql
      seed: 0,1,2
