# compo eval policy=scripted: the scripted expert instead of a trained run (behaviour.noise too).
defaults:
  - override /behaviour@_global_.behaviour: scripted

name: scripted
