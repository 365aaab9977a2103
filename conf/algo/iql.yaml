# Implicit Q-learning (Kostrikov et al., 2022) with d3rlpy 1.1.1 defaults, which the paper's code
# ran. The paper's table lists 4e-3 for the learning rates: use experiment=iql_table_lr for that.
# Keys and defaults: IQLConfig in compo_offline/algos/iql.py.
defaults:
  - optional /schema/algo@_here_: iql
  - _self_
