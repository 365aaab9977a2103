# CP-IQL: IQL with the compositional network.
defaults:
  - iql
  - override /network@_global_.network: compositional
