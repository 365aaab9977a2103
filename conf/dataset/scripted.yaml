# Episodes of the scripted expert (behaviour.noise for diverse data): a dataset of this project.
defaults:
  - override /behaviour@_global_.behaviour: scripted

name: scripted
