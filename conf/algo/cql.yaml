# Conservative Q-learning (Kumar et al., 2020), continuous, with d3rlpy 2.8.1's defaults
# (conservative weight 5, 10 action samples, learned SAC temperature) except the Lagrangian
# alpha, off unless algo.alpha_learning_rate > 0. Keys and defaults: CQLConfig in
# compo_offline/algos/cql.py.
defaults:
  - optional /schema/algo@_here_: cql
  - _self_
