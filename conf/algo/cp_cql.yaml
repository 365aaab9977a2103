# CP-CQL: CQL with the compositional network.
defaults:
  - cql
  - override /network@_global_.network: compositional
