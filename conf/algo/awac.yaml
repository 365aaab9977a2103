# Advantage-weighted actor-critic (Nair et al., 2020) with d3rlpy 2.8.1's defaults (lambda 1,
# one action sample for V). Keys and defaults: AWACConfig in compo_offline/algos/awac.py.
defaults:
  - optional /schema/algo@_here_: awac
  - _self_
