# Transitions seen by one SAC agent per task over 1M steps (the 2024 release).
defaults:
  - override /behaviour@_global_.behaviour: sac

name: warmstart
