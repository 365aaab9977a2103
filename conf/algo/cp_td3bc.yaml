# CP-TD3+BC: TD3+BC with the compositional network.
defaults:
  - td3bc
  - override /network@_global_.network: compositional
