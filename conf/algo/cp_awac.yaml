# CP-AWAC: AWAC with the compositional network.
defaults:
  - awac
  - override /network@_global_.network: compositional
