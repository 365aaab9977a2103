# @package _global_
# The paper's compositional table: 76 expert + 148 warmstart train tasks, 32 zero-shot tasks.
# `compo train -m experiment=compositional_warmstart_expert` runs BC, IQL, CP-BC and CP-IQL
# × seeds 0-2 (12 jobs).
defaults:
  - compositional_warmstart
  - paper_sweep
