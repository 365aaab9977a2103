# Behaviour cloning (d3rlpy semantics): deterministic policy, action = tanh(network output),
# MSE to the dataset actions. Keys and defaults: BCConfig in compo_offline/algos/bc.py.
defaults:
  - optional /schema/algo@_here_: bc
  - _self_
