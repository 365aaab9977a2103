# CP-BC: BC with the compositional network.
defaults:
  - bc
  - override /network@_global_.network: compositional
