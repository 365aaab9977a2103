# TD3+BC (Fujimoto & Gu, 2021) with d3rlpy 2.8.1's defaults: alpha 2.5, target noise 0.2 clipped
# at 0.5, policy delay 2. Keys and defaults: TD3BCConfig in compo_offline/algos/td3bc.py.
defaults:
  - optional /schema/algo@_here_: td3bc
  - _self_
