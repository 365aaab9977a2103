# compo eval
defaults:
  - shared
  - _self_
  - experiment: null
  - debug: null
