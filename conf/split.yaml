# compo split: without sampling=, every family; without element=, every element; without
# seed=, seeds 0-9.
defaults:
  - shared
  - _self_
  - experiment: null
  - debug: null
  - override sampling: null

seed: null
out: splits           # output root: <out>/<family>/[<Element>_]split_<k>.json
layout: canonical     # folder names; published: default/, holdout/ as the paper's code reads them
