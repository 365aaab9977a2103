# @package _global_
# The paper's compositional table: 76 expert tasks plus 148 warmstart tasks.
defaults:
  - override /sampling: compositional
  - override /dataset: warmstart
